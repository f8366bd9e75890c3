"""Soft actor-critic on latents: critic, actor and temperature losses, Polyak update.

Pure functions of parameters and arrays; the agent composes them inside its one jitted step.
Each loss averages over transitions with a per-transition ``weight`` (0 where a window has no
valid last transition), so the losses are well defined for any mix of weights. Metric names follow
the scheme every agent uses: ``critic/…``, ``actor/…``, ``alpha/…`` (and ``model/…``, ``batch/…``,
``loss/finite``).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp

from jax_interp_drive.networks import Actor, TwinCritic, tanh_gaussian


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
