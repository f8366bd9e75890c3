"""What a resumed run may change: the config diff and the fields it refuses, by name."""

from pathlib import Path

import ml_collections
import pytest

from jax_interp_drive import resume


def test_resumable_fields():
    assert resume.resumable("train.total_steps") and resume.resumable("eval.episodes")
    assert resume.resumable("train.actors.backend") and resume.resumable("latent_sac.conv_backend")
    assert not resume.resumable("train.actors.num_actors")         # one replay shard per actor
    assert not resume.resumable("env.num_vehicles") and not resume.resumable("train.total_steps_x")


def test_config_changes_and_refusal():
    saved = ml_collections.ConfigDict({"env": {"num_vehicles": 8}, "train": {"total_steps": 40, "old": 1}})
    config = ml_collections.ConfigDict({"env": {"num_vehicles": 8}, "train": {"total_steps": 60, "new": 2}})
    assert resume.config_changes(saved, config) == {"train.total_steps": (40, 60)}   # shared leaves only
    assert resume.check_changes(saved.to_json(), config, Path("run")) == {"train.total_steps": (40, 60)}
    config.env.num_vehicles = 12
    with pytest.raises(ValueError, match=r"cannot resume run with env.num_vehicles changed \(8 in its "
                                         r"checkpoint, 12 now\)"):
        resume.check_changes(saved.to_json(), config, Path("run"))


def test_has_checkpoint(tmp_path):
    assert not resume.has_checkpoint(tmp_path)
    (tmp_path / "checkpoints" / "tmp_20").mkdir(parents=True)       # not a complete step directory
    assert not resume.has_checkpoint(tmp_path)
    (tmp_path / "checkpoints" / "20").mkdir()
    assert resume.has_checkpoint(tmp_path)
