"""The CPU preset with one encoder for camera and lidar, on oneDNN's convolutions: the cheapest
train step of the preset's levers (benchmarks/README.md).

The two images are stacked along channels into one encoder (``latent_sac.fuse_inputs``) instead of
one encoder per sensor with the features summed: 2.8 instead of 3.5 GFLOP per train step. On oneDNN
its step is 4.3-4.6x the preset before 2026-12-18 on a 2-core AMD EPYC (AVX2) and 3.8x on an
AVX-512 one, against the preset's 2.5-2.6x on XLA. It learns more slowly per environment step at
first: at the README's 4000 steps it drives less far than the preset and completes fewer routes
(docs/results.md, "One encoder for camera and lidar"). `python -m experiments.run --config
urban_cpu_fast.py`.
"""

import ml_collections

from experiments import urban_cpu


def get_config() -> ml_collections.ConfigDict:
    config = urban_cpu.get_config()
    config.train.name = "urban_cpu_fast"
    config.latent_sac.fuse_inputs = True
    config.latent_sac.conv_backend = "onednn"   # falls back to XLA, with a warning, where it does not load
    return config
