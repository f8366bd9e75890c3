"""The CPU preset that sees the other cars: two train iterations per environment step among 60
training vehicles (30 rising to 60 over the random phase; every evaluation among the preset's 30),
8000 environment steps.

On the test stream's scenarios 60-119 (three seeds, docs/vehicles.md, "The same, trained to 8000
steps") it completed 0.68 of the routes among 30 vehicles and collided in 0.04 of them, against the
preset's 0.52 and 0.07 (6000 steps), and decoded the car 10 m ahead at IoU 0.52. The preset
trained to the same 8000 steps completed 0.81 and collided in 0.15. Its training costs about 2.6x
the preset's 6000 steps. `python -m experiments.run --config urban_cpu_traffic.py`.
"""

import ml_collections

from experiments import urban_cpu


def get_config() -> ml_collections.ConfigDict:
    config = urban_cpu.get_config()
    config.train.name = "urban_cpu_traffic"
    config.train.updates_per_step = 2
    config.train.curriculum_vehicles = 60
    config.train.curriculum_steps = 1000
    config.train.total_steps = 8000
    return config
