"""Recurrent baselines: DQN, DDPG, TD3 and SAC on the shared recurrent encoder (``recurrent.py``).

Each module exposes ``default_config``, ``init``, ``train_step``, ``initial_filter_state`` and
``act`` with the latent agent's protocol; :func:`get` picks one by its config name.
"""

from __future__ import annotations

from types import ModuleType

from jax_interp_drive.baselines import ddpg, dqn, sac_rnn, td3

ALGORITHMS: dict[str, ModuleType] = {"dqn": dqn, "ddpg": ddpg, "td3": td3, "sac": sac_rnn}


def get(name: str) -> ModuleType:
    """The baseline module for ``name`` (dqn, ddpg, td3, sac); ValueError on another name."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown baseline '{name}' (known: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[name]
