"""The traffic curriculum: the density each training episode starts with, by environment step."""

import numpy as np
import pytest

from jax_interp_drive import collector, training
from tiny import tiny_config


def curriculum_config(tmp_path, vehicles=20, steps=10):
    config = tiny_config(tmp_path)
    config.train.update(dict(curriculum_vehicles=vehicles, curriculum_steps=steps))
    return config


def test_density_rises_linearly_to_its_final_count(tmp_path):
    config = curriculum_config(tmp_path)                     # env.num_vehicles = 8 -> 20 over 10 steps
    assert [collector.curriculum_vehicles(config, s) for s in (0, 1, 5, 9, 10, 500)] == [8, 9, 14, 19, 20, 20]
    config.train.curriculum_vehicles = 0                     # off: env.num_vehicles throughout
    assert collector.curriculum_vehicles(config, 5) == 8
    config.train.update(dict(curriculum_vehicles=3, curriculum_steps=0))   # no ramp, also downwards
    assert collector.curriculum_vehicles(config, 0) == 3


def test_each_training_episode_starts_at_the_current_density(tmp_path):
    trainer = training.Trainer(curriculum_config(tmp_path, vehicles=20, steps=16))
    try:
        starts = []
        while trainer.step < 24:
            begins = trainer.collector.stepper.obs is None
            step = trainer.step
            trainer.collect_step()
            traffic = trainer.collector.stepper.env.unwrapped.traffic
            if begins:
                starts.append((step, traffic.num_vehicles))
                assert traffic.num_vehicles == collector.curriculum_vehicles(trainer.config, step)
        assert len(starts) >= 2 and starts[0] == (0, 8) and starts[-1][1] > 8
        assert trainer.evaluator.env.unwrapped.traffic.num_vehicles == 8      # evaluation keeps env's
    finally:
        trainer.close()


def test_resume_mid_episode_replays_it_at_the_density_it_began_with(tmp_path):
    config = curriculum_config(tmp_path, vehicles=20, steps=4)    # 8 -> 20 vehicles, ramp done early
    trainer = training.Trainer(config)
    try:
        while not (trainer.step >= 12 and trainer.collector.stepper.episode_length >= 2):
            trainer.collect_step()                               # stop inside an episode after the ramp
        began = trainer.step - trainer.collector.stepper.episode_length
        observation = trainer.collector.stepper.obs
        trainer.save()
    finally:
        trainer.close()
    resumed = training.Trainer(config, run_dir=trainer.run_dir, resume=True)   # the replay is checked
    try:
        assert resumed.step == trainer.step
        assert resumed.collector.stepper.env.unwrapped.traffic.num_vehicles == \
            collector.curriculum_vehicles(config, began) == 20
        for name, value in observation.items():
            np.testing.assert_array_equal(resumed.collector.stepper.obs[name], value)
    finally:
        resumed.close()


@pytest.mark.parametrize("field, value, match", [
    ("curriculum_vehicles", 10_000, "num_vehicles"),
    ("curriculum_steps", -1, "curriculum_steps"),
])
def test_bad_curriculum_is_refused_by_name(tmp_path, field, value, match):
    config = curriculum_config(tmp_path)
    config.train[field] = value
    with pytest.raises(ValueError, match=match):
        training.validate_config(config)
    config = curriculum_config(tmp_path)
    config.train.actors.backend = "thread"
    with pytest.raises(ValueError, match="curriculum_vehicles needs train.actors.backend='inline'"):
        training.validate_config(config)


def test_the_traffic_preset_is_the_cpu_preset_with_its_four_switches():
    from experiments import urban_cpu, urban_cpu_traffic
    from jax_interp_drive.config import flatten_named

    base, traffic = (flatten_named(c.get_config().to_dict(), ".") for c in (urban_cpu, urban_cpu_traffic))
    changed = {k: (base[k], traffic[k]) for k in base if base[k] != traffic[k]}
    assert changed == {"train.name": ("urban_cpu", "urban_cpu_traffic"), "train.updates_per_step": (1, 2),
                       "train.curriculum_vehicles": (0, 60), "train.curriculum_steps": (0, 1000),
                       "train.total_steps": (4000, 8000)}
    training.validate_config(urban_cpu_traffic.get_config())
    assert collector.curriculum_vehicles(urban_cpu_traffic.get_config(), 500) == 45
