"""The latent SAC agent: AgentState and init, train_step, act, decode, predict.

``train_step`` is one ``jax.jit`` (state donated) doing, on a batch of ``sac_batch`` windows of
``seq_len`` steps: an Adam step of the latent model on the ELBO of the first ``model_batch``
windows; the posterior of all windows (stop-gradient) for SAC on each window's last transition
``(z[T-1], action[T], reward[T], z[T])`` with discount ``γ·(1 − is_terminal[T])`` (bootstrapping
through time-limit truncation) and weight 0 where ``is_first[T]``; critic, actor and α steps;
Polyak update of the target critic. The public functions validate their inputs on the host and
call jitted cores that compile once per shape.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import ml_collections
import optax

from jax_interp_drive import latent as latent_model
from jax_interp_drive import sac
from jax_interp_drive.config import merge_config
from jax_interp_drive.networks import Actor, TwinCritic, compute_dtype, num_stride_layers

FLAG_KEYS = ("is_first", "is_terminal")


def default_config() -> ml_collections.ConfigDict:
    """The paper's agent settings: latent model (see ``latent.default_config``), SAC, batches."""
    config = latent_model.default_config()
    config.update(dict(
        model_lr=1e-4, actor_lr=3e-4, critic_lr=3e-4, alpha_lr=3e-4,
        gamma=0.99, tau=0.005, init_log_alpha=0.0,
        target_entropy=None,  # None: −action_dim
        log_std_min=-20.0, log_std_max=2.0,
        sac_batch=256, model_batch=32, seq_len=11,
    ))
    return config


class AgentState(flax.struct.PyTreeNode):
    """Everything the train step changes, plus static settings (part of the tree structure)."""

    model_params: dict
    actor_params: dict
    critic_params: dict
    target_critic_params: dict
    log_alpha: jax.Array  # () float32
    model_opt_state: Any
    actor_opt_state: Any
    critic_opt_state: Any
    alpha_opt_state: Any
    step: jax.Array  # () int32, number of train steps done
    config: ml_collections.FrozenConfigDict = flax.struct.field(pytree_node=False)
    observation_spec: tuple = flax.struct.field(pytree_node=False)  # ((name, (H, W, C)), ...)
    action_dim: int = flax.struct.field(pytree_node=False)


class FilterState(flax.struct.PyTreeNode):
    """Online filtering state: the last posterior latent sample (..., z1 + z2)."""

    latent: jax.Array


def _optimizers(config) -> dict[str, optax.GradientTransformation]:
    return {"model": optax.adam(config.model_lr), "actor": optax.adam(config.actor_lr),
            "critic": optax.adam(config.critic_lr), "alpha": optax.adam(config.alpha_lr)}


def _sac_networks(config, action_dim: int) -> sac.Networks:
    dtype = compute_dtype(config.compute_dtype)
    return sac.Networks(
        actor=Actor(action_dim, config.hidden_dim, config.log_std_min, config.log_std_max, dtype),
        critic=TwinCritic(config.hidden_dim, 2, dtype))


def _target_entropy(config, action_dim: int) -> float:
    return -float(action_dim) if config.target_entropy is None else float(config.target_entropy)


def _spec_dict(observation_spec) -> dict[str, tuple[int, ...]]:
    spaces = getattr(observation_spec, "spaces", observation_spec)  # gymnasium Dict space or mapping
    if not isinstance(spaces, Mapping):
        raise ValueError(f"observation_spec must map names to (H, W, C); got {type(observation_spec).__name__}")
    return {name: tuple(getattr(value, "shape", value)) for name, value in spaces.items()}


