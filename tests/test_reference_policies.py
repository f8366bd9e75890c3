"""The reference policies drive the evaluation scenarios: standing still goes nowhere, full throttle does."""

import numpy as np

from experiments import reference_policies
from tiny import tiny_config


def test_reference_policies_on_the_evaluation_scenarios(tmp_path):
    config = tiny_config(tmp_path)
    stand, _ = reference_policies.evaluate(config, (0.0, 0.0), episodes=2)
    assert stand["route_progress"] == 0.0 and stand["route_completion"] == 0.0
    throttle, rows = reference_policies.evaluate(config, (1.0, 0.0), episodes=2, split="test")
    assert throttle["route_progress"] > 0.0 and throttle["ret"] > stand["ret"]
    assert [row["route_type"] for row in rows] == ["straight", "left"]     # test's first two
    assert throttle["completion/straight"] == float(rows[0]["route_completed"])
    random_once = reference_policies.evaluate(config, None, episodes=2, seed=3)[0]
    assert random_once == reference_policies.evaluate(config, None, episodes=2, seed=3)[0]   # seeded
    assert all(np.isfinite(v) for v in random_once.values()) and 0.0 <= random_once["route_progress"] <= 1.0
