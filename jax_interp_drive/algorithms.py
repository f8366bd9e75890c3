"""The agent registry: the one map from a config's ``agent`` name to the module implementing it.

Each agent's hyperparameters live in the experiment config group of the same name.
"""

from __future__ import annotations

from types import ModuleType

from jax_interp_drive import agent, sac_state
from jax_interp_drive.baselines import ddpg, dqn, sac_rnn, td3

ALGORITHMS: dict[str, ModuleType] = {
    "latent_sac": agent,      # the paper's method
    "sac_state": sac_state,   # the privileged-state oracle (not in the paper)
    "dqn": dqn, "ddpg": ddpg, "td3": td3, "sac": sac_rnn,   # the recurrent baselines
}


def get(name: str) -> ModuleType:
    """The module of agent ``name``; ValueError naming the known ones for another name."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown agent '{name}' (known: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[name]