def init(key: jax.Array, config: ml_collections.ConfigDict | Mapping | None,
         observation_spec: Mapping[str, tuple[int, int, int]], action_dim: int) -> AgentState:
    """A fresh agent. ``observation_spec``: name -> (H, W, C) (or a gymnasium Dict space)."""
    config = merge_config(default_config(), config, "agent")
    latent_model.check_config(config)
    num_stride_layers(config.image_size)
    if not 1 <= config.model_batch <= config.sac_batch:
        raise ValueError(f"need 1 <= model_batch <= sac_batch, got {config.model_batch}, {config.sac_batch}")
    if config.seq_len < 2:
        raise ValueError(f"seq_len must be >= 2 (a window needs one transition), got {config.seq_len}")
    if int(action_dim) < 1:
        raise ValueError(f"action_dim must be >= 1, got {action_dim}")
    spec = _spec_dict(observation_spec)
    size = config.image_size
    for name in sorted(set(config.inputs) | set(config.reconstruct)):
        if name not in spec:
            raise ValueError(f"observation_spec lacks '{name}' (has {sorted(spec)})")
        shape = spec[name]
        channels_ok = len(shape) == 3 and (name not in config.reconstruct or shape[2] == latent_model.IMAGE_CHANNELS)
        if not channels_ok or shape[:2] != (size, size):
            raise ValueError(f"observation '{name}' must be ({size}, {size}, 3), got {shape}")
    spec = {name: spec[name] for name in sorted(set(config.inputs) | set(config.reconstruct))}

    key_model, key_actor, key_critic = jax.random.split(key, 3)
    networks = _sac_networks(config, action_dim)
    latent_zeros = jnp.zeros((1, latent_model.latent_dim(config)))
    model_params = latent_model.init_params(key_model, config, spec, action_dim)
    actor_params = networks.actor.init(key_actor, latent_zeros)
    critic_params = networks.critic.init(key_critic, latent_zeros, jnp.zeros((1, action_dim)))
    log_alpha = jnp.asarray(config.init_log_alpha, jnp.float32)
    optimizers = _optimizers(config)
    return AgentState(
        model_params=model_params, actor_params=actor_params, critic_params=critic_params,
        target_critic_params=jax.tree.map(jnp.copy, critic_params), log_alpha=log_alpha,
        model_opt_state=optimizers["model"].init(model_params),
        actor_opt_state=optimizers["actor"].init(actor_params),
        critic_opt_state=optimizers["critic"].init(critic_params),
        alpha_opt_state=optimizers["alpha"].init(log_alpha),
        step=jnp.zeros((), jnp.int32),
        config=ml_collections.FrozenConfigDict(config),
        observation_spec=tuple(spec.items()), action_dim=int(action_dim))


def sac_transition(latents: jax.Array, batch: Mapping[str, jax.Array], gamma: float) -> sac.Transition:
    """The last transition of each window from posterior latents (B, T+1, z), stop-gradient."""
    latents = jax.lax.stop_gradient(latents)
    return sac.Transition(
        latent=latents[:, -2], action=batch["action"][:, -1], reward=batch["reward"][:, -1],
        next_latent=latents[:, -1],
        discount=gamma * (1.0 - batch["is_terminal"][:, -1].astype(jnp.float32)),
        weight=1.0 - batch["is_first"][:, -1].astype(jnp.float32))


def _apply_updates(optimizer, grads, opt_state, params):
    updates, opt_state = optimizer.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state


