"""The vehicle diagnosis: its pieces on hand-made data, and a smoke run on the tiny trained run."""

import json

import numpy as np
import pytest

from experiments import diagnose_vehicles as dv


def test_window_share_counts_windows_inside_one_episode():
    pixels = np.array([0, 0, 6, 0, 0, 0, 0, 9])   # vehicles at frames 2 and 7
    episodes = np.array([0, 0, 0, 0, 0, 1, 1, 1])
    # windows of 3 inside an episode: [0-2] yes, [1-3] yes, [2-4] yes, [5-7] yes -> 4 of 4;
    # with min_pixels 7 only [5-7]
    assert dv.window_share(pixels, episodes, 3, 5) == 1.0
    assert dv.window_share(pixels, episodes, 3, 7) == 0.25
    assert np.isnan(dv.window_share(pixels, episodes, 9, 5))


def test_ridge_probe_recovers_a_linear_target_and_r_squared():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(200, 5))
    y = x @ np.array([1.0, -2.0, 0.0, 0.5, 3.0]) + 4.0
    prediction = dv.ridge(x[:150], y[:150], x[150:])
    assert dv.r_squared(y[150:], prediction) > 0.999
    assert dv.r_squared(y[150:], np.full(50, y[150:].mean())) == pytest.approx(0.0)
    data = {"present": x[:, 0] > 0, "distance": y, "lateral": -y, "latent": x, "feature": x[:, :2],
            "post_mean": rng.normal(size=(200, 3))}
    train = np.arange(200) < 150
    result = dv.probes(data, train)
    assert result["latent"]["balanced_accuracy"] > 0.95 and result["latent"]["distance_r2"] > 0.99
    assert result["post_mean"]["balanced_accuracy"] < 0.75        # noise: near chance


def test_diagnosis_of_the_tiny_run_writes_every_figure(finished_run, tmp_path):
    out = tmp_path / "diagnosis.json"
    result = dv.main(["--run", str(finished_run.run_dir), "--episodes", "2", "--fit_steps", "2",
                      "--num_vehicles", "40", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["num_vehicles"] == 40 and result["frames"] > 0
    assert set(result["probes"]) == {"latent", "feature", "post_mean"}
    assert result["probes"]["post_mean"]["dim"] == 4.0                     # tiny z1_dim
    assert 0.0 <= result["likelihood"]["vehicle_pixel_share"] <= 1.0
    assert result["windows"]["replay_frames"] > 0                          # read from the checkpoint
    with pytest.raises(SystemExit, match="episodes must be >= 2"):
        dv.main(["--run", str(finished_run.run_dir), "--episodes", "1", "--out", str(out)])
