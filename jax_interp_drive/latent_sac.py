"""The latent SAC agent: init, train_step, act, decode, predict (on the shared AgentState).

``train_step`` is one ``jax.jit`` (state donated) doing, on a batch of ``batch_size`` windows of
``seq_len`` steps: an Adam step of the latent model on the ELBO of the first ``model_batch``
windows; the posterior of all windows (stop-gradient) for SAC on each window's last transition
``(z[T-1], action[T], reward[T], z[T])`` with discount ``γ·(1 − is_terminal[T])`` (bootstrapping
through time-limit truncation) and weight 0 where ``is_first[T]``; critic, actor and α steps;
Polyak update of the target critic (the SAC pieces are ``sac.py``'s, shared with the state
oracle). Each network (model, critic, actor, α) is a ``train_state.TrainState`` whose update is
one ``apply_gradients`` call; the SAC modules are built once per config (``sac.networks``) and
the optimizers once per learning rate (``train_state.adam``); the latent model's Linen modules
(``latent.modules``) are plain dataclasses built while a jitted function traces, never per step.
The public functions validate their inputs on the host and call jitted cores that compile once
per shape.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive import latent as latent_model
from jax_interp_drive import sac, train_state
from jax_interp_drive.config import merge_config
from jax_interp_drive.train_state import AgentState, TrainState
from jax_interp_drive.networks import num_stride_layers

# The optional functions of the agent protocol (jax_interp_drive.algorithms) this agent has.
CAPABILITIES = frozenset({"decode", "predict", "model_train_step", "q_value"})


def default_config() -> ml_collections.ConfigDict:
    """The paper's agent settings: latent model (see ``latent.default_config``), SAC, batches."""
    config = latent_model.default_config()
    config.update(dict(
        model_lr=1e-4, actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4,
        gamma=0.99, tau=0.005, init_log_alpha=0.0,
        target_entropy=None,  # None: −action_dim
        log_std_min=-20.0, log_std_max=2.0,
        # Multiplies the initial weights of the actor's last layer (networks.Actor): 1 is Flax's
        # default init; 0 starts the policy at tanh N(0, 1) in every state.
        actor_output_scale=1.0,
        # SAC windows per train step; the ELBO uses the first model_batch of them (the paper's
        # 256 and 32).
        batch_size=256, model_batch=32, seq_len=11,
        # SAC transitions per window and return horizon. The paper: 1 and 1 (the last transition
        # of each window, one-step TD). k > 1 also trains SAC on the k − 1 transitions before it
        # (their posterior latents are computed anyway); n > 1 uses n-step returns.
        sac_transitions=1, n_step=1,
        # Latent-model-only updates on the random-phase data before the first SAC update (SLAC's
        # initial_learning_steps; the paper's gin file sets 0). Run by the training loop.
        model_pretrain_steps=0,
    ))
    return config


class FilterState(flax.struct.PyTreeNode):
    """Online filtering state: the last posterior latent sample (..., z1 + z2)."""

    latent: jax.Array


def check_config(config: ml_collections.ConfigDict) -> None:
    """The rules of a merged config alone (no observation spec): ValueError whose message begins
    with the field it names (``experiment.validate_config`` prefixes the group)."""
    latent_model.check_config(config)
    num_stride_layers(config.image_size)
    if not 1 <= config.model_batch <= config.batch_size:
        raise ValueError(f"model_batch must be in [1, batch_size], got {config.model_batch}, "
                         f"{config.batch_size}")
    if config.seq_len < 2:
        raise ValueError(f"seq_len must be >= 2 (a window needs one transition), got {config.seq_len}")
    sac.check_config(config)


def init(key: jax.Array, config: ml_collections.ConfigDict | Mapping | None,
         observation_spec: Mapping[str, tuple[int, int, int]], action_dim: int) -> AgentState:
    """A fresh agent. ``observation_spec``: name -> (H, W, C) (or a gymnasium Dict space)."""
    config = merge_config(default_config(), config, "agent")
    check_config(config)
    if int(action_dim) < 1:
        raise ValueError(f"action_dim must be >= 1, got {action_dim}")
    spec = train_state.observation_shapes(observation_spec)
    size = config.image_size
    for name in sorted(set(config.inputs) | set(config.reconstruct)):
        if name not in spec:
            raise ValueError(f"observation_spec lacks '{name}' (has {sorted(spec)})")
        shape = spec[name]
        channels_ok = len(shape) == 3 and (name not in config.reconstruct or shape[2] == latent_model.IMAGE_CHANNELS)
        if not channels_ok or shape[:2] != (size, size):
            raise ValueError(f"observation '{name}' must be ({size}, {size}, 3), got {shape}")
    for name in config.measurements:
        if name not in spec or len(spec[name]) != 1:
            raise ValueError(f"config.measurements names '{name}': the observation_spec must have it as a "
                             f"vector (M,); has {spec.get(name, 'no such key')} (env.measurements turns it on)")
    spec = {name: spec[name] for name in sorted(set(config.inputs) | set(config.reconstruct) | set(config.measurements))}

    key_model, key_sac = jax.random.split(key)
    model = TrainState.create(latent_model.init_params(key_model, config, spec, action_dim), config.model_lr)
    observations = {name: (shape, jnp.float32 if name in config.measurements else jnp.uint8)
                    for name, shape in spec.items()}   # images uint8, measurement vectors float32
    return sac.new_state(key_sac, config, observations, action_dim, latent_model.latent_dim(config), model)


