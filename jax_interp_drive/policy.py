"""Trained policies anyone can load: ``load_policy(run_dir)`` and an SB3-style ``predict``.

``load_policy`` reads a run directory's ``config.json`` and the ``agent`` item of one checkpoint
(its newest valid one by default), with the agent's structure built abstractly (``jax.eval_shape``)
from what the checkpoint says the agent observes: no environment is built, neither the replay nor
the host state is read, and nothing is written. The policy then acts on the raw observation dict
of the run's environment (:meth:`Policy.make_env`), running the agent's filter (its latent or
recurrent state) itself. The config and every parameter are checked at load: a mistyped or
unknown field, or a non-finite leaf, is one error naming it::

    policy = load_policy("runs/urban_cpu_20261213-131118")
    env = policy.make_env()
    obs, info = env.reset(seed=0)
    action, state = policy.predict(obs)                      # the first step of an episode
    action, state = policy.predict(obs, state)               # later steps: pass the state back

``state`` (:class:`PolicyState`) is the filter state with the action that led to the next
observation and the carried PRNG key; ``episode_start=True`` (or ``state=None``) starts a new
episode. Agents with a latent model also decode what they see (``decode``) and imagine futures
(``predict_future``).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any, NamedTuple

import gymnasium as gym
import jax
import ml_collections
import numpy as np

from jax_interp_drive import acting, algorithms, envs, experiment
from jax_interp_drive.checkpoint import CheckpointError, Checkpointer
from jax_interp_drive.config import CONFIG_FILE, load_config


class PolicyState(NamedTuple):
    """What :meth:`Policy.predict` carries from one observation to the next (pass it back)."""

    filter: Any                 # the agent's filter state (latent, or LSTM carry and noise)
    prev_action: np.ndarray     # (A,) the action returned last: the one that leads to the next observation
    key: jax.Array              # the carried PRNG key, split once per step


class Policy:
    """An agent state restored from a checkpoint, acting on raw observations.

    Attributes: ``config`` (the run's experiment config), ``agent`` (its name), ``step`` (the
    checkpoint's environment step), ``agent_state``, ``algo`` (the agent's module) and
    ``inputs`` (the observations it reads).
    """

    def __init__(self, config: ml_collections.ConfigDict, step: int, agent_state: Any):
        self.config, self.step, self.agent_state = config, step, agent_state
        self.agent = config.agent
        self.algo = algorithms.get(config.agent)
        self.inputs = acting.policy_inputs(config[config.agent])
        self.action_dim = int(agent_state.action_dim)

    def initial_state(self, seed: int = 0) -> PolicyState:
        """The state before an episode's first observation; ``seed`` seeds its stochastic actions."""
        return PolicyState(self.algo.initial_filter_state(self.agent_state),
                           np.zeros(self.action_dim, np.float32), jax.random.key(seed))

    def predict(self, observation: Mapping[str, np.ndarray], state: PolicyState | None = None,
                episode_start: bool | None = None, deterministic: bool = False
                ) -> tuple[np.ndarray, PolicyState]:
        """The action for ``observation`` (the environment's raw dict) and the state to pass back.

        ``state=None`` or ``episode_start=True``: the observation starts an episode (the filter
        resets). ``deterministic``: the mean action (DQN: greedy) instead of a sample. Returns a
        float32 (A,) action in [-1, 1] (the environment's action) and the new state.
        """
        is_first = state is None or bool(episode_start)
        if state is None:
            state = self.initial_state()
        prev_action = np.zeros(self.action_dim, np.float32) if is_first else state.prev_action
        key, act_key = acting.split_key(state.key)
        action, filter_state = acting.policy_action(self.algo, self.agent_state, state.filter, observation,
                                                    prev_action, is_first, act_key, deterministic=deterministic)
        return action, PolicyState(filter_state, action, key)

    def decode(self, state: PolicyState) -> dict[str, np.ndarray]:
        """What the latent model reconstructs from the state's latent: name -> float32 (S, S, 3)
        image in [0, 1] (e.g. the bird-eye mask it "sees")."""
        self._require("decode")
        images = self.algo.decode(self.agent_state, state.filter.latent)
        return {name: np.asarray(image) for name, image in jax.device_get(images).items()}

    def predict_future(self, state: PolicyState, actions: np.ndarray, key: jax.Array | None = None
                       ) -> dict[str, np.ndarray]:
        """The open-loop prior rollout from the state's latent under ``actions`` (H, A), decoded:
        name -> float32 (H, S, S, 3) in [0, 1]. ``key`` defaults to one folded from the state's."""
        self._require("predict")
        key = jax.random.fold_in(state.key, 1) if key is None else key
        latents = self.algo.predict(self.agent_state, state.filter.latent,
                                         np.asarray(actions, np.float32), key)
        images = self.algo.decode(self.agent_state, latents)
        return {name: np.asarray(image) for name, image in jax.device_get(images).items()}

    def make_env(self, action_repeat: int | None = None) -> gym.Env:
        """The run's environment (its town, traffic, sensors), acting every ``action_repeat``
        ticks (default: as the run evaluated, ``eval.action_repeat``)."""
        repeat = self.config.eval.action_repeat if action_repeat is None else action_repeat
        return envs.make_env(self.config.env, action_repeat=repeat)

    @property
    def capabilities(self) -> frozenset[str]:
        """The agent's optional functions (``algorithms.OPTIONAL``), e.g. "decode", "predict"."""
        return self.algo.CAPABILITIES

    def _require(self, capability: str) -> None:
        if capability not in self.capabilities:
            raise ValueError(f"agent '{self.agent}' cannot {capability} (it has no latent model; its "
                             f"capabilities: {sorted(self.capabilities)})")


def load_policy(run_dir: str | Path, step: int | None = None) -> Policy:
    """The policy of ``run_dir`` at checkpoint ``step`` (default: the newest valid one).

    Raises:
      FileNotFoundError: ``run_dir`` has no ``config.json``.
      ValueError: ``config.json`` has an unknown field or a badly typed value (named by its path).
      CheckpointError: no (valid) checkpoint, another checkpoint format, a checkpoint that does
        not match the run's config, or a non-finite parameter (named by its leaf path).
    """

    run_dir = Path(run_dir)
    config = load_config(run_dir)
    try:
        experiment.validate_config(config)
    except ValueError as error:
        raise ValueError(f"{run_dir / CONFIG_FILE}: {error}") from None
    algo = algorithms.get(config.agent)
    agent_config = config[config.agent]

    def template(info: Mapping[str, Any]) -> Any:
        if info.get("agent") != config.agent:
            raise CheckpointError(f"the checkpoint in {run_dir} holds agent {info.get('agent')!r}, "
                                  f"its config.json says '{config.agent}'")
        spec = {name: tuple(shape) for name, (shape, _) in info["observation_spec"].items()}
        return jax.eval_shape(lambda: algo.init(jax.random.key(0), agent_config, spec,
                                                     info["action_dim"]))

    with Checkpointer(run_dir / "checkpoints", read_only=True) as checkpointer:
        step, agent_state, _ = checkpointer.restore(template, step, host=False)
    for path, leaf in jax.tree_util.tree_flatten_with_path(jax.device_get(agent_state))[0]:
        if np.issubdtype(np.asarray(leaf).dtype, np.inexact) and not np.all(np.isfinite(leaf)):
            raise CheckpointError(f"checkpoint step {step} in {run_dir / 'checkpoints'}: agent leaf "
                                  f"{jax.tree_util.keystr(path)} is not finite (a diverged state "
                                  f"cannot act): load another step")
    return Policy(config, step, agent_state)
