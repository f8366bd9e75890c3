"""Soft actor-critic on latents: critic, actor and temperature losses, Polyak update, and the
SAC agent pieces shared by latent SAC (``latent_sac.py``) and the state oracle (``sac_state.py``):
their networks, fresh state, window transitions and update.

Pure functions of parameters and arrays; the agent composes them inside its one jitted step.
The Linen modules of a config are built once (:func:`networks`, cached by the frozen config).
Each loss averages over transitions with a per-transition ``weight`` (0 where a window has no
valid last transition), so the losses are well defined for any mix of weights. Metric names follow
the scheme every agent uses: ``critic/…``, ``actor/…``, ``alpha/…`` (and ``model/…``, ``batch/…``,
``loss/finite``).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive.networks import Actor, TwinCritic, compute_dtype, tanh_gaussian
from jax_interp_drive.train_state import AgentState, TrainState


class Networks(NamedTuple):
    """The SAC Linen modules (stateless)."""

    actor: Actor
    critic: TwinCritic


class Transition(NamedTuple):
    """A batch of latent transitions; every field has leading shape (B,)."""

    latent: jax.Array  # (B, z)
    action: jax.Array  # (B, A)
    reward: jax.Array  # (B,)
    next_latent: jax.Array  # (B, z)
    discount: jax.Array  # (B,) γ·(1 − terminal)
    weight: jax.Array  # (B,) 1 for a valid transition, 0 otherwise


def weighted_mean(values: jax.Array, weight: jax.Array) -> jax.Array:
    """Σ weight·values / max(Σ weight, 1) over the batch axis -> scalar."""
    return jnp.sum(weight * values) / jnp.maximum(jnp.sum(weight), 1.0)


def sample_action(networks: Networks, actor_params: dict, latent: jax.Array,
                  key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Samples a ~ π(·|z): latent (..., z) -> action (..., A) in (−1, 1), log π(a|z) (...)."""
    mean, log_std = networks.actor.apply(actor_params, latent)
    return tanh_gaussian(mean, log_std).sample_and_log_prob(seed=key)


def critic_loss(critic_params: dict, target_critic_params: dict, actor_params: dict, log_alpha: jax.Array,
                networks: Networks, transition: Transition, key: jax.Array) -> tuple[jax.Array, dict]:
    """Σ_critics ½·weighted-mean (Q_i(z, a) − y)², y = r + discount·(min_i Q̄_i(z', a') − α log π(a'|z'))."""
    next_action, next_log_prob = sample_action(networks, actor_params, transition.next_latent, key)
    next_q = jnp.min(networks.critic.apply(target_critic_params, transition.next_latent, next_action), axis=0)
    soft_value = next_q - jnp.exp(log_alpha) * next_log_prob  # (B,)
    target = jax.lax.stop_gradient(transition.reward + transition.discount * soft_value)  # (B,)
    q = networks.critic.apply(critic_params, transition.latent, transition.action)  # (num_critics, B)
    loss = sum(0.5 * weighted_mean((q_i - target) ** 2, transition.weight) for q_i in q)
    return loss, {"critic/loss": loss, "critic/q": weighted_mean(jnp.mean(q, axis=0), transition.weight),
                  "critic/target_q": weighted_mean(target, transition.weight)}


def actor_loss(actor_params: dict, critic_params: dict, log_alpha: jax.Array, networks: Networks,
               latent: jax.Array, weight: jax.Array, key: jax.Array) -> tuple[jax.Array, tuple[dict, jax.Array]]:
    """weighted-mean (α log π(a|z) − min_i Q_i(z, a)), a ~ π(·|z) reparameterised; α fixed here.

    Returns (loss, (metrics, log π(a|z) (B,))); the log-probs feed :func:`alpha_loss`.
    """
    action, log_prob = sample_action(networks, actor_params, latent, key)
    q = jnp.min(networks.critic.apply(critic_params, latent, action), axis=0)  # (B,)
    loss = weighted_mean(jax.lax.stop_gradient(jnp.exp(log_alpha)) * log_prob - q, weight)
    entropy = -weighted_mean(log_prob, weight)
    return loss, ({"actor/loss": loss, "actor/entropy": entropy}, log_prob)


def alpha_loss(log_alpha: jax.Array, log_prob: jax.Array, target_entropy: float,
               weight: jax.Array) -> tuple[jax.Array, dict]:
    """−log α · weighted-mean (log π + target_entropy): raises α while entropy < target."""
    loss = -log_alpha * weighted_mean(jax.lax.stop_gradient(log_prob) + target_entropy, weight)
    return loss, {"alpha/loss": loss, "alpha/value": jnp.exp(log_alpha)}


