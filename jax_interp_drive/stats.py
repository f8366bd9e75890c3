"""Aggregate scores over runs with stratified-bootstrap confidence intervals (``rliable``).

The statistics of Agarwal et al. (2021), "Deep RL at the edge of the statistical precipice":
mean and interquartile mean (IQM) with 95 % stratified bootstrap CIs, and performance profiles.
Scores are arrays ``(runs, tasks, ...)``: here runs are seeds and tasks are evaluation
scenarios (the same episode seeds for every seed of a method), so the bootstrap resamples the
seeds within each scenario and, with ``over_tasks`` (the default), the scenarios too. A method
with one seed (a reference policy) then still gets an interval from its episodes.

rliable draws its resamples from numpy's global generator; every function here seeds it
from ``seed`` and restores its state afterwards, so the intervals are reproducible.
"""

from __future__ import annotations

import contextlib
from collections.abc import Mapping
from typing import NamedTuple

import numpy as np
from rliable import library, metrics

CONFIDENCE = 0.95
STATISTICS = {"mean": metrics.aggregate_mean, "iqm": metrics.aggregate_iqm}


class Interval(NamedTuple):
    """A point estimate and its confidence interval; arrays of one shape (() for a scalar)."""

    point: np.ndarray
    low: np.ndarray
    high: np.ndarray


@contextlib.contextmanager
def _seeded(seed: int):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _check(name: str, scores: np.ndarray) -> np.ndarray:
    scores = np.asarray(scores, np.float64)
    if scores.ndim < 2 or scores.shape[0] < 1 or scores.shape[1] < 1:
        raise ValueError(f"scores of '{name}' must be (runs, tasks, ...) with at least one of each, "
                         f"got shape {scores.shape}")
    if not np.all(np.isfinite(scores)):
        raise ValueError(f"scores of '{name}' contain {int(np.sum(~np.isfinite(scores)))} non-finite values")
    return scores


def _aggregate(statistic: str):
    """(runs, tasks, ...) -> (...) : the statistic over runs and tasks at every trailing index."""
    if statistic not in STATISTICS:
        raise ValueError(f"unknown statistic '{statistic}' (known: {sorted(STATISTICS)})")
    reduce = STATISTICS[statistic]

    def aggregate(scores: np.ndarray) -> np.ndarray:
        flat = scores.reshape(scores.shape[:2] + (-1,))                     # (runs, tasks, K)
        values = np.array([reduce(flat[..., k]) for k in range(flat.shape[-1])])
        return values.reshape(scores.shape[2:] or (1,))
    return aggregate


def intervals(scores: Mapping[str, np.ndarray], statistic: str = "mean", *, over_tasks: bool = True,
              reps: int = 2000, confidence: float = CONFIDENCE, seed: int = 0) -> dict[str, Interval]:
    """name -> :class:`Interval` of ``statistic`` ("mean" or "iqm") over runs and tasks of each
    ``(runs, tasks, ...)`` array (trailing axes, e.g. evaluation steps, keep their shape)."""
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if reps < 1:
        raise ValueError(f"reps must be >= 1, got {reps}")
    checked = {name: _check(name, value) for name, value in scores.items()}
    aggregate = _aggregate(statistic)
    result = {}
    for name, value in checked.items():
        with _seeded(seed):
            points, cis = library.get_interval_estimates(
                {name: value}, aggregate, task_bootstrap=over_tasks, reps=reps,
                confidence_interval_size=confidence)
        shape = value.shape[2:]
        result[name] = Interval(points[name].reshape(shape), cis[name][0].reshape(shape),
                                cis[name][1].reshape(shape))
    return result


def performance_profile(scores: Mapping[str, np.ndarray], taus: np.ndarray, *, over_tasks: bool = True,
                        reps: int = 2000, confidence: float = CONFIDENCE, seed: int = 0) -> dict[str, Interval]:
    """name -> :class:`Interval` of the fraction of (run, task) scores above each threshold of
    ``taus`` (K,), with its bootstrap CI: the score distribution of Agarwal et al."""
    taus = np.asarray(taus, np.float64)
    if taus.ndim != 1 or taus.size == 0:
        raise ValueError(f"taus must be a non-empty 1-D array, got shape {taus.shape}")
    checked = {name: _check(name, value) for name, value in scores.items()}
    with _seeded(seed):
        profiles, cis = library.create_performance_profile(
            checked, taus, task_bootstrap=over_tasks, reps=reps, confidence_interval_size=confidence)
    return {name: Interval(profiles[name], cis[name][0], cis[name][1]) for name in checked}


def plot_performance_profile(profiles: Mapping[str, Interval], taus: np.ndarray, ax, xlabel: str) -> None:
    """Draws each profile with its CI band on the matplotlib axes ``ax``."""
    from rliable import plot_utils

    names = list(profiles)
    plot_utils.plot_performance_profiles(
        {n: profiles[n].point for n in names}, np.asarray(taus),
        performance_profile_cis={n: np.stack([profiles[n].low, profiles[n].high]) for n in names},
        ax=ax, xlabel=xlabel, ylabel="fraction of episodes with score > τ", legend=True,
        labelsize="medium", ticklabelsize="medium", legendsize="small")
