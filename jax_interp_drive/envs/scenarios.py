"""Scenario splits: the episode seeds of training, validation and test, disjoint by construction.

An episode's scenario (signal offsets, the ego's start, its route, the traffic) is fixed by its
reset seed, for a given env config. Each split owns its own range of seeds (``RANGES``), and no range overlaps another:

  train       every training reset (inline loop and actors): episode ``k`` of a stream named by
              integer words (run seed, actor, ...) resets with :func:`train_seed`, a hash of
              ``(words, k)`` mapped into the train range only;
  validation  evaluation during training (``eval.split``) and every choice of a setting;
  test        read only by the final evaluation (``experiments/evaluate.py --split test``).

Validation and test are stratified by route type. :func:`split_seeds` scans the seeds of the
split's range in order, classifies each planned route and deals them round-robin over
``ROUTE_TYPES``: scenario ``i`` has type ``ROUTE_TYPES[i % 5]``, so every prefix of 5·n scenarios
holds n of each type. ``SIZES`` is the number the final evaluation runs by default (training
evaluates the first ``eval.episodes``); later scenarios continue the same stream (e.g. to reach
10⁴ frames for e). The route of a seed depends only on the town and route settings
(``ROUTE_FIELDS``), not on the traffic density: the ego is placed and its route planned before
any other vehicle is spawned.

Route types: :mod:`jax_interp_drive.envs.route_types`.
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence

import numpy as np

from jax_interp_drive.config import merge_config
from jax_interp_drive.envs import urban
from jax_interp_drive.envs.route_types import ROUTE_TYPES, junction_moves, route_type  # noqa: F401 (part of the splits' API)

SPLITS = ("train", "validation", "test")
RANGES = {                                   # [start, stop) of each split's seeds, disjoint
    "validation": (1_000_000, 2_000_000),
    # [2_000_000, 2_500_000) and [2_500_000, 3_000_000) held the first and second test draws; each
    # was read before a setting was chosen, so each was retired (no split owns them now) and the
    # test split drawn afresh (CHANGELOG.md).
    "test": (3_000_000, 3_500_000),
    "train": (2**30, 2**31),                 # fits an int32, as every seed of a checkpoint must
}
SIZES = {"validation": 25, "test": 60}      # scenarios a split's evaluation runs by default
# The env fields that shape a seed's planned route (the town, the signals' draws, the route rule).
ROUTE_FIELDS = ("grid", "junction_spacing_m", "roundabout", "traffic_lights", "fast",
                "min_route_m", "max_route_m", "spawn_clearance_m")


def train_seed(stream: Sequence[int], episode: int) -> int:
    """The reset seed of training episode ``episode`` of the stream named by ``stream`` (non-negative
    ints: the run seed, then e.g. the actor's words): a hash into ``RANGES["train"]``."""
    if episode < 0 or any(word < 0 for word in stream):
        raise ValueError(f"training seed words must be non-negative ints, got {tuple(stream)} and "
                         f"episode {episode}")
    high, low = np.random.SeedSequence([*map(int, stream), int(episode)]).generate_state(2, np.uint32)
    start, stop = RANGES["train"]
    return start + ((int(high) << 32) | int(low)) % (stop - start)


def split_of(seed: int) -> str:
    """The split whose range holds ``seed``; ValueError if none does."""
    for name, (start, stop) in RANGES.items():
        if start <= seed < stop:
            return name
    raise ValueError(f"seed {seed} lies in no split's range {RANGES}")


def route_key(env_config: Mapping | None) -> tuple:
    """The values of ``ROUTE_FIELDS`` in an env config, defaults filled in (the town and route rule
    a split is for)."""
    config = merge_config(urban.default_config(), env_config, name="env")
    return tuple((name, config[name]) for name in ROUTE_FIELDS)


def split_seeds(split: str, count: int, env_config: Mapping | None = None) -> tuple[int, ...]:
    """The first ``count`` scenarios of ``split`` ("validation" or "test") for the town of
    ``env_config``: reset seeds, stratified round-robin over ``ROUTE_TYPES``."""
    return tuple(seed for seed, _ in split_scenarios(split, count, env_config))


def split_scenarios(split: str, count: int, env_config: Mapping | None = None) -> tuple[tuple[int, str], ...]:
    """``(seed, route type)`` of the first ``count`` scenarios of ``split`` (see :func:`split_seeds`)."""
    if split not in SIZES:
        raise ValueError(f"split must be one of {tuple(SIZES)} (training draws its own seeds), got {split!r}")
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise ValueError(f"count of scenarios must be a non-negative int, got {count!r}")
    return _stratified(split, route_key(env_config))(count)


@functools.lru_cache(maxsize=8)
def _stratified(split: str, key: tuple) -> "_Stream":
    return _Stream(split, key)


class _Stream:
    """A split's stratified scenarios, extended on demand by scanning its range in order."""

    def __init__(self, split: str, key: tuple):
        self.split, self.key = split, key
        self.env = urban.UrbanEnv(dict(key, num_vehicles=0, images=False))   # plans routes only
        self.found: dict[str, list[int]] = {name: [] for name in ROUTE_TYPES}
        self.next = RANGES[split][0]                                     # the next seed to classify

    def __call__(self, count: int) -> tuple[tuple[int, str], ...]:
        per_type = -(-count // len(ROUTE_TYPES))
        stop = RANGES[self.split][1]
        while any(len(seeds) < per_type for seeds in self.found.values()):
            if self.next == stop:
                raise ValueError(f"the {self.split} range {RANGES[self.split]} holds fewer than "
                                 f"{per_type} routes of each type {ROUTE_TYPES} in this town "
                                 f"({dict(self.key)})")
            self.env.reset(seed=self.next)
            self.found[route_type(self.env.route.lanes, self.env.town)].append(self.next)
            self.next += 1
        kinds = [ROUTE_TYPES[i % len(ROUTE_TYPES)] for i in range(count)]
        return tuple((self.found[kind][i // len(ROUTE_TYPES)], kind) for i, kind in enumerate(kinds))
