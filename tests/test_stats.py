"""Bootstrap intervals, IQM and performance profiles (stats.py) on known distributions."""

from __future__ import annotations

import numpy as np
import pytest

from jax_interp_drive import stats


def test_iqm_is_the_hand_computed_trimmed_mean():
    # 8 scores, sorted -50, 1, 2, 3, 4, 5, 6, 1000: IQM drops the lowest and highest 2 (25 % each)
    # and averages 2, 3, 4, 5.
    scores = np.array([[6.0, 1.0, 1000.0, 3.0], [5.0, 2.0, 4.0, -50.0]])   # (runs 2, tasks 4)
    result = stats.intervals({"a": scores}, "iqm", reps=200)["a"]
    assert result.point.shape == () and float(result.point) == pytest.approx(3.5)
    mean = stats.intervals({"a": scores}, "mean", reps=200)["a"]
    assert float(mean.point) == pytest.approx(971.0 / 8)


def test_mean_ci_contains_the_true_mean_and_shrinks_with_n():
    rng = np.random.default_rng(0)
    true_mean, widths = 0.3, []
    for tasks in (20, 500):
        scores = (rng.random((5, tasks)) < true_mean).astype(np.float64)   # Bernoulli(0.3) episodes
        interval = stats.intervals({"m": scores}, reps=500)["m"]
        assert interval.low <= true_mean <= interval.high, (tasks, interval)
        assert interval.low <= interval.point <= interval.high
        widths.append(float(interval.high - interval.low))
    # The width falls as 1/sqrt(n): 25x the episodes, about 1/5 the width.
    assert widths[1] < widths[0] / 3, widths


def test_coverage_of_the_mean_over_repeated_experiments():
    rng = np.random.default_rng(1)
    hits = 0
    for trial in range(40):
        scores = rng.normal(2.0, 1.0, (3, 30))
        interval = stats.intervals({"n": scores}, reps=300, seed=trial)["n"]
        hits += bool(interval.low <= 2.0 <= interval.high)
    assert hits >= 33, hits   # nominal 95 % of 40 = 38; binomial slack


def test_intervals_are_reproducible_and_leave_numpys_generator_alone():
    scores = np.random.default_rng(2).random((4, 12))
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = stats.intervals({"x": scores}, "iqm", reps=300, seed=7)["x"]
    np.testing.assert_array_equal(np.random.get_state()[1], before)
    second = stats.intervals({"x": scores}, "iqm", reps=300, seed=7)["x"]
    other = stats.intervals({"x": scores}, "iqm", reps=300, seed=8)["x"]
    assert first == second and (first.low, first.high) != (other.low, other.high)


def test_trailing_axes_give_one_interval_per_step():
    rng = np.random.default_rng(3)
    scores = rng.random((5, 1, 4)) + np.arange(4)          # (seeds, one task, 4 eval steps)
    result = stats.intervals({"c": scores}, over_tasks=False, reps=300)["c"]
    assert result.point.shape == result.low.shape == result.high.shape == (4,)
    np.testing.assert_allclose(result.point, scores.mean(axis=(0, 1)))
    assert np.all(result.low <= result.point) and np.all(result.point <= result.high)
    assert np.all(np.diff(result.point) > 0.5)


def test_one_run_still_gets_an_interval_from_its_tasks():
    scores = np.array([[0.0, 1.0, 1.0, 0.0, 1.0, 0.0, 1.0, 1.0]])   # one seed, 8 episodes
    result = stats.intervals({"ref": scores}, reps=500)["ref"]
    assert float(result.point) == 0.625 and result.low < 0.625 < result.high
    fixed = stats.intervals({"ref": scores}, over_tasks=False, reps=100)["ref"]
    assert fixed.low == fixed.high == 0.625                          # nothing left to resample


def test_performance_profile_by_hand():
    scores = np.array([[0.1, 0.5, 0.9, 0.95], [0.2, 0.6, 0.7, 1.0]])   # (2, 4)
    taus = np.array([0.0, 0.5, 0.8, 1.0])
    profile = stats.performance_profile({"p": scores}, taus, reps=300)["p"]
    np.testing.assert_allclose(profile.point, [1.0, 5 / 8, 3 / 8, 0.0])  # fraction strictly above τ
    assert np.all(profile.low <= profile.point + 1e-12) and np.all(profile.point <= profile.high + 1e-12)


def test_bad_scores_are_named():
    with pytest.raises(ValueError, match="scores of 'b' contain 1 non-finite values"):
        stats.intervals({"b": np.array([[1.0, np.nan]])})
    with pytest.raises(ValueError, match=r"scores of 'c' must be \(runs, tasks, ...\)"):
        stats.intervals({"c": np.ones(3)})
    with pytest.raises(ValueError, match="unknown statistic 'median'"):
        stats.intervals({"d": np.ones((2, 2))}, "median")
    with pytest.raises(ValueError, match="taus must be a non-empty 1-D array"):
        stats.performance_profile({"e": np.ones((2, 2))}, np.array([]))
