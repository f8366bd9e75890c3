"""The paper's mask error e against hand-computed cases, the evaluation summary, the vehicle frames."""

import numpy as np
import pytest

from jax_interp_drive import evaluation, mask_metrics


def test_mask_error_hand_computed():
    true = np.zeros((2, 4, 4, 3), np.uint8)
    decoded = np.zeros((2, 4, 4, 3), np.float32)
    # Frame 0: one pixel channel off by 1.0 -> 1 / 48. Frame 1: every value off by 0.5 -> 0.5.
    decoded[0, 1, 2, 0] = 1.0
    true[1] = 255
    decoded[1] = 0.5
    np.testing.assert_allclose(evaluation.mask_error(decoded, true), [1 / 48, 0.5])


def test_mask_error_clips_and_accepts_uint8():
    true = np.full((4, 4, 3), 255, np.uint8)
    assert evaluation.mask_error(np.full((4, 4, 3), 1.7, np.float32), true) == 0.0
    assert evaluation.mask_error(np.zeros((4, 4, 3), np.uint8), true) == 1.0
    half = np.full((4, 4, 3), 51, np.uint8)
    np.testing.assert_allclose(evaluation.mask_error(half, true), 204 / 255)


def test_mask_error_shape_mismatch():
    with pytest.raises(ValueError, match="mask shapes differ"):
        evaluation.mask_error(np.zeros((4, 4, 3)), np.zeros((4, 5, 3), np.uint8))


def test_summarize_rates_and_e():
    def episode(ret, collision, completed, errors):
        return evaluation.Episode(ret, ret, 10, collision, completed, 1.0 if completed else 0.3,
                                  errors, {}, {}, [], [])

    summary = evaluation.summarize([episode(10.0, True, False, [0.1, 0.3]),
                                    episode(30.0, False, True, [0.2])])
    assert summary["return"] == 20.0
    assert summary["collision_rate"] == 0.5
    assert summary["route_completion_rate"] == 0.5
    np.testing.assert_allclose(summary["mask_error_e"], 0.2)   # mean over the 3 frames
    assert summary["mask_error_frames"] == 3


