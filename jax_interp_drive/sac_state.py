"""The privileged-state oracle: SAC with MLPs on the environment's ``state`` vector.

Not a method of the paper: it reads the simulator's ground truth (``env.observe_state``, see
``envs.urban.STATE_FIELDS``: speed, lateral offset, heading error, route points ahead, nearest
vehicles, the next signal) instead of images, so the gap between it and the pixel learners is
what perception costs. It reuses latent SAC's networks, losses and update (``agent.sac_update``,
on the shared ``train_state.AgentState`` without a model)
with the state vector in place of the latent, and trains on the same replay windows: SAC on the
last ``sac_transitions`` transitions of each window with ``n_step`` returns.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive import agent, sac, train_state
from jax_interp_drive.agent import FilterState
from jax_interp_drive.config import merge_config
from jax_interp_drive.train_state import AgentState

STATE = "state"
CAPABILITIES = frozenset({"q_value"})   # no latent model: nothing to decode or predict


def default_config() -> ml_collections.ConfigDict:
    """SAC settings as latent SAC's (γ, τ, learning rates, α, actor std bounds), MLP 256-256."""
    return ml_collections.ConfigDict(dict(
        inputs=(STATE,), hidden_dim=256, compute_dtype="float32",
        actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4, gamma=0.99, tau=0.005, init_log_alpha=0.0,
        target_entropy=None, log_std_min=-20.0, log_std_max=2.0,
        batch_size=256, seq_len=2, sac_transitions=1, n_step=1,
    ))


def check_config(config: ml_collections.ConfigDict) -> None:
    """The rules of a merged config alone; ValueError whose message begins with the field."""
    if tuple(config.inputs) != (STATE,):
        raise ValueError(f"inputs must be ('{STATE}',): sac_state reads only the '{STATE}' "
                         f"observation, got {tuple(config.inputs)}")
    agent.check_sac_window(config)


def init(key: jax.Array, config: ml_collections.ConfigDict | Mapping | None,
         observation_spec: Mapping[str, tuple[int, ...]], action_dim: int) -> AgentState:
    """A fresh oracle; ``observation_spec`` must hold ``state: (D,)``."""
    config = merge_config(default_config(), config, "sac_state")
    check_config(config)
    spec = agent._spec_dict(observation_spec)
    if STATE not in spec or len(spec[STATE]) != 1:
        raise ValueError(f"sac_state needs a '{STATE}' observation of shape (D,) (env.observe_state"
                         f"=True); observation_spec has {spec}")
    return agent.new_sac_state(key, config, {STATE: (spec[STATE], jnp.float32)}, action_dim, spec[STATE][0],
                               model=None)


def _train_step(state: AgentState, batch: dict[str, jax.Array], key: jax.Array) -> tuple[AgentState, dict]:
    config = state.config
    transition = agent.sac_transition(batch[STATE], batch, config.gamma, config.sac_transitions,
                                      config.n_step)
    new_state, metrics = agent.sac_update(state, transition, key)
    metrics["loss/finite"] = sac.finite_flag(metrics, sac.SAC_LOSSES)
    return new_state, {name: value.astype(jnp.float32) for name, value in metrics.items()}


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array) -> tuple[AgentState, dict]:
    """One jitted critic, actor and α update (``state`` donated) on windows of (B, L) steps:
    ``state`` float32 (B, L, D), ``action`` (B, L, A), ``reward``, ``is_first``, ``is_terminal``."""
    return _train_step_jit(state, train_state.validate_batch(state, batch), key)


def initial_filter_state(state: AgentState, batch_shape: tuple[int, ...] = ()) -> FilterState:
    """The oracle keeps no memory: a (…, D) zero vector, unused by ``act``."""
    return FilterState(latent=jnp.zeros(tuple(batch_shape) + state.observations[STATE][0], jnp.float32))


def _act(state, observation, key, deterministic):
    latent = observation[STATE]
    networks = agent._sac_networks(state.config, state.action_dim)
    if deterministic:
        mean, _ = networks.actor.apply(state.actor.params, latent)
        return jnp.tanh(mean), FilterState(latent=latent)
    action, _ = sac.sample_action(networks, state.actor.params, latent, key)
    return action, FilterState(latent=latent)


_act_jit = jax.jit(_act, static_argnames="deterministic")


def act(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any], prev_action: Any,
        is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
    """π(·|state) (tanh of the mean if deterministic); ``prev_action``/``is_first`` unused."""
    lead = filter_state.latent.shape[:-1]
    expected = lead + state.observations[STATE][0]
    if STATE not in observation or tuple(observation[STATE].shape) != expected:
        raise ValueError(f"observation['{STATE}'] must have shape {expected}, got "
                         f"{getattr(observation.get(STATE), 'shape', None)}")
    if observation[STATE].dtype != jnp.float32:
        raise ValueError(f"observation['{STATE}'] must be float32, got {observation[STATE].dtype}")
    return _act_jit(state, {STATE: observation[STATE]}, key, deterministic=bool(deterministic))


q_value = agent.q_value   # min of the twin critics at (state vector, action)
