"""Synthetic replay batches for the tests (random images, actions, rewards; flags set by hand)."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def random_batch(spec: Mapping[str, tuple[int, ...]], lead: tuple[int, int], seed: int = 0,
                 action_dim: int = 2) -> dict[str, np.ndarray]:
    """A (B, T) batch in the step convention (CONTRIBUTING.md): uint8 images per ``spec`` entry,
    uniform actions in [-1, 1], normal rewards, every window starting an episode (``is_first``
    at t = 0), no terminal or truncation. Tests set episode starts and ends inside windows."""
    rng = np.random.default_rng(seed)
    batch = {name: rng.integers(0, 256, lead + tuple(shape), dtype=np.uint8) for name, shape in spec.items()}
    batch.update(action=rng.uniform(-1, 1, lead + (action_dim,)).astype(np.float32),
                 reward=rng.normal(size=lead).astype(np.float32),
                 is_first=np.zeros(lead, bool), is_terminal=np.zeros(lead, bool),
                 is_truncated=np.zeros(lead, bool))
    batch["is_first"][:, 0] = True
    return batch
