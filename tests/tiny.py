"""The tiny experiment config of the end-to-end tests: the CPU preset shrunk to seconds."""

from experiments import urban_cpu


def tiny_config(log_dir, total_steps=40):
    config = urban_cpu.get_config()
    config.env.num_vehicles = 8
    config.env.max_ticks = 30
    config.env.sensors.image_size = 16
    config.latent_sac.update(dict(batch_size=4, model_batch=2, seq_len=4, z1_dim=4,
                                  z2_dim=8, feature_dim=16, hidden_dim=16, sac_transitions=2,
                                  n_step=2, model_pretrain_steps=3))
    config.sac_state.update(dict(batch_size=4, hidden_dim=16))
    config.replay.capacity = 500
    config.train.update(dict(total_steps=total_steps, random_steps=10, learning_starts=10,
                             train_every=2, log_every=10, checkpoint_every=20,
                             log_dir=str(log_dir)))
    config.eval.update(dict(every=20, episodes=1, failure_frames=3, prediction_horizon=4,
                            grid_frames=4))
    return config
