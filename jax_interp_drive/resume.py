"""What a resumed run may change: the config diff against its checkpoint, checked by name.

A checkpoint stores the resolved config it was written with. Resuming compares it field by
field with the config given now: the fields under :data:`RESUMABLE` (the step budget, logging,
checkpoint, evaluation, actor and sharding settings, the convolution backend) may change; any
other change, and any under :data:`NOT_RESUMABLE`, is refused naming the field, because the
environment (restored mid-episode), the agent, the replay, the seed and the action repeat shape
the saved state.
"""

from __future__ import annotations

import json
from pathlib import Path

import ml_collections

from jax_interp_drive import algorithms
from jax_interp_drive.config import flatten_named, lists_to_tuples

RESUMABLE = ("train.total_steps", "train.log_every", "train.checkpoint_every", "train.log_dir",
             "train.name", "train.transfer_guard", "train.random_steps", "train.learning_starts",
             "train.train_every", "train.updates_per_step", "train.actors", "train.sharding", "eval",
             # the convolution backend: same parameters and function on either
             *(f"{name}.conv_backend" for name, algo in algorithms.ALGORITHMS.items()
               if "conv_backend" in algo.default_config()))
NOT_RESUMABLE = ("train.actors.num_actors", "train.sharding.num_processes",
                 "train.sharding.process_id")          # one replay shard per actor / per host


def has_checkpoint(run_dir: str | Path) -> bool:
    """Whether `run_dir/checkpoints` holds a complete checkpoint (without opening it)."""
    directory = Path(run_dir) / "checkpoints"
    return directory.is_dir() and any(p.name.isdigit() and p.is_dir() for p in directory.iterdir())


def config_changes(saved: ml_collections.ConfigDict, config: ml_collections.ConfigDict
                   ) -> dict[str, tuple]:
    """`{dotted field: (saved value, new value)}` for every leaf both have that differs (a field
    added to the code since the run was saved keeps its default's behaviour)."""
    old, new = (flatten_named(json.loads(c.to_json_best_effort(sort_keys=True)), ".") for c in (saved, config))
    return {k: (old[k], new[k]) for k in sorted(old.keys() & new.keys()) if old[k] != new[k]}


def resumable(field: str) -> bool:
    """Whether a resumed run may change the dotted config `field`."""
    def under(names):
        return any(field == name or field.startswith(name + ".") for name in names)
    return under(RESUMABLE) and not under(NOT_RESUMABLE)


def check_changes(saved_json: str, config: ml_collections.ConfigDict, run_dir: Path) -> dict[str, tuple]:
    """The changes of `config` against a checkpoint's config (its JSON); ValueError naming every
    change a resumed run may not make."""
    saved = ml_collections.ConfigDict(lists_to_tuples(json.loads(saved_json)))
    changes = config_changes(saved, config)
    refused = [field for field in changes if not resumable(field)]
    if refused:
        old, new = changes[refused[0]]
        raise ValueError(
            f"cannot resume {run_dir} with {refused[0]} changed ({old!r} in its checkpoint, "
            f"{new!r} now)" + (f" nor {', '.join(refused[1:])}" if refused[1:] else "") +
            f": the checkpoint was written for another config; only {', '.join(RESUMABLE)} "
            f"may change on resume (not {', '.join(NOT_RESUMABLE)})")
    return changes
