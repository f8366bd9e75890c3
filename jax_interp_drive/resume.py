"""Resuming a run: its checkpoints, and what a resumed run may change (the config diff, by name).

:class:`RunCheckpoints` saves and restores everything a training loop owns: the agent state, the
updater's key and counters, the replay, the collector's state, the loop's counters and the
resolved config.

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
from jax_interp_drive.checkpoint import CheckpointError, Checkpointer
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


class RunCheckpoints:
    """A training run's checkpoints, `run_dir/checkpoints`: the `updater`'s agent state and the
    host state of the loop's parts, at most one per step.

    Args:
      run_dir: the run's directory.
      config: the run's resolved config (saved in each checkpoint, compared on restore).
      info: what the agent observes (``agent``, ``action_dim``, ``observation_spec``): a policy
        loads without an environment.
      updater: the loop's :class:`updater.Updater` (agent state, key stream, update counters).
      collector: the loop's :class:`collector.Collector` (its replay and its own state).
    """

    def __init__(self, run_dir: Path, config: ml_collections.ConfigDict, info: dict, updater, collector):
        self.run_dir, self.config, self.info = Path(run_dir), config, info
        self.updater, self.collector = updater, collector
        self.checkpointer = Checkpointer(self.run_dir / "checkpoints")

    def latest_step(self) -> int | None:
        return self.checkpointer.latest_step()

    def all_steps(self) -> list[int]:
        return self.checkpointer.all_steps()

    def host_state(self, step: int, episodes: int, latest: dict, run_seconds: float | None) -> dict:
        """What is saved beside the agent state, with the loop's counters (`latest`: the latest
        returns shown by the progress bar; `run_seconds`: wall seconds the run has trained)."""
        updater = self.updater.state_dict()
        counters = {"step": step, "updates": updater["updates"], "episodes": episodes,
                    "pretrain_updates": updater["pretrain_updates"], "latest": latest,
                    "run_seconds": run_seconds, "backend": self.collector.name}
        return {"replay": self.collector.replay.state_dict(), "key": updater["key"],
                "counters": json.dumps(counters),
                "config": self.config.to_json_best_effort(sort_keys=True),
                **self.collector.state_dict()}

    def save(self, step: int, episodes: int, latest: dict, run_seconds: float | None) -> None:
        """Checkpoints the run at `step`, unless a checkpoint of that step exists."""
        if self.checkpointer.latest_step() != step:
            self.checkpointer.save(step, self.updater.state,
                                   self.host_state(step, episodes, latest, run_seconds), self.info)

    def restore(self, total_steps: int) -> tuple[dict, dict[str, tuple]]:
        """Restores the latest checkpoint into the updater, the replay and the collector; returns
        the loop's counters (``step``, ``episodes``, ``latest``, ``run_seconds`` where the checkpoint
        has it) and the config changes the resumed
        run honours. ValueError names a refused config change or a budget below the checkpoint."""
        step, agent_state, host = self.checkpointer.restore(self.updater.state)
        changes = check_changes(str(host["config"]), self.config, self.run_dir)
        if total_steps < step:
            raise ValueError(f"train.total_steps={total_steps} is below the checkpoint's step {step} "
                             f"in {self.run_dir}")
        counters = json.loads(str(host["counters"]))
        self.collector.check_resumable(counters["backend"])
        self.updater.restore(agent_state, host["key"], counters["updates"], counters["pretrain_updates"])
        self.collector.replay.load_state_dict(host["replay"])
        try:
            self.collector.restore(host)
            if counters["step"] != step:
                raise ValueError(f"its counters hold step {counters['step']}")
        except ValueError as error:
            raise CheckpointError(f"checkpoint step {step} in {self.checkpointer.directory}: "
                                  f"{error}") from None
        return counters, changes

    def close(self) -> None:
        """Releases the checkpoint manager and its threads."""
        self.checkpointer.close()
