"""What every agent's train step shares: the check of its batch of windows.

A batch follows the step convention (CONTRIBUTING.md): ``(batch_size, seq_len, ...)`` arrays of
the observations the agent reads, ``action`` float32 (…, A), ``reward`` float32 and the bool flags
``is_first`` / ``is_terminal`` (``is_truncated`` bootstraps and is not read). Every agent checks it
on the host, before its jitted update, with :func:`validate_batch`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

FLAG_KEYS = ("is_first", "is_terminal")


def batch_spec(batch_size: int, seq_len: int, observations: Mapping[str, tuple[tuple[int, ...], Any]],
               action_dim: int) -> dict[str, tuple[tuple[int, ...], Any]]:
    """name -> (shape, dtype) of every field an update reads; ``observations``: name ->
    (per-step shape, dtype)."""
    lead = (batch_size, seq_len)
    spec = {name: (lead + tuple(shape), dtype) for name, (shape, dtype) in observations.items()}
    spec.update(action=(lead + (action_dim,), jnp.float32), reward=(lead, jnp.float32))
    spec.update({name: (lead, jnp.bool_) for name in FLAG_KEYS})
    return spec


def validate_batch(batch: Mapping[str, Any], spec: Mapping[str, tuple[tuple[int, ...], Any]]) -> dict[str, Any]:
    """Checks keys, shapes and dtypes against ``spec`` (no device transfer) and returns the
    entries it names (extra keys are dropped). ValueError names the first problem."""
    missing = [name for name in spec if name not in batch]
    if missing:
        raise ValueError(f"batch is missing {missing} (needs {list(spec)})")
    for name, (shape, dtype) in spec.items():
        value = batch[name]
        if tuple(value.shape) != tuple(shape) or jnp.dtype(value.dtype) != jnp.dtype(dtype):
            raise ValueError(f"batch['{name}'] must be {jnp.dtype(dtype)} of shape {tuple(shape)}; got "
                             f"dtype {value.dtype}, shape {tuple(value.shape)}")
    return {name: batch[name] for name in spec}
