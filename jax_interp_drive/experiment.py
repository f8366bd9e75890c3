"""The whole experiment config's checks: :func:`validate_config`, run before a trainer, a run
directory or a loaded policy is built from it, every message naming the field by its full path;
what the environment gives the agent (:func:`add_policy_observations`, :class:`EnvSpec`)."""

from __future__ import annotations

from typing import NamedTuple

import gymnasium as gym
import ml_collections
import numpy as np

from jax_interp_drive import acting, algorithms, collector, envs
from jax_interp_drive.config import merge_config

TRANSFER_GUARD_LEVELS = ("allow", "log", "disallow", "log_explicit", "disallow_explicit")
POSITIVE_INTS = ("train.total_steps", "train.action_repeat", "train.train_every", "train.updates_per_step",
                 "train.log_every", "train.checkpoint_every", "eval.every", "eval.episodes", "eval.action_repeat")


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Cheap checks of a whole experiment config, before anything is built or written; raises
    ValueError naming the field by its full path (the agent's `check_config` and the
    environment's own checks included)."""
    algo = algorithms.get(config.agent)
    if config.agent not in config:
        raise ValueError(f"config has no group '{config.agent}' for agent '{config.agent}'")
    group = merge_config(algo.default_config(), config[config.agent], config.agent)
    try:
        algo.check_config(group)        # the agent's own rules, cross-field ones included
    except ValueError as error:         # named relative to the group: give the full path
        raise ValueError(f"{config.agent}.{str(error).removeprefix('config.')}") from None
    for field in POSITIVE_INTS:
        group, name = field.split(".")
        value = config[group].get(name)
        if value is None:
            raise ValueError(f"{field} is missing: the config predates the field (a run saved by an "
                             f"older version cannot be resumed or loaded)")
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{field} must be a positive int, got {value!r}")
    collector.validate_config(merge_config(collector.default_config(), config.train.get("actors"),
                                           "train.actors"))
    if config.replay.get("terminal_collisions_only"):  # absent from runs saved before the field
        collector.terminal_sampling(config)             # refuses a collision cost <= 0
    level = config.train.get("transfer_guard", "disallow")
    if level not in TRANSFER_GUARD_LEVELS:
        raise ValueError(f"train.transfer_guard must be one of {TRANSFER_GUARD_LEVELS}, got '{level}'")
    split = config.eval.get("split")       # None in runs saved before the splits: not resumable
    if split != "validation":
        raise ValueError(f"eval.split must be 'validation' while training (test is read only by the "
                         f"final evaluation, experiments.evaluate --split test), got {split!r}")
    envs.validate_config(config.env)
    final, steps = config.train.get("curriculum_vehicles", 0), config.train.get("curriculum_steps", 0)
    if final:
        envs.validate_config(merge_config(config.env, {"num_vehicles": final}, "env"))  # fits the town
        if config.train.get("actors", {}).get("backend", "inline") != "inline":
            raise ValueError("train.curriculum_vehicles needs train.actors.backend='inline' (actors own "
                             "their environments)")
    if isinstance(steps, bool) or not isinstance(steps, int) or steps < 0:
        raise ValueError(f"train.curriculum_steps must be an int >= 0, got {steps!r}")


def add_policy_observations(config: ml_collections.ConfigDict) -> None:
    """Turns on the environment observations the agent's policy reads beyond images, in place: an
    oracle's privileged state vector (``env.observe_state``) and measurements such as the
    speedometer (``env.measurements``)."""
    inputs = acting.policy_inputs(config[config.agent])
    if "state" in inputs:
        config.env.observe_state = True
    measurements = tuple(name for name in inputs if name in envs.urban.MEASUREMENTS)
    if measurements:
        config.env.measurements = tuple(dict.fromkeys(tuple(config.env.measurements) + measurements))


class EnvSpec(NamedTuple):
    """What an environment gives its agent: observation shapes and dtypes, and the action size."""
    shapes: dict[str, tuple[int, ...]]        # observation name -> shape, e.g. camera (H, W, 3)
    dtypes: dict[str, np.dtype]               # observation name -> dtype (uint8 for images)
    action_dim: int

    @classmethod
    def of(cls, env: gym.Env) -> "EnvSpec":
        spaces = env.observation_space.spaces
        return cls({name: space.shape for name, space in spaces.items()},
                   {name: space.dtype for name, space in spaces.items()}, int(env.action_space.shape[0]))

    @property
    def float_dtypes(self) -> dict[str, np.dtype]:
        """The observations that are not uint8 images (measurements, privileged state)."""
        return {name: dtype for name, dtype in self.dtypes.items() if dtype != np.uint8}

    def checkpoint_info(self, agent: str) -> dict:
        """What every checkpoint records of the agent's inputs: a policy loads without an environment."""
        return {"agent": agent, "action_dim": self.action_dim,
                "observation_spec": {name: [list(shape), self.dtypes[name].name]
                                     for name, shape in self.shapes.items()}}
