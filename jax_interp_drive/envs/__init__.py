"""The urban driving environment: town, traffic, sensors, the gymnasium Env and its wrappers.

Registers ``jax_interp_drive/Urban-v0`` (``gymnasium.make("jax_interp_drive/Urban-v0",
config={...})``) with ``max_episode_steps`` = the default ``max_ticks`` (500; one step is one tick):
with ``config={"max_ticks": N}`` pass ``max_episode_steps=N`` too.
"""

from __future__ import annotations

import gymnasium as gym

from jax_interp_drive.envs.urban import UrbanEnv, default_config, validate_config
from jax_interp_drive.envs.wrappers import ActionRepeat, DiscreteActions, EpisodeRecord

ENV_ID = "jax_interp_drive/Urban-v0"

if ENV_ID not in gym.registry:
    gym.register(id=ENV_ID, entry_point="jax_interp_drive.envs.urban:UrbanEnv",
                 max_episode_steps=default_config().max_ticks)


def make_env(config=None, action_repeat: int = 1) -> gym.Env:
    """An :class:`UrbanEnv` with ``config`` overrides, wrapped in ``ActionRepeat(action_repeat)``."""
    return ActionRepeat(UrbanEnv(config), action_repeat)


__all__ = ["ENV_ID", "ActionRepeat", "DiscreteActions", "EpisodeRecord", "UrbanEnv", "default_config",
           "make_env", "validate_config"]