def _train_step(state: AgentState, batch: dict[str, jax.Array], key: jax.Array) -> tuple[AgentState, dict]:
    config = state.config
    optimizers = _optimizers(config)
    networks = _sac_networks(config, state.action_dim)
    key_model, key_rest, key_critic, key_actor = jax.random.split(key, 4)
    model_batch = jax.tree.map(lambda x: x[: config.model_batch], batch)

    def model_loss(params):
        loss, metrics, latents = latent_model.elbo_terms(params, config, model_batch, key_model)
        return loss, (metrics, latents)

    (_, (metrics, latents)), model_grads = jax.value_and_grad(model_loss, has_aux=True)(state.model_params)
    if config.sac_batch > config.model_batch:  # posterior of the other windows, forward only
        rest = jax.tree.map(lambda x: x[config.model_batch:], batch)
        features = latent_model.encode(state.model_params, config, rest)  # (B − M, T+1, F)
        rest_latents, _ = latent_model.posterior(
            state.model_params, config, features, rest["action"], rest["is_first"], key_rest)
        latents = jnp.concatenate([latents, rest_latents], axis=0)  # (B, T+1, z)
    model_params, model_opt_state = _apply_updates(
        optimizers["model"], model_grads, state.model_opt_state, state.model_params)

    transition = sac_transition(latents, batch, config.gamma)
    (_, critic_metrics), critic_grads = jax.value_and_grad(sac.critic_loss, has_aux=True)(
        state.critic_params, state.target_critic_params, state.actor_params, state.log_alpha, networks,
        transition, key_critic)
    critic_params, critic_opt_state = _apply_updates(
        optimizers["critic"], critic_grads, state.critic_opt_state, state.critic_params)

    (_, (actor_metrics, log_prob)), actor_grads = jax.value_and_grad(sac.actor_loss, has_aux=True)(
        state.actor_params, critic_params, state.log_alpha, networks, transition.latent, transition.weight,
        key_actor)
    actor_params, actor_opt_state = _apply_updates(
        optimizers["actor"], actor_grads, state.actor_opt_state, state.actor_params)

    (_, alpha_metrics), alpha_grad = jax.value_and_grad(sac.alpha_loss, has_aux=True)(
        state.log_alpha, log_prob, _target_entropy(config, state.action_dim), transition.weight)
    log_alpha, alpha_opt_state = _apply_updates(optimizers["alpha"], alpha_grad, state.alpha_opt_state,
                                                state.log_alpha)

    metrics = {**metrics, **critic_metrics, **actor_metrics, **alpha_metrics}
    metrics["sac/reward"] = sac.weighted_mean(transition.reward, transition.weight)
    metrics["sac/valid_fraction"] = jnp.mean(transition.weight)
    losses = jnp.stack([metrics["model/loss"], metrics["sac/critic_loss"], metrics["sac/actor_loss"],
                        metrics["sac/alpha_loss"]])
    metrics["loss/finite"] = jnp.all(jnp.isfinite(losses)).astype(jnp.float32)
    new_state = state.replace(
        model_params=model_params, actor_params=actor_params, critic_params=critic_params,
        target_critic_params=sac.polyak_update(state.target_critic_params, critic_params, config.tau),
        log_alpha=log_alpha, model_opt_state=model_opt_state, actor_opt_state=actor_opt_state,
        critic_opt_state=critic_opt_state, alpha_opt_state=alpha_opt_state, step=state.step + 1)
    return new_state, {name: value.astype(jnp.float32) for name, value in metrics.items()}


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def _check_array(name: str, value: Any, shape: tuple, dtypes: tuple) -> None:
    shape_now = tuple(getattr(value, "shape", ()))
    if shape_now != shape:
        raise ValueError(f"batch['{name}'] must have shape {shape}, got {shape_now}")
    if jnp.dtype(value.dtype) not in [jnp.dtype(d) for d in dtypes]:
        raise ValueError(f"batch['{name}'] must have dtype {'/'.join(map(str, dtypes))}, got {value.dtype}")


def validate_batch(state: AgentState, batch: Mapping[str, Any]) -> dict[str, Any]:
    """Checks keys, shapes and dtypes (no device transfer); returns the entries train_step uses."""
    config = state.config
    lead = (config.sac_batch, config.seq_len)
    required = [name for name, _ in state.observation_spec] + ["action", "reward", *FLAG_KEYS]
    missing = [name for name in required if name not in batch]
    if missing:
        raise ValueError(f"batch is missing {missing} (needs {required})")
    for name, shape in state.observation_spec:
        _check_array(name, batch[name], lead + tuple(shape), (jnp.uint8,))
    _check_array("action", batch["action"], lead + (state.action_dim,), (jnp.float32,))
    _check_array("reward", batch["reward"], lead, (jnp.float32,))
    for name in FLAG_KEYS:
        _check_array(name, batch[name], lead, (jnp.bool_,))
    return {name: batch[name] for name in required}


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array) -> tuple[AgentState, dict]:
    """One jitted update of model, critic, actor and α; ``state`` is donated (do not reuse it).

    batch: images uint8 (sac_batch, seq_len, S, S, C); action float32 (…, A); reward float32;
    is_first / is_terminal bool (sac_batch, seq_len); extra keys (e.g. is_truncated) are ignored.
    Returns the new state and f32 scalar metrics (``loss/finite`` is 0 when a loss is not finite).
    """
    return _train_step_jit(state, validate_batch(state, batch), key)


