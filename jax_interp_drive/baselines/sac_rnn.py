"""Recurrent SAC: the SAC losses of ``sac.py`` on the features of the shared recurrent encoder.

The encoder is trained by the critic's squared TD loss; the tanh-Gaussian actor (``networks.Actor``)
and the temperature read its features with the gradient stopped. The target of the last
transition uses the target encoder's features h̄_T for both the target twin critic and the
next action a' ~ π(·|h̄_T); α is learned from log α = 0 towards entropy −dim(A). All targets
(encoder and critics) move by τ every step.
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import partial
from typing import Any

import jax
import jax.numpy as jnp
import ml_collections
import optax

from jax_interp_drive import sac
from jax_interp_drive.baselines import recurrent
from jax_interp_drive.baselines.recurrent import CAPABILITIES, FilterState, State, initial_filter_state
from jax_interp_drive.networks import Actor, TwinCritic, tanh_gaussian

__all__ = ["default_config", "init", "train_step", "initial_filter_state", "act", "CAPABILITIES"]


def default_config() -> ml_collections.ConfigDict:
    """SAC: lr 3e-4 for actor, critic and α; α learned from log α = 0."""
    config = recurrent.base_config()
    config.update({"actor_lr": 3e-4, "critic_lr": 3e-4, "alpha_lr": 3e-4, "init_log_alpha": 0.0})
    return config


def _networks(config: ml_collections.FrozenConfigDict, action_dim: int) -> sac.Networks:
    return sac.Networks(actor=Actor(action_dim, config.hidden_dim), critic=TwinCritic(config.hidden_dim))


def init(key: jax.Array, config: Any, observation_spec: Mapping[str, tuple[int, int, int]],
         action_dim: int) -> State:
    """Fresh parameters (``config`` overrides :func:`default_config`), targets equal to them."""
    config = recurrent.make_config(default_config(), config)
    recurrent.check_observation_spec(config, observation_spec)
    networks = _networks(config, action_dim)
    encoder_key, critic_key, actor_key = jax.random.split(key, 3)
    features = jnp.zeros((1, config.output_dim))
    params = {"encoder": recurrent.init_encoder(encoder_key, config, action_dim),
              "critic": networks.critic.init(critic_key, features, jnp.zeros((1, action_dim))),
              "actor": networks.actor.init(actor_key, features),
              "log_alpha": jnp.asarray(config.init_log_alpha, jnp.float32)}
    targets = {k: jax.tree.map(jnp.copy, params[k]) for k in ("encoder", "critic")}
    opt_state = {"critic": optax.adam(config.critic_lr).init({k: params[k] for k in ("encoder", "critic")}),
                 "actor": optax.adam(config.actor_lr).init(params["actor"]),
                 "alpha": optax.adam(config.alpha_lr).init(params["log_alpha"])}
    return State(params, targets, opt_state, jnp.zeros((), jnp.int32), config, action_dim)


def train_step(state: State, batch: Mapping[str, Any], key: jax.Array) -> tuple[State, dict[str, jax.Array]]:
    """One jitted critic (with encoder), actor and temperature update, then the Polyak target
    update (``state`` donated); the batch is validated on the host first."""
    return _train_step_jit(state, recurrent.validate_batch(state, batch), key)


def _train_step(state: State, batch: Mapping[str, jax.Array], key: jax.Array) -> tuple[State, dict[str, jax.Array]]:
    config, params = state.config, state.params
    networks = _networks(config, state.action_dim)
    last = recurrent.last_transition(batch, config.gamma)
    critic_key, actor_key = jax.random.split(key)
    next_features = jax.lax.stop_gradient(
        recurrent.features_at(state.target_params["encoder"], config, batch, 0))  # (B, H)

    def critic_loss(trained: dict) -> tuple[jax.Array, tuple[dict, jax.Array]]:
        features = recurrent.features_at(trained["encoder"], config, batch, 1)  # (B, H)
        transition = sac.Transition(features, last.action, last.reward, next_features, last.discount, last.weight)
        loss, metrics = sac.critic_loss(trained["critic"], state.target_params["critic"], params["actor"],
                                        params["log_alpha"], networks, transition, critic_key)
        return loss, (metrics, features)

    trained = {k: params[k] for k in ("encoder", "critic")}
    (_, (critic_metrics, features)), grads = jax.value_and_grad(critic_loss, has_aux=True)(trained)
    trained, critic_opt = recurrent.adam_step(trained, state.opt_state["critic"], grads, config.critic_lr)
    features = jax.lax.stop_gradient(features)

    (_, (actor_metrics, log_prob)), actor_grads = jax.value_and_grad(sac.actor_loss, has_aux=True)(
        params["actor"], trained["critic"], params["log_alpha"], networks, features, last.weight, actor_key)
    actor_params, actor_opt = recurrent.adam_step(params["actor"], state.opt_state["actor"], actor_grads,
                                                  config.actor_lr)
    (_, alpha_metrics), alpha_grad = jax.value_and_grad(sac.alpha_loss, has_aux=True)(
        params["log_alpha"], log_prob, -float(state.action_dim), last.weight)
    log_alpha, alpha_opt = recurrent.adam_step(params["log_alpha"], state.opt_state["alpha"], alpha_grad,
                                               config.alpha_lr)

    new_params = {**trained, "actor": actor_params, "log_alpha": log_alpha}
    new_targets = sac.polyak_update(state.target_params, {k: trained[k] for k in ("encoder", "critic")},
                                    config.tau)
    new_state = state.replace(params=new_params, target_params=new_targets,
                              opt_state={"critic": critic_opt, "actor": actor_opt, "alpha": alpha_opt},
                              step=state.step + 1)
    metrics = {**critic_metrics, **actor_metrics, **alpha_metrics}
    return new_state, {**metrics, "loss/finite": sac.finite_flag(metrics, sac.SAC_LOSSES)}


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


@partial(jax.jit, static_argnames="deterministic")
def act(state: State, filter_state: FilterState, observation: Mapping[str, jax.Array], prev_action: jax.Array,
        is_first: jax.Array, key: jax.Array, deterministic: bool = False) -> tuple[jax.Array, FilterState]:
    """a ~ π(·|h_t) (tanh of the mean when ``deterministic``) -> action (..., A) in (−1, 1)."""
    config = state.config
    features, carry = recurrent.filter_step(state.params["encoder"], config, filter_state.carry, observation,
                                            prev_action, is_first)
    mean, log_std = _networks(config, state.action_dim).actor.apply(state.params["actor"], features)
    action = jnp.tanh(mean) if deterministic else tanh_gaussian(mean, log_std).sample(seed=key)
    return action, filter_state.replace(carry=carry)
