"""Wrappers: action repeat (training acts every 4 ticks), the 9 discrete actions of DQN, and the
episode record that makes an environment's mid-episode state plain data (for checkpoints)."""

from __future__ import annotations

import json
from collections.abc import Mapping
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from jax_interp_drive.envs.urban import REWARD_TERMS  # UrbanEnv's info: summed over a repeat

# Flags that hold if they held on any tick of a repeat.
_OR_FLAGS = ("collision", "ran_red_light", "out_of_lane")


class ActionRepeat(gym.Wrapper):
    """Repeats each action ``repeat`` ticks, summing the rewards; stops early when the episode
    ends. The info is the last tick's, with ``collision``, ``ran_red_light`` and ``out_of_lane``
    OR-ed over the ticks run, the reward terms (``REWARD_TERMS``) summed over them, and
    ``ticks`` the number of ticks run. An environment with ``tick(action)`` (a step without
    the observation) and ``observe()``, as ``UrbanEnv``, draws its sensors on the last tick only."""

    def __init__(self, env: gym.Env, repeat: int):
        if not isinstance(repeat, int | np.integer) or isinstance(repeat, bool) or repeat < 1:
            raise ValueError(f"action repeat must be a positive int, got {repeat!r}")
        super().__init__(env)
        self.repeat = int(repeat)
        self._observes_once = hasattr(env, "tick") and hasattr(env, "observe")

    def _tick(self, action):
        """(observation or None where it is drawn later, reward, terminated, truncated, info)."""
        if self._observes_once:
            return None, *self.env.tick(action)
        return self.env.step(action)

    def step(self, action):
        total = 0.0
        flags = dict.fromkeys(_OR_FLAGS, False)
        terms = {}
        for tick in range(1, self.repeat + 1):
            obs, reward, terminated, truncated, info = self._tick(action)
            total += float(reward)
            for key in _OR_FLAGS:
                flags[key] |= bool(info.get(key, False))
            for key in REWARD_TERMS:
                if key in info:
                    terms[key] = terms.get(key, 0.0) + float(info[key])
            if terminated or truncated:
                break
        if obs is None:
            obs = self.env.observe()
        return obs, total, terminated, truncated, {**info, **flags, **terms, "ticks": tick}


class DiscreteActions(gym.ActionWrapper):
    """Nine discrete actions: acceleration {-3, 0, 3} m/s² x steering {-0.2, 0, 0.2} rad.

    Action ``i`` is acceleration ``ACCELERATIONS[i // 3]`` and steering ``STEERINGS[i % 3]``,
    handed to the environment normalised by its ``max_acc`` and ``max_steer``.
    """

    ACCELERATIONS = (-3.0, 0.0, 3.0)  # [m/s²]
    STEERINGS = (-0.2, 0.0, 0.2)  # [rad]

    def __init__(self, env: gym.Env):
        super().__init__(env)
        config = getattr(env.unwrapped, "config", None)
        self.max_acc = float(config.max_acc) if config is not None else 3.0
        self.max_steer = float(config.max_steer) if config is not None else 0.3
        self.action_space = spaces.Discrete(len(self.ACCELERATIONS) * len(self.STEERINGS))

    def action_to_continuous(self, index) -> np.ndarray:
        """``(2,)`` float32 normalised action of discrete action ``index``."""
        if not isinstance(index, int | np.integer) or isinstance(index, bool) or not 0 <= index < self.action_space.n:
            raise ValueError(f"discrete action must be an int in [0, {self.action_space.n}), got {index!r}")
        acc, steer = self.ACCELERATIONS[int(index) // 3], self.STEERINGS[int(index) % 3]
        return np.array([acc / self.max_acc, steer / self.max_steer], dtype=np.float32)

    def action(self, action) -> np.ndarray:
        if isinstance(action, np.ndarray) and action.shape == ():
            action = action.item()
        return self.action_to_continuous(action)


class EpisodeRecord(gym.Wrapper):
    """Records what determines the current episode of a deterministic environment: the state of
    its ``np_random`` generator before the last ``reset``, that reset's seed, and every action
    stepped since. :meth:`state_dict` is plain data (a JSON string and a float64 array), never
    code; :meth:`load_state_dict` rebuilds the same state in a fresh environment of the same
    config by replaying the episode, so a checkpoint never needs to pickle the environment.
    Everything the environment draws must come from ``np_random`` (``UrbanEnv``'s does)."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self._rng_state: str | None = None      # JSON of np_random's state before the last reset
        self._seed: int | None = None
        self._actions: list[np.ndarray] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if options is not None:
            raise ValueError("EpisodeRecord replays resets without options; got options")
        self._rng_state = json.dumps(self.env.unwrapped.np_random.bit_generator.state)
        self._seed = None if seed is None else int(seed)
        self._actions = []
        return self.env.reset(seed=seed)

    def step(self, action):
        self._actions.append(np.array(action, np.float64))
        return self.env.step(action)

    def state_dict(self) -> dict[str, Any]:
        """``{"rng": JSON text ("" before the first reset), "seed": int (-1: none), "actions":
        float64 (N, A), "digest": text}``: the last reset and the N actions stepped since, and the
        environment's ``state_digest()`` now ("" where it has none or before the first reset)."""
        shape = self.action_space.shape
        actions = np.stack(self._actions) if self._actions else np.zeros((0, *shape), np.float64)
        return {"rng": self._rng_state or "", "seed": -1 if self._seed is None else self._seed,
                "actions": actions, "digest": self._digest() if self._rng_state else ""}

    def _digest(self) -> str:
        digest = getattr(self.env.unwrapped, "state_digest", None)
        return digest() if digest is not None else ""

    def load_state_dict(self, state: Mapping[str, Any]):
        """Replays a :meth:`state_dict` (the reset, then every action); returns the observation
        the environment is at then (None before the first reset). ValueError where the replay
        ends in another :meth:`state_dict` digest than the saved one."""
        if not isinstance(state, Mapping) or not isinstance(state.get("rng"), str):
            raise ValueError(f"an environment state is a dict with a JSON 'rng' string, 'seed' and "
                             f"'actions'; got {type(state).__name__} {_keys(state)}")
        actions = np.asarray(state["actions"])
        if actions.dtype != np.float64 or actions.shape[1:] != self.action_space.shape:
            raise ValueError(f"environment state actions must be float64 (N, "
                             f"{', '.join(map(str, self.action_space.shape))}), got {actions.dtype} "
                             f"{actions.shape}")
        if not state["rng"]:
            return None
        generator = np.random.Generator(np.random.PCG64())
        generator.bit_generator.state = json.loads(state["rng"])
        self.env.unwrapped.np_random = generator
        seed = int(state["seed"])
        observation, _ = self.reset(seed=None if seed < 0 else seed)
        for action in actions:
            observation, *_ = self.step(action)
        saved = str(state.get("digest", ""))         # absent in states written before the digest
        if saved and self._digest() != saved:
            raise ValueError(f"replaying the episode ({len(actions)} actions) reached another world "
                             f"state (vehicle positions, headings, speeds) than the saved one: the "
                             f"environment's code or config (e.g. its traffic density) differs from "
                             f"the one that wrote it")
        return observation


def _keys(value: Any) -> list:
    return sorted(value) if isinstance(value, Mapping) else []
