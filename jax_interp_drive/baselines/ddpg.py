"""Recurrent DDPG — and the deterministic actor-critic update that TD3 configures (``td3.py``).

Networks: the shared recurrent encoder (``recurrent.py``) trained by the critic loss, a critic
ensemble (``num_critics`` heads Q(h, a), one for DDPG) and a deterministic tanh actor head on the
encoder's features (gradient stopped). Targets: Polyak copies of encoder, critics and actor.

Per step (one jit): y = r + discount · min_i Q̄_i(h̄_T, clip(π̄(h̄_T) + clip(N(0, target_noise),
±target_noise_clip), ±1)); critic loss Σ_i l(Q_i(h_{T−1}, a_T) − y) with l = Huber (DDPG) or
½·squared (TD3); every ``policy_delay``-th step the actor maximises Q_1(h_{T−1}, π(h_{T−1})) and
the targets move by τ.

Exploration noise x ← (1 − damping)·x + σ·N(0, I), reset to 0 at an episode start: an
Ornstein–Uhlenbeck process for DDPG (σ 0.2, damping 0.15); damping 1 makes it the
uncorrelated Gaussian noise of TD3 (σ 0.1).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive import train_state
from jax_interp_drive.baselines import recurrent
from jax_interp_drive.baselines.recurrent import CAPABILITIES, FilterState, initial_filter_state
from jax_interp_drive.networks import TwinCritic
from jax_interp_drive.sac import polyak_update, step_metrics, weighted_mean
from jax_interp_drive.train_state import AgentState, TrainState

__all__ = ["default_config", "init", "train_step", "initial_filter_state", "act", "CAPABILITIES",
           "DeterministicActor"]


def default_config() -> ml_collections.ConfigDict:
    """DDPG: one critic, Huber TD loss, OU noise σ 0.2 damping 0.15, no delay or smoothing."""
    config = recurrent.base_config()
    config.update({
        "actor_lr": 3e-4,
        "critic_lr": 3e-4,
        "td_loss": "huber",
        "num_critics": 1,
        "policy_delay": 1,  # actor and target updates every this many train steps
        "target_noise": 0.0,  # std of the target-policy smoothing noise
        "target_noise_clip": 0.0,
        "exploration_noise": 0.2,  # σ of the acting noise
        "noise_damping": 0.15,  # 1.0: white Gaussian noise
    })
    return config


class DeterministicActor(nn.Module):
    """features (..., H) -> action (..., A) in (−1, 1): Dense → Dense (relu) → tanh."""

    action_dim: int
    hidden_dim: int = 256

    @nn.compact
    def __call__(self, features: jax.Array) -> jax.Array:
        x = features
        for _ in range(2):
            x = nn.relu(nn.Dense(self.hidden_dim)(x))
        return jnp.tanh(nn.Dense(self.action_dim)(x))


@functools.cache
def networks(config: ml_collections.FrozenConfigDict, action_dim: int) -> tuple[TwinCritic, DeterministicActor]:
    """The critic ensemble and the actor of a config, built once per (config, action_dim)."""
    return TwinCritic(config.hidden_dim, config.num_critics), DeterministicActor(action_dim, config.hidden_dim)


def _check_config(config: ml_collections.FrozenConfigDict) -> None:
    if config.num_critics < 1 or config.policy_delay < 1:
        raise ValueError(f"num_critics and policy_delay must be >= 1, got {config.num_critics}, {config.policy_delay}")
    for name in ("target_noise", "target_noise_clip", "exploration_noise"):
        if config[name] < 0.0:
            raise ValueError(f"config.{name} must be >= 0, got {config[name]}")
    if not 0.0 < config.noise_damping <= 1.0:
        raise ValueError(f"config.noise_damping must be in (0, 1], got {config.noise_damping}")


def check_config(config: Any, defaults: ml_collections.ConfigDict | None = None) -> None:
    """The rules of a config alone (the shared recurrent ones, critics, delay, noise)."""
    _check_config(recurrent.make_config(default_config() if defaults is None else defaults, config))


def init(key: jax.Array, config: Any, observation_spec: Mapping[str, tuple[int, int, int]],
         action_dim: int) -> AgentState:
    """Fresh DDPG parameters (``config`` overrides :func:`default_config`)."""
    return init_with_defaults(key, default_config(), config, observation_spec, action_dim)


def init_with_defaults(key: jax.Array, defaults: ml_collections.ConfigDict, config: Any,
                       observation_spec: Mapping[str, tuple[int, int, int]], action_dim: int) -> AgentState:
    """Fresh critic (encoder and critic heads) and actor train states, targets equal to them;
    ``config`` overrides ``defaults``."""
    config = recurrent.make_config(defaults, config)
    _check_config(config)
    observations = recurrent.input_spec(config, observation_spec)
    critic, actor = networks(config, action_dim)
    encoder_key, critic_key, actor_key = jax.random.split(key, 3)
    features = jnp.zeros((1, config.output_dim))
    critic_params = {"encoder": recurrent.init_encoder(encoder_key, config, observations, action_dim),
                     "critic": critic.init(critic_key, features, jnp.zeros((1, action_dim)))}
    return AgentState.create(config, observations, action_dim, critic=TrainState.create(critic_params, config.critic_lr),
                             actor=TrainState.create(actor.init(actor_key, features), config.actor_lr),
                             targets=("critic", "actor"))


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array
               ) -> tuple[AgentState, dict[str, jax.Array]]:
    """One jitted critic update, and on every ``policy_delay``-th step an actor and target update
    (``state`` donated); the batch is validated on the host first."""
    return _train_step_jit(state, train_state.validate_batch(state, batch), key)


def _train_step(state: AgentState, batch: Mapping[str, jax.Array], key: jax.Array
                ) -> tuple[AgentState, dict[str, jax.Array]]:
    config, targets = state.config, state.target
    critic, actor = networks(config, state.action_dim)
    transition = recurrent.last_transition(batch, config.gamma)

    next_features = recurrent.features_at(targets["critic"]["encoder"], config, batch, 0)  # (B, H)
    next_action = actor.apply(targets["actor"], next_features)  # (B, A)
    smoothing = jnp.clip(config.target_noise * jax.random.normal(key, next_action.shape),
                         -config.target_noise_clip, config.target_noise_clip)
    next_action = jnp.clip(next_action + smoothing, -1.0, 1.0)
    next_q = jnp.min(critic.apply(targets["critic"]["critic"], next_features, next_action), axis=0)  # (B,)
    target = transition.reward + transition.discount * next_q  # (B,)

    def critic_loss(trained: dict) -> tuple[jax.Array, tuple[jax.Array, jax.Array]]:
        features = recurrent.features_at(trained["encoder"], config, batch, 1)  # (B, H)
        q = critic.apply(trained["critic"], features, transition.action)  # (num_critics, B)
        return recurrent.td_loss(q, target, transition.weight, config.td_loss), (features, q)

    (loss, (features, q)), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic.params)
    trained = state.critic.apply_gradients(grads)
    features = jax.lax.stop_gradient(features)

    def actor_loss(actor_params: dict) -> jax.Array:
        q_policy = critic.apply(trained.params["critic"], features, actor.apply(actor_params, features))[0]  # (B,)
        return -weighted_mean(q_policy, transition.weight)

    policy_loss, actor_grads = jax.value_and_grad(actor_loss)(state.actor.params)
    is_policy_step = (state.step + 1) % config.policy_delay == 0
    new_actor = recurrent.select(is_policy_step, state.actor.apply_gradients(actor_grads), state.actor)
    online = {"critic": trained.params, "actor": new_actor.params}
    new_targets = recurrent.select(is_policy_step, polyak_update(targets, online, config.tau), targets)
    metrics = {"critic/loss": loss, "actor/loss": policy_loss,
               "critic/q": weighted_mean(jnp.mean(q, axis=0), transition.weight),
               "critic/target_q": weighted_mean(target, transition.weight),
               "actor/updated": is_policy_step.astype(jnp.float32)}
    new_state = state.replace(critic=trained, actor=new_actor, target=new_targets, step=state.step + 1)
    return new_state, step_metrics(metrics, ("critic/loss", "actor/loss"))


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def _act_head(state, filter_state, features, carry, is_first, key, deterministic):
    """π(h_t) plus the exploration noise (none when ``deterministic``) -> action (..., A) in [−1, 1]
    (inputs checked on the host, then one jitted core: ``recurrent.make_act``)."""
    config = state.config
    _, actor = networks(config, state.action_dim)
    action = actor.apply(state.actor.params, features)  # (..., A)
    noise = jnp.where(jnp.asarray(is_first)[..., None], 0.0, filter_state.noise)  # (..., A)
    if not deterministic:
        noise = (1.0 - config.noise_damping) * noise + config.exploration_noise * jax.random.normal(key, noise.shape)
        action = jnp.clip(action + noise, -1.0, 1.0)
    return action, FilterState(carry, noise)


act = recurrent.make_act(_act_head)