def initial_filter_state(state: AgentState, batch_shape: tuple[int, ...] = ()) -> FilterState:
    """A zero latent of shape batch_shape + (z1 + z2,); ignored by ``act`` while is_first."""
    return FilterState(latent=jnp.zeros(tuple(batch_shape) + (latent_model.latent_dim(state.config),), jnp.float32))


def _act(state, filter_state, observation, prev_action, is_first, key, deterministic):
    key_filter, key_action = jax.random.split(key)
    feature = latent_model.encode(state.model_params, state.config, observation)  # (..., F)
    latent, _ = latent_model.filter_step(state.model_params, state.config, filter_state.latent,
                                         prev_action, feature, is_first, key_filter)
    networks = _sac_networks(state.config, state.action_dim)
    if deterministic:
        mean, _ = networks.actor.apply(state.actor_params, latent)
        action = jnp.tanh(mean)
    else:
        action, _ = sac.sample_action(networks, state.actor_params, latent, key_action)
    return action, FilterState(latent=latent)


_act_jit = jax.jit(_act, static_argnames="deterministic")


def act(state: AgentState, filter_state: FilterState, observation: Mapping[str, Any], prev_action: Any,
        is_first: Any, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
    """Filters the latent with this observation and acts (jitted core).

    Unbatched: observation {name: uint8 (H, W, C)}, prev_action (A,), is_first (), latent (z,).
    Batched over N parallel envs: add a leading N to all of them (``initial_filter_state(state,
    (N,))``). ``prev_action`` is the action that led to this observation (ignored where is_first).
    Returns action (..., A) in (−1, 1) (tanh of the mean if deterministic) and the new filter state.
    """
    lead = filter_state.latent.shape[:-1]
    for name in state.config.inputs:
        if name not in observation:
            raise ValueError(f"observation is missing '{name}'")
        expected = lead + dict(state.observation_spec)[name]
        if tuple(observation[name].shape) != expected or observation[name].dtype != jnp.uint8:
            raise ValueError(f"observation['{name}'] must be uint8 {expected}, got "
                             f"{observation[name].dtype} {tuple(observation[name].shape)}")
    if tuple(jnp.shape(prev_action)) != lead + (state.action_dim,):
        raise ValueError(f"prev_action must have shape {lead + (state.action_dim,)}, got {jnp.shape(prev_action)}")
    inputs = {name: observation[name] for name in state.config.inputs}
    is_first = jnp.broadcast_to(jnp.asarray(is_first, bool), lead)
    return _act_jit(state, filter_state, inputs, jnp.asarray(prev_action, jnp.float32), is_first, key,
                    deterministic=bool(deterministic))


@jax.jit
def decode(state: AgentState, latent: jax.Array) -> dict[str, jax.Array]:
    """latent (..., z) -> {name: float32 image in [0, 1] (..., H, W, 3)} for config.reconstruct."""
    images = latent_model.decode(state.model_params, state.config, latent)
    return {name: jnp.clip(image, 0.0, 1.0) for name, image in images.items()}


@jax.jit
def predict(state: AgentState, latent: jax.Array, actions: jax.Array, key: jax.Array) -> jax.Array:
    """Open-loop prior rollout: latent (..., z), actions (..., H, A) -> latents (..., H, z)."""
    return latent_model.prior_rollout(state.model_params, state.config, latent, actions, key)
