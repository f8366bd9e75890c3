"""jax-interp-drive: interpretable latent-SAC urban driving in JAX.

The public API of the latent agent (all pure; none touches global state):

- ``init(key, config, observation_spec, action_dim) -> AgentState``
- ``train_step(state, batch, key) -> (state, metrics)``: one jitted, donated update
- ``initial_filter_state(state, batch_shape=())`` and
  ``act(state, filter_state, observation, prev_action, is_first, key, deterministic=False)``
- ``decode(state, latent)``: reconstructed camera / lidar / bird-eye mask
- ``predict(state, latent, actions, key)``: open-loop prior rollout
- ``elbo(params, config, batch, key) -> (loss, metrics)``: the model loss, usable in your own jit/grad
- ``load_policy(run_dir, step=None) -> Policy``: a trained run's policy (any agent), with
  ``predict(observation, state=None, episode_start=None, deterministic=False) -> (action, state)``

Importing the package registers the gymnasium id ``jax_interp_drive/Urban-v0``.
"""

from jax_interp_drive import envs  # noqa: F401  (registers jax_interp_drive/Urban-v0)
from jax_interp_drive.latent_sac import (AgentState, FilterState, act, decode, default_config,
                                              init, initial_filter_state, predict, train_step)
from jax_interp_drive.latent import elbo
from jax_interp_drive.policy import Policy, PolicyState, load_policy

__all__ = ["AgentState", "FilterState", "Policy", "PolicyState", "act", "decode", "default_config", "elbo",
           "init", "initial_filter_state", "load_policy", "predict", "train_step"]