def polyak_update(target_params, online_params, tau: float):
    """target ← (1 − τ)·target + τ·online, leaf by leaf."""
    return jax.tree.map(lambda target, online: (1.0 - tau) * target + tau * online, target_params, online_params)


SAC_LOSSES = ("critic/loss", "actor/loss", "alpha/loss")


def finite_flag(metrics: Mapping[str, jax.Array], names: tuple[str, ...]) -> jax.Array:
    """1.0 when every named loss is finite, else 0.0 (the ``loss/finite`` metric of every agent)."""
    return jnp.all(jnp.isfinite(jnp.stack([metrics[name] for name in names]))).astype(jnp.float32)


def step_metrics(metrics: Mapping[str, jax.Array], losses: tuple[str, ...]) -> dict[str, jax.Array]:
    """A train step's metrics as every agent returns them: float32 scalars plus ``loss/finite``
    over the named ``losses``."""
    metrics = {**metrics, "loss/finite": finite_flag(metrics, losses)}
    return {name: jnp.asarray(value).astype(jnp.float32) for name, value in metrics.items()}


@functools.cache
def networks(config: ml_collections.FrozenConfigDict, action_dim: int) -> Networks:
    """The actor and twin critic of a SAC config (``hidden_dim``, ``log_std_min`` /
    ``log_std_max``, ``actor_output_scale``, ``compute_dtype``), built once per (config, action_dim)."""
    dtype = compute_dtype(config.compute_dtype)
    return Networks(
        actor=Actor(action_dim, config.hidden_dim, config.log_std_min, config.log_std_max, dtype,
                    config.actor_output_scale),
        critic=TwinCritic(config.hidden_dim, 2, dtype))


def target_entropy(config: ml_collections.FrozenConfigDict, action_dim: int) -> float:
    """The config's ``target_entropy``, or −action_dim where it is None."""
    return -float(action_dim) if config.target_entropy is None else float(config.target_entropy)


def check_config(config: ml_collections.ConfigDict) -> None:
    """The SAC fields of a merged config: a window's transitions fit in it (``sac_transitions +
    n_step <= seq_len``) and ``actor_output_scale`` is a finite number >= 0."""
    if config.sac_transitions < 1 or config.n_step < 1 or (
            config.sac_transitions + config.n_step > config.seq_len):
        raise ValueError(f"sac_transitions + n_step <= seq_len is required (each >= 1); got "
                         f"{config.sac_transitions} + {config.n_step} and seq_len {config.seq_len}")
    scale = config.actor_output_scale
    if isinstance(scale, bool) or not isinstance(scale, int | float) or not 0.0 <= scale < float("inf"):
        raise ValueError(f"actor_output_scale must be a finite number >= 0, got {scale!r}")


def new_state(key: jax.Array, config: ml_collections.ConfigDict,
              observations: Mapping[str, tuple[tuple[int, ...], Any]], action_dim: int,
              input_dim: int, model: TrainState | None) -> AgentState:
    """Fresh actor, twin critic (and its target copy) and α train states for SAC on
    ``input_dim``-vectors, beside ``model`` (None for an agent without a latent model)."""
    key_actor, key_critic = jax.random.split(key)
    modules = networks(ml_collections.FrozenConfigDict(config), action_dim)
    inputs = jnp.zeros((1, input_dim))
    actor = TrainState.create(modules.actor.init(key_actor, inputs), config.actor_lr)
    critic = TrainState.create(modules.critic.init(key_critic, inputs, jnp.zeros((1, action_dim))),
                               config.critic_lr)
    alpha = TrainState.create(jnp.asarray(config.init_log_alpha, jnp.float32), config.alpha_lr)
    return AgentState.create(config, observations, action_dim, critic=critic, actor=actor, alpha=alpha,
                             model=model)


