"""The agent registry and the protocol every agent implements.

``ALGORITHMS`` is the one map from a config's ``agent`` name to the module implementing it (its
hyperparameters live in the experiment config group of the same name). Every module implements
:class:`Agent`: the same functions with the same signatures, the latent agent's, and declares the
optional functions it also has in ``CAPABILITIES`` (a subset of :data:`OPTIONAL`); callers test
``name in algo.CAPABILITIES``, never ``hasattr``.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import ModuleType
from typing import Any, Protocol, runtime_checkable

import jax
import ml_collections

from jax_interp_drive import latent_sac, sac_state
from jax_interp_drive.baselines import ddpg, dqn, sac_lstm, td3

# name -> what the function does (its signature is the latent agent's, latent_sac.py):
OPTIONAL = {
    "decode": "decode(state, latent) -> {name: image in [0, 1]}: the latent model's reconstructions",
    "predict": "predict(state, latent, actions, key) -> latents: the open-loop prior rollout",
    "model_train_step": "model_train_step(state, batch, key) -> (state, metrics): the model alone",
    "q_value": "q_value(state, filter_state, action) -> min_i Q_i at the last filtered input",
    "random_action": "random_action(rng) -> (A,) float32: the random phase's action (else uniform)",
}


@runtime_checkable
class Agent(Protocol):
    """The functions of an agent module (a module satisfies it: read each without ``self``).

    ``batch`` holds ``(batch_size, seq_len, ...)`` windows in the step convention (CONTRIBUTING.md),
    validated on the host before the jitted update; ``metrics`` are f32 scalars named
    ``critic/…``, ``actor/…``, ``alpha/…``, ``model/…``, ``batch/…`` and ``loss/finite``.
    ``act`` works on one environment or, with a leading batch N on every input and
    ``initial_filter_state(state, (N,))``, on N of them.
    """

    CAPABILITIES: frozenset[str]

    def default_config(self) -> ml_collections.ConfigDict: ...

    def check_config(self, config: ml_collections.ConfigDict) -> None: ...

    def init(self, key: jax.Array, config: ml_collections.ConfigDict | Mapping | None,
             observation_spec: Mapping[str, tuple[int, ...]], action_dim: int) -> Any: ...

    def train_step(self, state: Any, batch: Mapping[str, Any], key: jax.Array
                   ) -> tuple[Any, dict[str, jax.Array]]: ...

    def initial_filter_state(self, state: Any, batch_shape: tuple[int, ...] = ()) -> Any: ...

    def act(self, state: Any, filter_state: Any, observation: Mapping[str, Any], prev_action: Any,
            is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, Any]: ...


ALGORITHMS: dict[str, ModuleType] = {
    "latent_sac": latent_sac,   # the paper's method
    "sac_state": sac_state,     # the privileged-state oracle (not in the paper)
    "dqn": dqn, "ddpg": ddpg, "td3": td3, "sac": sac_lstm,   # the recurrent baselines
}


def get(name: str) -> ModuleType:
    """The module of agent ``name``; ValueError naming the known ones for another name."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown agent '{name}' (known: {', '.join(ALGORITHMS)})")
    return ALGORITHMS[name]

