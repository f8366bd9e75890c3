"""Typed configuration helpers shared by every module, and a run's saved config.

Each module owns a ``default_config()`` returning an ``ml_collections.ConfigDict`` with the
paper's defaults; ``ConfigDict`` locks the type of each field. Constructors accept overrides as a
``ConfigDict``, a plain mapping or ``None`` and merge them with :func:`merge_config`, which refuses
unknown keys by name instead of silently ignoring them. A run directory holds its resolved
experiment config as JSON (:data:`CONFIG_FILE`, :func:`save_config`, :func:`load_config`), and
a finished run its final evaluation (:data:`FINAL_EVAL_FILE`, :func:`finished`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import ml_collections

CONFIG_FILE = "config.json"
FINAL_EVAL_FILE = "final_eval.json"      # written when a run reaches train.total_steps


def finished(run_dir: str | Path) -> bool:
    """Whether the run in ``run_dir`` reached its ``train.total_steps`` (its final evaluation exists)."""
    return (Path(run_dir) / FINAL_EVAL_FILE).is_file()


def merge_config(
    defaults: ml_collections.ConfigDict,
    overrides: Mapping[str, Any] | ml_collections.ConfigDict | None,
    name: str = "config",
) -> ml_collections.ConfigDict:
    """Returns a copy of ``defaults`` updated with ``overrides``.

    Raises:
      ValueError: naming the first key of ``overrides`` that ``defaults`` does not have, or a
        value whose type does not match the default's type.
    """
    merged = ml_collections.ConfigDict(defaults.to_dict(preserve_field_references=False))
    if overrides is None:
        return merged
    if isinstance(overrides, ml_collections.ConfigDict):
        overrides = overrides.to_dict()
    _update(merged, overrides, name)
    return merged


def _update(target: ml_collections.ConfigDict, overrides: Mapping[str, Any], prefix: str) -> None:
    for key, value in overrides.items():
        path = f"{prefix}.{key}"
        if key not in target:
            known = ", ".join(sorted(target.keys()))
            raise ValueError(f"unknown config key '{path}' (known keys: {known})")
        current = target[key]
        if isinstance(current, ml_collections.ConfigDict):
            if not isinstance(value, Mapping | ml_collections.ConfigDict):
                raise ValueError(f"config key '{path}' is a group; got {type(value).__name__}")
            if isinstance(value, ml_collections.ConfigDict):
                value = value.to_dict()
            _update(current, value, path)
            continue
        try:
            target[key] = value
        except TypeError as error:
            raise ValueError(f"bad value for config key '{path}': {error}") from None


def save_config(config: ml_collections.ConfigDict, run_dir: Path) -> None:
    """Writes the resolved config as JSON into the run directory (atomically)."""
    write_atomic(Path(run_dir) / CONFIG_FILE, config.to_json_best_effort(indent=2, sort_keys=True))


def write_atomic(path: Path, text: str) -> None:
    """Writes ``text`` to ``path`` through a rename: a process stopped at any instant leaves the
    old file or the new one, never a part of it."""
    partial = path.with_name(f".{path.name}.partial")
    partial.write_text(text)
    os.replace(partial, path)


def load_config(run_dir: Path) -> ml_collections.ConfigDict:
    """Reads the resolved config saved with a run."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a run directory?")
    return ml_collections.ConfigDict(lists_to_tuples(json.loads(path.read_text())))


def lists_to_tuples(value):
    """JSON has no tuples; the configs hold sequences as tuples (hashable, for jit)."""
    if isinstance(value, dict):
        return {k: lists_to_tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(lists_to_tuples(v) for v in value)
    return value


def flatten_named(tree: Mapping[str, Any], sep: str = "/", prefix: str = "") -> dict[str, Any]:
    """The leaves of a nested mapping by ``sep``-joined key path: ``{"a": {"b": 1}}`` -> ``{"a/b": 1}``."""
    out = {}
    for key, value in tree.items():
        if isinstance(value, Mapping):
            out.update(flatten_named(value, sep, f"{prefix}{key}{sep}"))
        else:
            out[prefix + key] = value
    return out