def window_transitions(latents: jax.Array, batch: Mapping[str, jax.Array], gamma: float,
                       num_transitions: int = 1, n_step: int = 1) -> Transition:
    """SAC transitions from inputs (B, L, z) of windows of L steps (posterior latents, or state
    vectors), stop-gradient.

    Transition j (the last ``num_transitions`` starts that leave room for ``n_step`` steps,
    j = L − n_step − num_transitions + 1 … L − n_step) is ``(z[j−1], action[j], R_j, z[j+m−1])``
    with the m-step return ``R_j = Σ_{i<m} γ^i reward[j+i]`` and discount
    ``γ^m·(1 − is_terminal[j+m−1])``, where m ≤ n_step stops early at an episode end (a terminal
    step, or the next step being ``is_first``: a time-limit truncation, bootstrapped). Weight 0
    where ``is_first[j]`` (no transition into step j). With 1 and 1 this is the paper's
    ``(z[T−1], action[T], reward[T], z[T])``. Fields are flattened to (B·num_transitions, ...).
    """
    latents = jax.lax.stop_gradient(latents)
    steps = latents.shape[1]
    starts = jnp.arange(steps - n_step - num_transitions + 1, steps - n_step + 1)  # (K,)
    reward = batch["reward"]  # (B, L)
    is_first = batch["is_first"].astype(jnp.float32)
    is_terminal = batch["is_terminal"].astype(jnp.float32)
    alive = jnp.ones((latents.shape[0], num_transitions), jnp.float32)  # (B, K) step j+i included
    ret = jnp.zeros_like(alive)
    last = jnp.broadcast_to(starts, alive.shape)  # (B, K) index of the bootstrap latent
    horizon = jnp.zeros_like(alive)  # (B, K) steps included, m
    for i in range(n_step):
        index = starts + i
        if i > 0:
            alive = alive * (1.0 - is_first[:, index]) * (1.0 - is_terminal[:, index - 1])
        ret = ret + alive * gamma**i * reward[:, index]
        last = jnp.where(alive > 0, index, last)
        horizon = horizon + alive
    take = lambda x, index: jnp.take_along_axis(x, index.reshape(index.shape + (1,) * (x.ndim - 2)), axis=1)
    flat = lambda x: x.reshape((-1,) + x.shape[2:])  # (B, K, ...) -> (B·K, ...)
    return Transition(
        latent=flat(latents[:, starts - 1]), action=flat(batch["action"][:, starts]),
        reward=flat(ret), next_latent=flat(take(latents, last)),
        discount=flat(gamma**horizon * (1.0 - take(is_terminal, last))),
        weight=flat(1.0 - is_first[:, starts]))


def update(state: AgentState, transition: Transition, key: jax.Array) -> tuple[AgentState, dict]:
    """Critic, actor and α Adam steps on ``transition`` and the Polyak update of the target
    critic; ``state.step`` + 1. Shared by latent SAC and the state-based oracle."""
    config = state.config
    modules = networks(config, state.action_dim)
    key_critic, key_actor = jax.random.split(key)
    log_alpha = state.alpha.params
    (_, critic_metrics), critic_grads = jax.value_and_grad(critic_loss, has_aux=True)(
        state.critic.params, state.target["critic"], state.actor.params, log_alpha, modules,
        transition, key_critic)
    critic = state.critic.apply_gradients(critic_grads)

    (_, (actor_metrics, log_prob)), actor_grads = jax.value_and_grad(actor_loss, has_aux=True)(
        state.actor.params, critic.params, log_alpha, modules, transition.latent, transition.weight,
        key_actor)
    actor = state.actor.apply_gradients(actor_grads)

    (_, alpha_metrics), alpha_grad = jax.value_and_grad(alpha_loss, has_aux=True)(
        log_alpha, log_prob, target_entropy(config, state.action_dim), transition.weight)
    metrics = {**critic_metrics, **actor_metrics, **alpha_metrics}
    metrics["batch/reward"] = weighted_mean(transition.reward, transition.weight)
    metrics["batch/valid_fraction"] = jnp.mean(transition.weight)
    new_state = state.replace(
        critic=critic, actor=actor, alpha=state.alpha.apply_gradients(alpha_grad),
        target={"critic": polyak_update(state.target["critic"], critic.params, config.tau)},
        step=state.step + 1)
    return new_state, metrics


def policy_action(state: AgentState, inputs: jax.Array, key: jax.Array, deterministic: bool) -> jax.Array:
    """π's action at inputs (..., z): tanh of the mean if ``deterministic``, else a sample (..., A)."""
    modules = networks(state.config, state.action_dim)
    if deterministic:
        mean, _ = modules.actor.apply(state.actor.params, inputs)
        return jnp.tanh(mean)
    return sample_action(modules, state.actor.params, inputs, key)[0]


def min_q(state: AgentState, inputs: jax.Array, action: jax.Array) -> jax.Array:
    """min_i Q_i(inputs, action) of the state's twin critic: (...)."""
    return jnp.min(networks(state.config, state.action_dim).critic.apply(state.critic.params, inputs, action),
                   axis=0)
