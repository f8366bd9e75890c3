"""A preset that trains on 2 CPU cores within hours (see README, "CPU preset").

Trade-offs against `urban.py`: 32x32 images over 16 m instead of 64x64 over 32 m (the same 0.5 m
per pixel, 12 m ahead instead of 20 m), 30 vehicles, batch
32 (SAC) / 8 (model) windows of 8 steps, a 2e4-step replay; plus the levers measured on it
(CHANGELOG.md) and an evaluation consistent with training. The README's main command runs it
for a bounded budget.
"""

import ml_collections

from experiments import urban


def get_config() -> ml_collections.ConfigDict:
    config = urban.get_config()
    config.train.name = "urban_cpu"
    config.env.num_vehicles = 30
    config.env.sensors.image_size = 32      # every agent's image_size follows this field
    # 0.5 m per pixel as in the paper (over 16 m instead of 32 m, 12 m ahead): at 1 m per pixel
    # the lane margin is 2 pixels and the latent agent learned to stand still (CHANGELOG.md).
    config.env.sensors.view_m = 16.0
    config.env.sensors.ego_offset_m = 4.0
    config.latent_sac.batch_size = 32
    config.latent_sac.model_batch = 8
    config.latent_sac.seq_len = 8
    # Networks sized for 32x32 pixels (benchmarks/README.md, "CPU preset widths"): half the paper's
    # encoder widths, a decoder from 64 channels at 4x4, and 4 of each window's 8 frames
    # reconstructed (the ELBO's image terms scaled by 8 / 4): 14.0 -> 3.4 GFLOP per train step.
    config.latent_sac.encoder_channels = (16, 32, 64, 128)
    config.latent_sac.decoder_channels = (64, 64, 32, 16)
    config.latent_sac.decode_frames = 4
    for name in ("dqn", "ddpg", "td3", "sac"):
        config[name].batch_size = 32
        config[name].seq_len = 8
        config[name].encoder_channels = config.latent_sac.encoder_channels
        config[name].measurements = ("speed",)   # the latent agent's inputs: camera, lidar, speedometer
    # Levers (CHANGELOG.md): SAC on the last 4 transitions of every window with 1-step
    # returns, the model pre-trained on the random phase before SAC starts, one train iteration
    # per environment step, and the speedometer (env.measurements) encoded beside the images and
    # reconstructed precisely (std 0.02 of speed / 8 m/s = 0.16 m/s). Without the speedometer both
    # seeds drove (0.50 / 0.47 route progress at 2000 steps) and then collapsed into standing still;
    # with it reconstructed loosely (std 0.1) they collapsed too; with it precise, seed 0 keeps its
    # lane and reaches 0.61 at 4000 steps (seed 1: 0.25). 1-step instead of 3-step returns
    # (2026-12-18, df30451): 0.87 / 0.74 route progress at 6000 steps, 70 % / 40 % of the routes
    # completed (3-step: 0.73 / 0.75 and 30 % / 30 % on the Intel Xeon, 0.56 and 0 % for seed 0 on
    # the AMD EPYC).
    config.latent_sac.sac_transitions = 4
    config.latent_sac.n_step = 1
    config.latent_sac.model_pretrain_steps = 500
    config.latent_sac.measurements = ("speed",)
    config.latent_sac.measurement_std = 0.02
    # Vehicle pixels weighted 30x in the mask likelihood (docs/vehicles.md): with every pixel weighted
    # alike the decoded masks held no vehicle (IoU 0.000); in the model-only screen weight 30 drew
    # them (held-out IoU 0.19; 10: 0.002, 100: 0.12 and the road lost), and a training run of seed 0
    # reached validation progress 0.86, collisions 0 % (uniform weights: 0.73, 10 %).
    config.latent_sac.mask_class_weights.vehicle = 30.0
    # XLA's convolutions, on which the learning runs of CHANGELOG.md ran: at 32x32 oneDNN's train
    # step is 1.14-1.21x faster timed round-robin, but it gained nothing end to end in one quiet
    # window (benchmarks/README.md: 4.53 env steps/s on xla/fp32 vs 4.05 on onednn/fp32).
    # urban.py keeps "auto" (oneDNN where it loads).
    for name in ("latent_sac", "dqn", "ddpg", "td3", "sac"):
        config[name].conv_backend = "xla"
    config.replay.capacity = 20_000
    config.train.total_steps = 4000
    config.train.random_steps = 1000
    config.train.learning_starts = 1000
    config.train.train_every = 1
    config.train.log_every = 250
    config.train.checkpoint_every = 1000
    # Evaluation consistent with training (action repeat 4, as the latent model was trained) and
    # deterministic (tanh of the mean); urban.py keeps the paper's repeat 1, stochastic.
    config.eval.action_repeat = 4
    config.eval.deterministic = True
    config.eval.every = 1000
    config.eval.episodes = 10
    return config
