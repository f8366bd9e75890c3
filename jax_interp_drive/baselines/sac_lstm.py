"""SAC-LSTM (registered as ``sac``): the SAC losses of ``sac.py`` on the shared recurrent encoder.

The encoder is trained by the critic's squared TD loss; the tanh-Gaussian actor (``networks.Actor``)
and the temperature read its features with the gradient stopped. The target of the last
transition uses the target encoder's features h̄_T for both the target twin critic and the
next action a' ~ π(·|h̄_T); α is learned from log α = 0 towards entropy −dim(A). All targets
(encoder and critics) move by τ every step.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections

from jax_interp_drive import sac, train_state
from jax_interp_drive.baselines import recurrent
from jax_interp_drive.baselines.recurrent import CAPABILITIES, initial_filter_state
from jax_interp_drive.networks import Actor, TwinCritic, tanh_gaussian
from jax_interp_drive.train_state import AgentState, TrainState

__all__ = ["default_config", "init", "train_step", "initial_filter_state", "act", "CAPABILITIES"]


def default_config() -> ml_collections.ConfigDict:
    """SAC: lr 3e-4 for actor, critic and α; α learned from log α = 0."""
    config = recurrent.base_config()
    config.update({"actor_lr": 3e-4, "critic_lr": 3e-4, "alpha_lr": 3e-4, "init_log_alpha": 0.0})
    return config


@functools.cache
def networks(config: ml_collections.FrozenConfigDict, action_dim: int) -> sac.Networks:
    """The actor and twin critic heads of a config, built once per (config, action_dim)."""
    return sac.Networks(actor=Actor(action_dim, config.hidden_dim), critic=TwinCritic(config.hidden_dim))


def check_config(config: Any) -> None:
    """The rules of a config alone (the shared recurrent ones); ValueError naming the field."""
    recurrent.make_config(default_config(), config)


def init(key: jax.Array, config: Any, observation_spec: Mapping[str, tuple[int, int, int]],
         action_dim: int) -> AgentState:
    """Fresh critic (encoder and twin critic), actor and α train states (``config`` overrides
    :func:`default_config`), the target critic equal to the critic."""
    config = recurrent.make_config(default_config(), config)
    observations = recurrent.input_spec(config, observation_spec)
    heads = networks(config, action_dim)
    encoder_key, critic_key, actor_key = jax.random.split(key, 3)
    features = jnp.zeros((1, config.output_dim))
    critic_params = {"encoder": recurrent.init_encoder(encoder_key, config, observations, action_dim),
                     "critic": heads.critic.init(critic_key, features, jnp.zeros((1, action_dim)))}
    return AgentState.create(
        config, observations, action_dim, critic=TrainState.create(critic_params, config.critic_lr),
        actor=TrainState.create(heads.actor.init(actor_key, features), config.actor_lr),
        alpha=TrainState.create(jnp.asarray(config.init_log_alpha, jnp.float32), config.alpha_lr))


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array
               ) -> tuple[AgentState, dict[str, jax.Array]]:
    """One jitted critic (with encoder), actor and temperature update, then the Polyak target
    update (``state`` donated); the batch is validated on the host first."""
    return _train_step_jit(state, train_state.validate_batch(state, batch), key)


def _train_step(state: AgentState, batch: Mapping[str, jax.Array], key: jax.Array
                ) -> tuple[AgentState, dict[str, jax.Array]]:
    config, targets, log_alpha = state.config, state.target["critic"], state.alpha.params
    heads = networks(config, state.action_dim)
    last = recurrent.last_transition(batch, config.gamma)
    critic_key, actor_key = jax.random.split(key)
    next_features = jax.lax.stop_gradient(
        recurrent.features_at(targets["encoder"], config, batch, 0))  # (B, H)

    def critic_loss(trained: dict) -> tuple[jax.Array, tuple[dict, jax.Array]]:
        features = recurrent.features_at(trained["encoder"], config, batch, 1)  # (B, H)
        transition = sac.Transition(features, last.action, last.reward, next_features, last.discount, last.weight)
        loss, metrics = sac.critic_loss(trained["critic"], targets["critic"], state.actor.params,
                                        log_alpha, heads, transition, critic_key)
        return loss, (metrics, features)

    (_, (critic_metrics, features)), grads = jax.value_and_grad(critic_loss, has_aux=True)(state.critic.params)
    critic = state.critic.apply_gradients(grads)
    features = jax.lax.stop_gradient(features)

    (_, (actor_metrics, log_prob)), actor_grads = jax.value_and_grad(sac.actor_loss, has_aux=True)(
        state.actor.params, critic.params["critic"], log_alpha, heads, features, last.weight, actor_key)
    (_, alpha_metrics), alpha_grad = jax.value_and_grad(sac.alpha_loss, has_aux=True)(
        log_alpha, log_prob, -float(state.action_dim), last.weight)

    new_state = state.replace(critic=critic, actor=state.actor.apply_gradients(actor_grads),
                              alpha=state.alpha.apply_gradients(alpha_grad),
                              target={"critic": sac.polyak_update(targets, critic.params, config.tau)},
                              step=state.step + 1)
    return new_state, sac.step_metrics({**critic_metrics, **actor_metrics, **alpha_metrics}, sac.SAC_LOSSES)


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def _act_head(state, filter_state, features, carry, is_first, key, deterministic):
    """a ~ π(·|h_t) (tanh of the mean when ``deterministic``) -> action (..., A) in (−1, 1)
    (inputs checked on the host, then one jitted core: ``recurrent.make_act``)."""
    mean, log_std = networks(state.config, state.action_dim).actor.apply(state.actor.params, features)
    action = jnp.tanh(mean) if deterministic else tanh_gaussian(mean, log_std).sample(seed=key)
    return action, filter_state.replace(carry=carry)


act = recurrent.make_act(_act_head)
