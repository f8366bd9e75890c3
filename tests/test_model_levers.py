"""The model-only lever screen: its windowing on hand-made data, and a run on the tiny trained run."""

import json

import numpy as np
import pytest

from experiments import model_levers as ml


def test_windows_lie_inside_their_part_and_are_gathered_in_order():
    data = {"action": np.arange(10, dtype=np.float32)[:, None], "is_first": np.zeros(10, bool)}
    starts = ml.window_starts(data, 2, 8, 3)
    np.testing.assert_array_equal(starts, [2, 3, 4, 5])           # the last window ends at 7
    assert len(ml.window_starts(data, 6, 8, 3)) == 0               # two steps hold no window of 3
    windows = ml.gather(data, np.array([5, 2]), 3)
    assert windows["action"].shape == (2, 3, 1) and windows["is_first"].shape == (2, 3)
    np.testing.assert_array_equal(windows["action"][:, :, 0], [[5, 6, 7], [2, 3, 4]])


def test_the_screen_of_the_tiny_run_scores_each_lever_on_held_out_windows(finished_run, tmp_path):
    out = tmp_path / "levers.json"
    result = ml.main(["--run", str(finished_run.run_dir), "--levers", "preset,kl_balance", "--seeds", "0",
                      "--steps", "3", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    data, _ = ml.restore_replay(finished_run.run_dir)
    assert data["is_first"][result["split_step"]]                  # the held-out part starts an episode
    assert result["train_windows"] + result["heldout_windows"] <= result["replay_steps"]
    preset, balanced = (result["levers"][name]["mean"] for name in ("preset", "kl_balance"))
    for scores in (preset, balanced):
        assert scores["heldout/windows"] == result["heldout_windows"]
        assert np.isfinite(scores["heldout/elbo"]) and 0.0 <= scores["mask_mse"] <= 1.0
        assert scores["mask_frames/road"] > 0 and 0.0 <= scores["mask_iou/road"] <= 1.0
    assert preset["heldout/elbo"] != balanced["heldout/elbo"]      # the lever changed the model
    again = ml.screen(finished_run.run_dir, ["preset"], [0], 3)    # same seed: the same model
    assert again["levers"]["preset"]["mean"]["heldout/elbo"] == preset["heldout/elbo"]


def test_a_lever_overrides_the_runs_group_and_nothing_else(finished_run):
    from jax_interp_drive.config import load_config
    run_config = load_config(finished_run.run_dir)
    group = ml.lever_config(run_config, ml.LEVERS["kl_balance_vehicle_weight10"])
    assert (group.kl_balance, group.free_nats, group.mask_class_weights.vehicle) == (0.8, 1.0, 10.0)
    assert group.mask_class_weights.road == 1.0 and group.z1_dim == run_config.latent_sac.z1_dim
    assert run_config.latent_sac.kl_balance == 0.5                   # the run's config is not changed


def test_an_unknown_lever_is_refused_by_name(finished_run):
    with pytest.raises(ValueError, match="unknown levers \\['bogus'\\]"):
        ml.screen(finished_run.run_dir, ["preset", "bogus"], [0], 1)
