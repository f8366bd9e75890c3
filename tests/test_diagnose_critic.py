"""The critic diagnosis: its pieces on hand-made windows, and a run on the tiny trained run."""

import json

import numpy as np
import pytest

from experiments import diagnose_critic as dc
from jax_interp_drive.evaluation import discounted_returns


def hand_replay():
    """Two episodes ending in a collision (rewards -199, -198), the second starting at step 4."""
    return {"reward": np.array([0.0, 1.0, 2.0, -199.0, 0.0, 3.0, -198.0], np.float32),
            "is_terminal": np.array([0, 0, 0, 1, 0, 0, 1], bool),
            "is_first": np.array([1, 0, 0, 0, 1, 0, 0], bool)}


def test_collision_windows_and_their_returns_hand_computed():
    data = hand_replay()
    ends = dc.collision_ends(data, seq_len=3, r_collision=200.0)
    np.testing.assert_array_equal(ends, [3, 6])
    assert dc.collision_ends(data, seq_len=5, r_collision=200.0).tolist() == [6]   # 3 ends no window of 5
    assert dc.collision_ends(data, seq_len=3, r_collision=500.0).size == 0        # -199 > -250: no collision
    batch = dc.windows(data, ends, 3)
    np.testing.assert_array_equal(batch["reward"], [[1, 2, -199], [0, 3, -198]])
    # G = reward[t] + 0.5 G[t+1]: [2 - 99.5, -199] and [3 - 99, -198]
    np.testing.assert_allclose(discounted_returns(batch["reward"], 0.5)[:, -2:], [[-97.5, -199.0], [-96.0, -198.0]])
    # the second window starts its episode at its first step: no transition into it
    np.testing.assert_array_equal(dc.same_episode_to_end(batch["is_first"], 3), [[1, 1, 1], [0, 1, 1]])
    np.testing.assert_array_equal(dc.same_episode_to_end(batch["is_first"], 2), [[1, 1], [1, 1]])


def test_diagnosis_of_the_tiny_run(finished_run, tmp_path):
    out = tmp_path / "critic.json"
    result = dc.main(["--run", str(finished_run.run_dir), "--random_windows", "16", "--out", str(out)])
    assert json.loads(out.read_text()) == json.loads(json.dumps(result))
    assert result["step"] == 40 and result["replay_steps"] >= 40 and result["random_windows"] == 16.0
    assert np.isfinite([result["random_q_mean"], result["random_td_error_abs_mean"]]).all()
    if result["collisions"]:
        assert len(result["collision_q_bias_by_step"]) == 4 and np.isfinite(result["collision_q_bias"])
    with pytest.raises(SystemExit, match="no such checkpoint|step 7|checkpoint"):
        dc.main(["--run", str(finished_run.run_dir), "--step", "7", "--out", str(out)])