def test_red_light_runs_and_the_collisions_after_them():
    def episode(collision, ticks, red_light_ticks):
        ep = evaluation.Episode(0.0, 0.0, ticks // 4, collision, False, 0.5, [], {}, {}, [], [])
        ep.ticks, ep.red_light_ticks = ticks, list(red_light_ticks)
        ep.collision_after_red_light = evaluation.collided_after_red_light(ep, window_ticks=40)
        return ep

    near = episode(True, 120, [84])           # impact 36 ticks after the crossing: within 40
    far = episode(True, 120, [76])            # 44 ticks after it: not
    clean = episode(True, 120, [])            # a collision without a red light
    red_only = episode(False, 200, [40, 160])  # ran two red lights, no collision
    near.collision_kind, far.collision_kind, clean.collision_kind = "crossing", "rear_end", "rear_end"
    assert near.collision_after_red_light and not far.collision_after_red_light
    assert not clean.collision_after_red_light and not red_only.collision_after_red_light
    summary = evaluation.summarize([near, far, clean, red_only])
    assert summary["red_light_rate"] == 0.75
    np.testing.assert_allclose(summary["collision_after_red_light_share"], 1 / 3)
    np.testing.assert_allclose([summary["collision_kind/rear_end"], summary["collision_kind/crossing"],
                                summary["collision_kind/head_on"]], [2 / 3, 1 / 3, 0.0])
    assert "collision_after_red_light_share" not in evaluation.summarize([red_only])
    rows = evaluation.episode_rows([near, red_only])
    assert [r["ran_red_light"] for r in rows] == [True, True]
    assert [r["collision_after_red_light"] for r in rows] == [True, False]


def test_returns_to_go_and_diagnostics_hand_computed():
    def episode(rewards, q, steering, lateral, out_of_lane):
        ep = evaluation.Episode(sum(rewards), 0.0, len(rewards), False, False, 0.5, [], {}, {}, [], [])
        ep.rewards, ep.q_values, ep.steering = list(rewards), list(q), list(steering)
        ep.lateral_offsets, ep.speeds, ep.out_of_lane = list(lateral), [1.0] * len(rewards), out_of_lane
        ep.ticks = 4 * len(rewards)
        ep.reward_terms = {"v_lon": 2.0 * len(rewards)}
        return ep

    a = episode([1.0, 2.0, 4.0], [3.0, 4.0, 4.0], [0.5, -0.5, 0.0], [0.1, 0.5, -2.5], True)
    b = episode([2.0], [1.0], [0.2], [0.3], False)
    np.testing.assert_allclose(a.returns_to_go(0.5), [1 + 0.5 * 2 + 0.25 * 4, 2 + 0.5 * 4, 4])
    summary = evaluation.summarize([a, b], gamma=0.5)
    assert summary["out_of_lane_rate"] == 0.5
    np.testing.assert_allclose(summary["final_lateral_offset_abs"], (2.5 + 0.3) / 2)
    np.testing.assert_allclose(summary["steer_abs_mean"], (0.5 + 0.5 + 0 + 0.2) / 4)
    np.testing.assert_allclose(summary["steer_change_abs_mean"], (0.5 + 1.0 + 0.5 + 0.2) / 4)
    np.testing.assert_allclose(summary["q_mean"], (3 + 4 + 4 + 1) / 4)
    np.testing.assert_allclose(summary["return_to_go_mean"], (3 + 4 + 4 + 2) / 4)
    np.testing.assert_allclose(summary["q_bias"], (0 + 0 + 0 - 1) / 4)
    np.testing.assert_allclose(summary["reward/v_lon"], (6 + 2) / 2)
    assert summary["length_ticks"] == 8.0


def test_what_the_policy_did_before_a_collision_hand_computed():
    def episode(acceleration, collision, q=None, rewards=None):
        n = len(acceleration)
        ep = evaluation.Episode(0.0, 0.0, n, collision, False, 0.5, [], {}, {}, [], [])
        ep.acceleration, ep.steering = list(acceleration), [0.0] * n
        ep.speeds, ep.lateral_offsets = [float(i) for i in range(n)], [0.0] * n
        ep.rewards = list(rewards) if rewards is not None else [0.0] * n
        ep.q_values = list(q) if q is not None else []
        return ep

    # 5 steps, the last 4 before impact: one brake (-0.5) among them; speed 3 m/s at the last decision.
    braked = episode([-1.0, 0.5, -0.5, 1.0, 1.0], True)
    floored = episode([1.0, 1.0, 1.0], True)          # 3 steps, never braked; 1 m/s at the last decision
    clean = episode([-1.0, -1.0], False)
    metrics = evaluation.approach_metrics([braked, floored, clean], gamma=1.0)
    assert metrics["collision_braked_rate"] == 0.5
    np.testing.assert_allclose(metrics["collision_brake_rate"], 1 / 7)
    np.testing.assert_allclose(metrics["collision_acceleration_mean"], (0.5 - 0.5 + 1 + 1 + 3) / 7)
    np.testing.assert_allclose(metrics["collision_speed_mean"], (3.0 + 1.0) / 2)
    np.testing.assert_allclose(metrics["brake_rate"], 4 / 10)
    np.testing.assert_allclose(metrics["acceleration_mean"], (1.0 + 3.0 - 2.0) / 10)
    assert "collision_q_bias" not in metrics                  # no critic
    assert set(evaluation.approach_metrics([clean], 1.0)) == {"brake_rate", "acceleration_mean"}
    # A critic that foresaw nothing: Q = 0 while the last reward is -10 (γ = 1: G = -10 on every step).
    critic = episode([1.0, 1.0], True, q=[0.0, 0.0], rewards=[0.0, -10.0])
    np.testing.assert_allclose(evaluation.approach_metrics([critic], 1.0)["collision_q_bias"], 10.0)
    assert evaluation.summarize([critic], gamma=1.0)["collision_braked_rate"] == 0.0


def test_vehicle_frames_spread_over_the_frames_with_a_vehicle_and_give_their_iou():
    k = mask_metrics.REPORTED.index("vehicle")

    def episode(vehicle_counts):   # per frame [I, T, D] of the vehicle class; other classes empty
        counts = []
        for ITD in vehicle_counts:
            frame = np.zeros((len(mask_metrics.REPORTED), 3), np.int64)
            frame[k] = ITD
            counts.append(frame)
        return evaluation.Episode(0.0, 0.0, len(counts), False, False, 0.0, [], {}, {}, [], [],
                                  mask_counts=counts)

    episodes = [episode([[0, 0, 3], [2, 4, 2], [0, 0, 0]]), episode([[1, 5, 1], [0, 3, 0], [3, 3, 3]])]
    # Frames with a true vehicle: (0, 1) IoU 2/4, (1, 0) 1/5, (1, 1) 0/3, (1, 2) 3/3.
    assert evaluation.vehicle_frames(episodes, 4) == [(0, 1, 0.5), (1, 0, 0.2), (1, 1, 0.0), (1, 2, 1.0)]
    assert evaluation.vehicle_frames(episodes, 2) == [(0, 1, 0.5), (1, 2, 1.0)]   # first and last
    assert evaluation.vehicle_frames(episodes[:1] + [episode([[0, 0, 5]])], 3) == [(0, 1, 0.5)]
    assert evaluation.vehicle_frames([episode([[0, 0, 2]])], 3) == []
