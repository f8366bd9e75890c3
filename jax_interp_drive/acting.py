"""The one episode stepper: reset, random phase, the policy's action under the transfer guard, the
replay records of the step convention, and each episode's summary.

The inline collector (``collector.py``), every environment actor (``actors.py``) and the
evaluation episodes (``evaluation.py``) step their environments with :class:`EpisodeStepper`;
``load_policy`` acts with :func:`policy_action`, the same function. The caller owns the PRNG key
stream (it splits off the key of each step) and decides the random phase; the stepper owns the
episode: the observation acted on, the previous action, the agent's filter state, the episode's
return and length, and the generator of the random actions. Its :meth:`EpisodeStepper.state_dict`
is plain data (with an :class:`~jax_interp_drive.envs.EpisodeRecord` environment: the episode's
reset and actions, replayed on load), so the inline loop resumes bit-exactly.
"""

from __future__ import annotations

import json
import time
from collections.abc import Mapping
from typing import Any, NamedTuple

import flax.serialization
import gymnasium as gym
import jax
import numpy as np

from jax_interp_drive.envs import scenarios


@jax.jit
def split_key(key: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(carried key, key to use now), split on the device: no host scalar crosses to it."""
    carried, now = jax.random.split(key)
    return carried, now


def policy_inputs(agent_config) -> tuple[str, ...]:
    """The observations the policy reads: its images (or state) and its measurements."""
    return tuple(agent_config.inputs) + tuple(agent_config.get("measurements", ()))


def policy_action(algo, state: Any, filter_state: Any, obs: Mapping[str, np.ndarray],
                  prev_action: np.ndarray, is_first: bool, key: jax.Array,
                  deterministic: bool = False) -> tuple[np.ndarray, Any]:
    """One jitted ``algo.act`` from host values: the policy's input observations
    (:func:`policy_inputs`), the previous action and ``is_first`` go to the device in one
    explicit ``device_put``, the action comes back in one ``device_get``; nothing else crosses
    (safe under ``jax.transfer_guard("disallow")``). Returns (action float32 (A,), new filter state)."""
    inputs = policy_inputs(state.config)
    missing = [name for name in inputs if name not in obs]
    if missing:
        raise ValueError(f"the observation has no {', '.join(map(repr, missing))}: the policy reads "
                         f"{', '.join(inputs)} (the observation has {', '.join(obs)}); "
                         f"policy.make_env() makes an environment that provides them")
    device_obs, device_prev, device_first = jax.device_put(
        ({name: obs[name] for name in inputs}, prev_action, np.bool_(is_first)))
    action, filter_state = algo.act(state, filter_state, device_obs, device_prev, device_first, key,
                                    deterministic=deterministic)
    return np.asarray(jax.device_get(action), np.float32), filter_state


def random_action(algo, rng: np.random.Generator, action_dim: int) -> np.ndarray:
    """The random phase's action: the agent's own (capability ``random_action``, e.g. DQN's
    table rows), else uniform in [-1, 1]^A; float32 (A,)."""
    if "random_action" in algo.CAPABILITIES:
        return algo.random_action(rng)
    return rng.uniform(-1.0, 1.0, action_dim).astype(np.float32)


def episode_summary(episode_return: float, ticks: int, info: Mapping[str, Any]) -> dict[str, float]:
    """The statistics logged for a finished episode (its length in simulator ticks)."""
    return {"return": episode_return, "length_ticks": float(ticks),
            "collision": float(info.get("collision", False)),
            "route_completed": float(info.get("route_completed", False)),
            "route_progress": float(info.get("route_progress", 0.0)),
            "out_of_lane": float(info.get("out_of_lane", False)),
            "final_lateral_offset": float(info.get("lateral_offset", 0.0))}


class Step(NamedTuple):
    """What one :meth:`EpisodeStepper.step` did."""

    observation: dict[str, np.ndarray]   # o_t, the observation acted on
    action: np.ndarray                   # (A,) float32, taken after o_t (random in the random phase)
    filter_state: Any                    # the agent's filter state after reading o_t
    records: list[dict]                  # replay records: o_t's when it began the episode, then o_{t+1}'s
    reward: float
    terminated: bool
    truncated: bool
    info: dict[str, Any]
    episode: dict[str, float] | None     # episode_summary when this step ended the episode
    seconds: dict[str, float]            # wall seconds: reset, act, env


class EpisodeStepper:
    """Steps one environment with an agent's policy, episode after episode.

    Args:
      algo: the agent's module (``jax_interp_drive.algorithms``).
      env: the environment (an ``EpisodeRecord`` for :meth:`state_dict`).
      filter_state: the agent's initial filter state (``algo.initial_filter_state(state)``).
      rng: the generator of the random phase's actions (None if there is no random phase).
      train_stream: the words (run seed, actor, ...) naming this stepper's training scenarios:
        episode ``k`` resets with ``scenarios.train_seed(train_stream, k)``, a seed of the train
        split only (None: resets continue the env's generator; evaluation resets explicitly).
      transfer_guard: the ``jax.transfer_guard`` level the policy acts under.
    """

    def __init__(self, algo, env: gym.Env, filter_state: Any, rng: np.random.Generator | None = None,
                 train_stream: tuple[int, ...] | None = None, transfer_guard: str = "allow"):
        self.algo, self.env, self.rng, self.transfer_guard = algo, env, rng, transfer_guard
        self.action_dim = int(env.action_space.shape[0])
        self.filter_state = filter_state
        self.train_stream = train_stream
        self.episodes = 0                                  # episodes begun
        self.obs: dict[str, np.ndarray] | None = None      # None: the next step resets
        self.prev_action = np.zeros(self.action_dim, np.float32)
        self.is_first = True
        self.episode_return, self.episode_length = 0.0, 0

    def reset(self, seed: int | None = None) -> dict:
        """Begins an episode (``seed``: None continues the env's generator); returns its first
        replay record (``o_0``, zero action and reward, ``is_first``)."""
        self.obs, _ = self.env.reset(seed=seed)
        self.episodes += 1
        self.prev_action = np.zeros(self.action_dim, np.float32)
        self.is_first = True
        self.episode_return, self.episode_length = 0.0, 0
        return self._record(self.obs, self.prev_action, 0.0, True, False, False)

    def step(self, state: Any, key: jax.Array, explore: bool = False, deterministic: bool = False,
             side: Mapping[str, Any] | None = None) -> Step:
        """One environment step, resetting first when no episode is under way.

        ``key`` is this step's key; ``explore`` takes a random action instead of the policy's (the
        policy still filters the observation); ``side`` fields (e.g. ``policy_version``) are added
        to every record.
        """
        start = time.perf_counter()
        records = [] if self.obs is not None else [self.reset(self.next_seed())]
        reset_done = time.perf_counter()
        with jax.transfer_guard(self.transfer_guard):
            action, self.filter_state = policy_action(self.algo, state, self.filter_state, self.obs,
                                                      self.prev_action, self.is_first, key, deterministic)
        if explore:
            action = random_action(self.algo, self.rng, self.action_dim)
        acted = time.perf_counter()
        observation = self.obs
        obs, reward, terminated, truncated, info = self.env.step(action)
        records.append(self._record(obs, action, float(reward), False, bool(terminated), bool(truncated)))
        self.obs, self.prev_action, self.is_first = obs, action, False
        self.episode_return += float(reward)
        self.episode_length += 1
        episode = None
        if terminated or truncated:
            episode = episode_summary(self.episode_return, self.env.unwrapped.ticks, info)
            self.obs = None
        if side:
            records = [{**record, **side} for record in records]
        seconds = {"reset": reset_done - start, "act": acted - reset_done,
                   "env": time.perf_counter() - acted}
        return Step(observation, action, self.filter_state, records, float(reward), bool(terminated),
                    bool(truncated), info, episode, seconds)

    def next_seed(self) -> int | None:
        """The reset seed of the next episode of the training stream (None without one)."""
        if self.train_stream is None:
            return None
        return scenarios.train_seed(self.train_stream, self.episodes)

    @staticmethod
    def _record(obs, action, reward, is_first, is_terminal, is_truncated) -> dict:
        return {**obs, "action": action, "reward": np.float32(reward), "is_first": is_first,
                "is_terminal": is_terminal, "is_truncated": is_truncated}

    def state_dict(self) -> dict[str, Any]:
        """Plain data: the environment's episode record, the observation acted on next, the
        previous action, the filter state (host arrays), the counters and the random generator."""
        counters = {"is_first": self.is_first, "episode_return": self.episode_return,
                    "episode_length": self.episode_length, "episodes": self.episodes,
                    "rng": None if self.rng is None else self.rng.bit_generator.state}
        state = {"env": self.env.state_dict(), "prev_action": self.prev_action,
                 "filter": flax.serialization.to_state_dict(jax.device_get(self.filter_state)),
                 "counters": json.dumps(counters)}
        if self.obs is not None:
            state["obs"] = dict(self.obs)
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a :meth:`state_dict` into this stepper's fresh environment by replaying its
        episode; ValueError if that does not reproduce the saved observation."""
        counters = json.loads(str(state["counters"]))
        self.is_first, self.episodes = counters["is_first"], counters["episodes"]
        self.episode_return, self.episode_length = counters["episode_return"], counters["episode_length"]
        if counters["rng"] is not None:
            self.rng.bit_generator.state = counters["rng"]
        self.prev_action = np.asarray(state["prev_action"], np.float32)
        self.filter_state = jax.device_put(flax.serialization.from_state_dict(self.filter_state, state["filter"]))
        self.obs = {k: np.asarray(v) for k, v in state["obs"].items()} if "obs" in state else None
        replayed = self.env.load_state_dict(state["env"])
        if self.obs is not None and (replayed is None or any(
                not np.array_equal(replayed[name], self.obs[name]) for name in self.obs)):
            raise ValueError(f"replaying the environment's episode ({len(state['env']['actions'])} "
                             f"actions) did not reproduce its saved observation: the environment "
                             f"code differs from the one that wrote it")
