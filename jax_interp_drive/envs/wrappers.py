"""Wrappers: action repeat (training acts every 4 ticks) and the 9 discrete actions of DQN."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Flags that hold if they held on any tick of a repeat.
_OR_FLAGS = ("collision", "ran_red_light", "out_of_lane")
# The reward terms (UrbanEnv's info), summed over the ticks of a repeat.
REWARD_TERMS = ("r_collision", "v_lon", "r_fast", "r_out", "r_steer", "r_lat")


class ActionRepeat(gym.Wrapper):
    """Repeats each action ``repeat`` ticks, summing the rewards; stops early when the episode
    ends. The info is the last tick's, with ``collision``, ``ran_red_light`` and ``out_of_lane``
    OR-ed over the ticks run, the reward terms (``REWARD_TERMS``) summed over them, and
    ``ticks`` the number of ticks run."""

    def __init__(self, env: gym.Env, repeat: int):
        if not isinstance(repeat, int | np.integer) or isinstance(repeat, bool) or repeat < 1:
            raise ValueError(f"action repeat must be a positive int, got {repeat!r}")
        super().__init__(env)
        self.repeat = int(repeat)

    def step(self, action):
        total = 0.0
        flags = dict.fromkeys(_OR_FLAGS, False)
        terms = {}
        for tick in range(1, self.repeat + 1):
            obs, reward, terminated, truncated, info = self.env.step(action)
            total += float(reward)
            for key in _OR_FLAGS:
                flags[key] |= bool(info.get(key, False))
            for key in REWARD_TERMS:
                if key in info:
                    terms[key] = terms.get(key, 0.0) + float(info[key])
            if terminated or truncated:
                break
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