def _model_update(state: AgentState, batch: dict[str, jax.Array], key: jax.Array):
    """An Adam step of the latent model on the ELBO of the first ``model_batch`` windows.

    Returns (the model's new train state, metrics, posterior latents (M, L, z) under the old
    params)."""
    config = state.config
    model_batch = jax.tree.map(lambda x: x[: config.model_batch], batch)

    def model_loss(params):
        loss, metrics, latents = latent_model.elbo_terms(params, config, model_batch, key)
        return loss, (metrics, latents)

    (_, (metrics, latents)), model_grads = jax.value_and_grad(model_loss, has_aux=True)(state.model.params)
    return state.model.apply_gradients(model_grads), metrics, latents


def _model_train_step(state: AgentState, batch: dict[str, jax.Array], key: jax.Array) -> tuple[AgentState, dict]:
    """The latent model's part of the train step alone (model pre-training before SAC starts)."""
    model, metrics, _ = _model_update(state, batch, key)
    return state.replace(model=model), sac.step_metrics(metrics, ("model/loss",))


def _train_step(state: AgentState, batch: dict[str, jax.Array], key: jax.Array) -> tuple[AgentState, dict]:
    config = state.config
    key_model, key_rest, key_sac = jax.random.split(key, 3)
    model, metrics, latents = _model_update(state, batch, key_model)
    if config.batch_size > config.model_batch:  # posterior of the other windows, forward only
        rest = jax.tree.map(lambda x: x[config.model_batch:], batch)
        features = latent_model.encode(state.model.params, config, rest)  # (B − M, T+1, F)
        rest_latents, _ = latent_model.posterior(
            state.model.params, config, features, rest["action"], rest["is_first"], key_rest)
        latents = jnp.concatenate([latents, rest_latents], axis=0)  # (B, T+1, z)

    transition = sac.window_transitions(latents, batch, config.gamma, config.sac_transitions, config.n_step)
    new_state, sac_metrics = sac.update(state, transition, key_sac)
    metrics = sac.step_metrics({**metrics, **sac_metrics}, ("model/loss", *sac.SAC_LOSSES))
    return new_state.replace(model=model), metrics


_train_step_jit = jax.jit(_train_step, donate_argnums=0)
_model_train_step_jit = jax.jit(_model_train_step, donate_argnums=0)


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array) -> tuple[AgentState, dict]:
    """One jitted update of model, critic, actor and α; ``state`` is donated (do not reuse it).

    batch: images uint8 (batch_size, seq_len, S, S, C); action float32 (…, A); reward float32;
    is_first / is_terminal bool (batch_size, seq_len); extra keys (e.g. is_truncated) are ignored.
    Returns the new state and f32 scalar metrics (``loss/finite`` is 0 when a loss is not finite).
    """
    return _train_step_jit(state, train_state.validate_batch(state, batch), key)


def model_train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array) -> tuple[AgentState, dict]:
    """One jitted update of the latent model alone (``state`` donated); same batch as
    :func:`train_step`. Used to pre-train the model on random-phase data before SAC starts
    (``model_pretrain_steps``, SLAC's ``initial_learning_steps``)."""
    return _model_train_step_jit(state, train_state.validate_batch(state, batch), key)


def initial_filter_state(state: AgentState, batch_shape: tuple[int, ...] = ()) -> FilterState:
    """A zero latent of shape batch_shape + (z1 + z2,); ignored by ``act`` while is_first."""
    return FilterState(latent=jnp.zeros(tuple(batch_shape) + (latent_model.latent_dim(state.config),), jnp.float32))


def _act(state, filter_state, observation, prev_action, is_first, key, deterministic):
    key_filter, key_action = jax.random.split(key)
    feature = latent_model.encode(state.model.params, state.config, observation)  # (..., F)
    latent, _ = latent_model.filter_step(state.model.params, state.config, filter_state.latent,
                                         prev_action, feature, is_first, key_filter)
    return sac.policy_action(state, latent, key_action, deterministic), FilterState(latent=latent)


_act_jit = jax.jit(_act, static_argnames="deterministic")


def act(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any], prev_action: Any,
        is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
    """Filters the latent with this observation and acts (jitted core).

    Unbatched: observation {name: uint8 (H, W, C) image, or float32 (M,) for config.measurements},
    prev_action (A,), is_first (), latent (z,).
    Batched over N parallel envs: add a leading N to all of them (``initial_filter_state(state,
    (N,))``). ``prev_action`` is the action that led to this observation (ignored where is_first).
    Returns action (..., A) in (−1, 1) (tanh of the mean if deterministic) and the new filter state.
    """
    lead = filter_state.latent.shape[:-1]
    inputs, prev_action = train_state.validate_act_inputs(
        state, observation, prev_action, lead, (*state.config.inputs, *state.config.measurements))
    is_first = jnp.broadcast_to(jnp.asarray(is_first, bool), lead)
    return _act_jit(state, filter_state, inputs, prev_action, is_first, key, deterministic=bool(deterministic))


@jax.jit
def decode(state: AgentState, latent: jax.Array) -> dict[str, jax.Array]:
    """latent (..., z) -> {name: float32 image in [0, 1] (..., H, W, 3)} for config.reconstruct."""
    images = latent_model.decode(state.model.params, state.config, latent)
    return {name: jnp.clip(image, 0.0, 1.0) for name, image in images.items()}


@jax.jit
def predict(state: AgentState, latent: jax.Array, actions: jax.Array, key: jax.Array) -> jax.Array:
    """Open-loop prior rollout: latent (..., z), actions (..., H, A) -> latents (..., H, z)."""
    return latent_model.prior_rollout(state.model.params, state.config, latent, actions, key)


@jax.jit
def q_value(state: AgentState, filter_state: FilterState, action: jax.Array) -> jax.Array:
    """min_i Q_i(z, a) at the filter state's latent z (the one the last ``act`` acted on): (…,)."""
    return sac.min_q(state, filter_state.latent, action)
