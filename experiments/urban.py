"""The paper's setting: 100 vehicles, camera + lidar inputs, camera + lidar + bird-eye decoders,
batch 256 (SAC) / 32 (model) windows of 11 steps (``latent_sac.seq_len``: 10 transitions), one
train iteration per environment step after 1000 random steps, action repeat 4, replay 1e5,
evaluation every 5000 steps over 10 episodes.

Paper-scale training is meant for an accelerator (one train step is ~396 GFLOP, measured in
benchmarks/README.md); see `urban_cpu.py` for a preset that makes progress on 2 CPU cores.
"""

import ml_collections

from jax_interp_drive import algorithms, collector, envs, replay, sharding


def get_config() -> ml_collections.ConfigDict:
    config = ml_collections.ConfigDict()
    config.seed = 0
    # Which algorithm trains: latent_sac (the paper's method), a baseline (dqn, ddpg, td3, sac) or
    # the privileged-state oracle sac_state (not in the paper: SAC on env.observe_state's vector).
    config.agent = "latent_sac"
    config.env = envs.default_config()
    for name, module in algorithms.ALGORITHMS.items():   # one group of hyperparameters each
        config[name] = module.default_config()
        # One source for the image size: every image agent's field follows env.sensors.image_size
        # (so --config.env.sensors.image_size=32 changes them all).
        if "image_size" in config[name]:
            config[name].image_size = config.env.sensors.get_ref("image_size")
    config.replay = replay.default_config()

    config.train = ml_collections.ConfigDict()
    config.train.total_steps = 1_000_000    # environment steps (one step = action_repeat ticks)
    config.train.action_repeat = 4
    config.train.random_steps = 1000         # uniform random actions before the policy acts
    config.train.learning_starts = 1000      # first train iteration after this many steps
    config.train.train_every = 1             # environment steps per train iteration
    config.train.updates_per_step = 1        # train iterations each time one is due
    config.train.log_every = 1000            # environment steps between metric lines
    config.train.checkpoint_every = 5000
    config.train.log_dir = "runs"
    config.train.name = "urban"
    # jax.transfer_guard level while acting and training: "disallow" makes any host<->device copy
    # other than the batch, the policy's inputs and its action an error ("log" lists them).
    config.train.transfer_guard = "disallow"
    # Collection backend (inline | thread | process | ray), actors, policy pushes: collector.py.
    config.train.actors = collector.default_config()
    # Data-parallel learner over a device mesh, multi-host via jax.distributed: sharding.py.
    config.train.sharding = sharding.default_config()
    # Denser traffic while training: each training episode starts with env.num_vehicles rising
    # linearly to curriculum_vehicles over the first curriculum_steps environment steps (0: off).
    config.train.curriculum_vehicles = 0
    config.train.curriculum_steps = 0

    config.eval = ml_collections.ConfigDict()
    config.eval.every = 5000
    config.eval.episodes = 10
    config.eval.action_repeat = 1            # the paper evaluates every simulator tick
    config.eval.deterministic = False        # the paper evaluates the stochastic policy
    config.eval.split = "validation"         # episode i is scenario i of this split (envs/scenarios.py)
    config.eval.record_episodes = 1          # episodes whose frames feed the figures and video
    config.eval.grid_frames = 6              # sampled frames in the true/decoded PNG grid
    config.eval.failure_frames = 8           # frames kept before each collision
    config.eval.prediction_horizon = 10      # open-loop prior rollout length
    config.eval.video_fps = 10
    return config
