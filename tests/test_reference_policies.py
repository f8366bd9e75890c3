"""The reference policies drive the evaluation scenarios: standing still goes nowhere, full throttle does."""

import numpy as np

from experiments import reference_policies
from tiny import tiny_config


def test_reference_policies_on_the_evaluation_scenarios(tmp_path):
    config = tiny_config(tmp_path)
    stand = reference_policies.evaluate(config, (0.0, 0.0), episodes=2)
    assert stand["route_progress"] == 0.0 and stand["route_completion"] == 0.0
    throttle = reference_policies.evaluate(config, (1.0, 0.0), episodes=2)
    assert throttle["route_progress"] > 0.0 and throttle["ret"] > stand["ret"]
    random_once = reference_policies.evaluate(config, None, episodes=2, seed=3)
    assert random_once == reference_policies.evaluate(config, None, episodes=2, seed=3)   # seeded
    assert all(np.isfinite(v) for v in random_once.values()) and 0.0 <= random_once["route_progress"] <= 1.0
