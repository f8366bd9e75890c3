"""Recurrent DQN over the 9 discrete actions acc {−3, 0, 3} m/s² × steer {−0.2, 0, 0.2} rad.

The Q-network is the shared recurrent encoder (``recurrent.py``) and a Dense layer to one value
per action. ``act`` returns the continuous, normalised equivalent of the chosen index (acc/3,
steer/0.3 — the action the environment and the replay receive); ``train_step`` maps the stored
action back to its index by nearest table row on the device (so it runs under the data-parallel
learner), rejects a host batch with an action that is not in the table, and counts such actions
of a device batch in the metric ``batch/off_table_actions``.
TD target y = reward_scale · r + discount · max_a Q̄(h̄_T, a) from the target network (Polyak τ
every step), Huber loss (δ = 1) on Q(h_{T−1}, index(a_T)); ε-greedy exploration (ε = 0.1). The
reward scale (1 by default) sets the Q-values' scale against Huber's δ: the greedy policy only
compares them, so a scaled reward changes the learning, not what is optimal.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jax_interp_drive import train_state
from jax_interp_drive.baselines import recurrent
from jax_interp_drive.baselines.recurrent import initial_filter_state
from jax_interp_drive.envs import DiscreteActions
from jax_interp_drive.envs import default_config as env_default_config
from jax_interp_drive.sac import polyak_update, step_metrics, weighted_mean
from jax_interp_drive.train_state import AgentState, TrainState

__all__ = ["default_config", "init", "train_step", "initial_filter_state", "act", "ACTIONS",
           "index_to_action", "action_to_index", "random_action", "CAPABILITIES"]

CAPABILITIES = frozenset({"random_action"})   # the random phase draws rows of the action table

_ENV = env_default_config()
# (9, 2) normalised [acc, steer], row i = DiscreteActions' action i (acc index i // 3, steer i % 3).
ACTIONS = np.array([[acc / _ENV.max_acc, steer / _ENV.max_steer] for acc in DiscreteActions.ACCELERATIONS
                    for steer in DiscreteActions.STEERINGS], np.float32)
NUM_ACTIONS = ACTIONS.shape[0]
Q_HEAD = nn.Dense(NUM_ACTIONS)  # features (..., output_dim) -> Q (..., 9)


def default_config() -> ml_collections.ConfigDict:
    """DQN: lr 1e-3, ε 0.1, Huber TD loss, Polyak target network."""
    config = recurrent.base_config()
    config.update({"lr": 1e-3, "epsilon": 0.1, "td_loss": "huber", "reward_scale": 1.0, "action_tolerance": 1e-4})
    return config


def random_action(rng: np.random.Generator) -> np.ndarray:
    """A uniformly random row of the action table (the warm-up phase's action), (2,) float32."""
    return ACTIONS[rng.integers(NUM_ACTIONS)].copy()


def index_to_action(index: jax.Array) -> jax.Array:
    """Discrete index (...) int -> normalised continuous action (..., 2) float32."""
    return jnp.asarray(ACTIONS)[index]


def action_to_index(action: np.ndarray, tolerance: float = 1e-4) -> np.ndarray:
    """Continuous action (..., 2) -> index (...) int32 of the table row within ``tolerance``.

    Raises:
      ValueError: naming the first action that matches no row of the table.
    """
    action = np.asarray(action, np.float32)
    if action.shape[-1:] != (ACTIONS.shape[1],):
        raise ValueError(f"DQN actions must be (..., {ACTIONS.shape[1]}), got {action.shape}")
    distance = np.max(np.abs(action[..., None, :] - ACTIONS), axis=-1)  # (..., 9)
    matched = np.min(distance, axis=-1) <= tolerance
    if not np.all(matched):
        bad = action[~matched][0]
        raise ValueError(f"action {bad.tolist()} is not one of DQN's {NUM_ACTIONS} discrete actions "
                         f"(tolerance {tolerance}); were the actions collected by another policy?")
    return np.argmin(distance, axis=-1).astype(np.int32)


def check_config(config: Any) -> None:
    """The rules of a config alone (the shared recurrent ones and ε); ValueError naming the field."""
    config = recurrent.make_config(default_config(), config)
    if not 0.0 <= config.epsilon <= 1.0:
        raise ValueError(f"config.epsilon must be in [0, 1], got {config.epsilon}")
    if not config.reward_scale > 0.0:
        raise ValueError(f"config.reward_scale must be > 0, got {config.reward_scale}")


def init(key: jax.Array, config: Any, observation_spec: Mapping[str, tuple[int, int, int]],
         action_dim: int) -> AgentState:
    """Fresh parameters (``config`` overrides :func:`default_config`), target equal to them: the
    Q-network (encoder and Q head) is the state's critic; there is no actor or α."""
    if action_dim != ACTIONS.shape[1]:
        raise ValueError(f"DQN's discrete table is for action_dim {ACTIONS.shape[1]}, got {action_dim}")
    config = recurrent.make_config(default_config(), config)
    check_config(config)
    observations = recurrent.input_spec(config, observation_spec)
    encoder_key, q_key = jax.random.split(key)
    params = {"encoder": recurrent.init_encoder(encoder_key, config, observations, action_dim),
              "q": Q_HEAD.init(q_key, jnp.zeros((1, config.output_dim)))}
    return AgentState.create(config, observations, action_dim, critic=TrainState.create(params, config.lr))


def table_index(action: jax.Array, tolerance: float) -> tuple[jax.Array, jax.Array]:
    """On the device: action (..., 2) -> (index (...) int32 of the nearest table row, the number
    of actions farther than ``tolerance`` from every row, () float32)."""
    distance = jnp.max(jnp.abs(action[..., None, :] - jnp.asarray(ACTIONS)), axis=-1)  # (..., 9)
    off_table = jnp.sum(jnp.min(distance, axis=-1) > tolerance).astype(jnp.float32)
    return jnp.argmin(distance, axis=-1).astype(jnp.int32), off_table


def train_step(state: AgentState, batch: Mapping[str, Any], key: jax.Array
               ) -> tuple[AgentState, dict[str, jax.Array]]:
    """Validates the batch on the host (a host batch's ``action[:, -1]`` must be rows of the
    table: ValueError naming one that is not), then runs the jitted TD update (``state``
    donated), which indexes the actions on the device."""
    batch = train_state.validate_batch(state, batch)
    if isinstance(batch["action"], np.ndarray):
        action_to_index(batch["action"][:, -1], state.config.action_tolerance)
    return _train_step_jit(state, batch, key)


def _train_step(state: AgentState, batch: Mapping[str, jax.Array], key: jax.Array
                ) -> tuple[AgentState, dict[str, jax.Array]]:
    del key  # the update is deterministic
    config, targets = state.config, state.target["critic"]
    last = recurrent.last_transition(batch, config.gamma)
    action_index, off_table = table_index(last.action, config.action_tolerance)  # (B,), ()
    next_features = recurrent.features_at(targets["encoder"], config, batch, 0)  # (B, H)
    next_q = jnp.max(Q_HEAD.apply(targets["q"], next_features), axis=-1)  # (B,)
    target = config.reward_scale * last.reward + last.discount * next_q  # (B,)

    def loss_fn(params: dict) -> tuple[jax.Array, jax.Array]:
        features = recurrent.features_at(params["encoder"], config, batch, 1)  # (B, H)
        q_all = Q_HEAD.apply(params["q"], features)  # (B, 9)
        q = jnp.take_along_axis(q_all, action_index[:, None], axis=-1)[:, 0]  # (B,)
        return recurrent.td_loss(q, target, last.weight, config.td_loss), q

    (loss, q), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.critic.params)
    critic = state.critic.apply_gradients(grads)
    new_state = state.replace(critic=critic, target={"critic": polyak_update(targets, critic.params, config.tau)},
                              step=state.step + 1)
    metrics = {"critic/loss": loss, "critic/q": weighted_mean(q, last.weight),
               "critic/target_q": weighted_mean(target, last.weight), "batch/off_table_actions": off_table}
    return new_state, step_metrics(metrics, ("critic/loss",))


_train_step_jit = jax.jit(_train_step, donate_argnums=0)


def _act_head(state, filter_state, features, carry, is_first, key, deterministic):
    """ε-greedy (greedy when ``deterministic``) index -> its continuous action (..., 2) in [−1, 1]
    (inputs checked on the host, then one jitted core: ``recurrent.make_act``)."""
    config = state.config
    index = jnp.argmax(Q_HEAD.apply(state.critic.params["q"], features), axis=-1)  # (...)
    if not deterministic:
        explore_key, index_key = jax.random.split(key)
        random_index = jax.random.randint(index_key, index.shape, 0, NUM_ACTIONS)
        index = jnp.where(jax.random.uniform(explore_key, index.shape) < config.epsilon, random_index, index)
    return index_to_action(index), filter_state.replace(carry=carry)


act = recurrent.make_act(_act_head)
