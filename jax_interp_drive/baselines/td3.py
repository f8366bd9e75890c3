"""Recurrent TD3: the deterministic actor-critic update of ``ddpg.py`` configured as TD3.

Twin critics (min of the two in the target), squared TD error, delayed policy and target
updates (every 2nd step), target-policy smoothing noise 0.2 clipped to ±0.5, and uncorrelated
Gaussian exploration noise σ 0.1 (the noise process of ``ddpg.act`` with damping 1).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax
import ml_collections

from jax_interp_drive.baselines import ddpg
from jax_interp_drive.baselines.ddpg import act, train_step
from jax_interp_drive.baselines.recurrent import CAPABILITIES, initial_filter_state
from jax_interp_drive.train_state import AgentState

__all__ = ["default_config", "init", "train_step", "initial_filter_state", "act", "CAPABILITIES"]


def default_config() -> ml_collections.ConfigDict:
    """TD3 (Fujimoto et al.): twin critics, policy delay 2, smoothing 0.2 / 0.5, exploration σ 0.1."""
    config = ddpg.default_config()
    config.update({"td_loss": "squared", "num_critics": 2, "policy_delay": 2, "target_noise": 0.2,
                   "target_noise_clip": 0.5, "exploration_noise": 0.1, "noise_damping": 1.0})
    return config


def check_config(config: Any) -> None:
    """The rules of a config alone, as DDPG's with TD3's defaults."""
    ddpg.check_config(config, default_config())


def init(key: jax.Array, config: Any, observation_spec: Mapping[str, tuple[int, int, int]],
         action_dim: int) -> AgentState:
    """Fresh TD3 parameters (``config`` overrides :func:`default_config`)."""
    return ddpg.init_with_defaults(key, default_config(), config, observation_spec, action_dim)
