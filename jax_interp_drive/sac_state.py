"""The privileged-state oracle: SAC with MLPs on the environment's ``state`` vector.

Not a method of the paper: it reads the simulator's ground truth (``env.observe_state``, see
``envs.urban.STATE_FIELDS``: speed, lateral offset, heading error, route points ahead, nearest
vehicles, the next signal) instead of images, so the gap between it and the pixel learners is
what perception costs. It reuses latent SAC's networks, losses and update (``sac.update``, on
the shared ``train_state.AgentState`` without a model) with the state vector in place of the
latent, and trains on the same replay windows: SAC on the last ``sac_transitions`` transitions of
each window with ``n_step`` returns.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive import sac, train_state
from jax_interp_drive.config import merge_config
from jax_interp_drive.train_state import AgentState

STATE = "state"
CAPABILITIES = frozenset({"q_value"})   # no latent model: nothing to decode or predict


class FilterState(flax.struct.PyTreeNode):
    """What acting carries: the last state vector acted on (..., D); the oracle keeps no memory."""

    state_vector: jax.Array


def default_config() -> ml_collections.ConfigDict:
    """SAC settings as latent SAC's (γ, τ, learning rates, α, actor std bounds), MLP 256-256."""
    return ml_collections.ConfigDict(dict(
        inputs=(STATE,), hidden_dim=256, compute_dtype="float32",
        actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4, gamma=0.99, tau=0.005, init_log_alpha=0.0,
        target_entropy=None, log_std_min=-20.0, log_std_max=2.0, actor_output_scale=1.0,
        batch_size=256, seq_len=2, sac_transitions=1, n_step=1,
    ))


def check_config(config: ml_collections.ConfigDict) -> None:
    """The rules of a merged config alone; ValueError whose message begins with the field."""
    if tuple(config.inputs) != (STATE,):
        raise ValueError(f"inputs must be ('{STATE}',): sac_state reads only the '{STATE}' "
                         f"observation, got {tuple(config.inputs)}")
    sac.check_config(config)


def init(key: jax.Array, config: ml_collections.ConfigDict | Mapping | None,
         observation_spec: Mapping[str, tuple[int, ...]], action_dim: int) -> AgentState:
    """A fresh oracle; ``observation_spec`` must hold ``state: (D,)``."""
    config = merge_config(default_config(), config, "sac_state")
    check_config(config)
    spec = train_state.observation_shapes(observation_spec)
    if STATE not in spec or len(spec[STATE]) != 1:
        raise ValueError(f"sac_state needs a '{STATE}' observation of shape (D,) (env.observe_state"
                         f"=True); observation_spec has {spec}")
    return sac.new_state(key, config, {STATE: (spec[STATE], jnp.float32)}, action_dim, spec[STATE][0],
                         model=None)


def _train_step(state: AgentState, batch: dict[str, jax.Array], key: jax.Array) -> tuple[AgentState, dict]:
    config = state.config
    transition = sac.window_transitions(batch[STATE], batch, config.gamma, config.sac_transitions,
                                        config.n_step)
    new_state, metrics = sac.update(state, transition, key)
    return new_state, sac.step_metrics(metrics, sac.SAC_LOSSES)


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array) -> tuple[AgentState, dict]:
    """One jitted critic, actor and α update (``state`` donated) on windows of (B, L) steps:
    ``state`` float32 (B, L, D), ``action`` (B, L, A), ``reward``, ``is_first``, ``is_terminal``."""
    return _train_step_jit(state, train_state.validate_batch(state, batch), key)


def initial_filter_state(state: AgentState, batch_shape: tuple[int, ...] = ()) -> FilterState:
    """The oracle keeps no memory: a (…, D) zero vector, unused by ``act``."""
    return FilterState(state_vector=jnp.zeros(tuple(batch_shape) + state.observations[STATE][0], jnp.float32))


def _act(state, observation, key, deterministic):
    vector = observation[STATE]  # (..., D)
    return sac.policy_action(state, vector, key, deterministic), FilterState(state_vector=vector)


_act_jit = jax.jit(_act, static_argnames="deterministic")


def act(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any], prev_action: Any,
        is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
    """π(·|state) (tanh of the mean if deterministic); ``prev_action``/``is_first`` unused."""
    lead = filter_state.state_vector.shape[:-1]
    inputs, _ = train_state.validate_act_inputs(state, observation, prev_action, lead, (STATE,))
    return _act_jit(state, inputs, key, deterministic=bool(deterministic))


@jax.jit
def q_value(state: AgentState, filter_state: FilterState, action: jax.Array) -> jax.Array:
    """min_i Q_i(s, a) at the state vector s the last ``act`` acted on: (…,)."""
    return sac.min_q(state, filter_state.state_vector, action)
