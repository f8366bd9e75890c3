"""The host training loop: collect, train, evaluate, checkpoint, log.

The replay lives on the host; the agent's `train_step` is the one jitted function (optionally
compiled over a device mesh, `train.sharding`). Replay records come from the run's
`collector.Collector` (`train.actors.backend`: the loop's own environment, or actors stepping
theirs concurrently with training); episodes are stepped by `acting.EpisodeStepper`, the one
episode loop of training, actors and evaluation. `schedule.Schedule` says when the loop trains,
evaluates and checkpoints. Every piece of state the loop owns (agent state, keys, replay,
counters, and the collector's own: the environment's episode as plain data where the loop steps
it) goes into each checkpoint (`resume.RunCheckpoints`), so a run resumed with `resume=True` continues where it stopped
(exactly where the loop steps its own environment). Nothing read back is unpickled.

Stopping: SIGINT and SIGTERM request a stop that `run` honours at its next safe point (between
loop iterations, never while a donated train step is in flight): it checkpoints, prints the resume
command and raises `Interrupted` (exit code 128 + signal; `signals.py`). A second signal exits at
once. Every train step's metrics and the new state are checked for non-finite values before that
state acts, is pushed to actors, evaluated or checkpointed; a diverged state is never saved.
Resuming honours the config fields in `resume.RESUMABLE` (e.g. a larger `train.total_steps`
extends a run) and refuses any other change by name.
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import ml_collections

from jax_interp_drive import algorithms, evaluation, sharding
from jax_interp_drive.collector import make_collector
from jax_interp_drive.config import (CONFIG_FILE, FINAL_EVAL_FILE, load_config, save_config,  # noqa: F401
                                     write_atomic)                                         # (re-exported)
from jax_interp_drive.experiment import EnvSpec, add_policy_observations, validate_config
from jax_interp_drive.logger import Progress, RunLog, Timings, make_run_dir
from jax_interp_drive.resume import RunCheckpoints, has_checkpoint
from jax_interp_drive.schedule import Schedule
from jax_interp_drive.signals import Interrupted, StopRequest, StopRequested, stop_requests
from jax_interp_drive.updater import Updater

WAIT_S = 0.2                  # longest wait for a collector's records between stop checks


class Trainer:
    """Owns one run: its agent state, learner, collector and replay, evaluator, logger and checkpoints."""

    def __init__(self, config: ml_collections.ConfigDict, run_dir: Path | None = None,
                 resume: bool = False):
        validate_config(config)               # before any directory or expensive object exists
        if run_dir is not None and not resume and has_checkpoint(run_dir):
            raise ValueError(f"{run_dir} already holds a run with checkpoints: continue it with "
                             f"--resume {run_dir}, or pick another --run_dir")
        self.algo = algorithms.get(config.agent)
        self.config = config
        self.schedule = Schedule.from_config(config)
        add_policy_observations(config)
        # First, before any computation: it may join a multi-host job (jax.distributed).
        learner = sharding.make_learner(self.algo.train_step, config.train.get("sharding"))
        self.run_dir = Path(run_dir) if run_dir else make_run_dir(config.train.log_dir,
                                                                  config.train.name)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # Wall seconds this run has trained: this process's since it started, plus the earlier
        # processes' up to the checkpoint it resumed (None: a checkpoint that did not record them).
        self._process_start, self._seconds_before = time.perf_counter(), 0.0
        if not resume:
            save_config(config, self.run_dir)
        # The step whose later metric lines a resumed (or restarted) run drops: see logger.py.
        resumed_step = 0 if (self.run_dir / "metrics.jsonl").exists() else None
        self.evaluator = evaluation.Evaluator(self.algo, config, self.run_dir)
        env = EnvSpec.of(self.evaluator.env)
        init_key, key = jax.random.split(jax.random.key(config.seed))
        # One jitted program instead of ~180 small eager ones: 17.6 -> 10.1 s at the CPU preset,
        # bit-identical parameters.
        init = jax.jit(lambda k: self.algo.init(k, config[config.agent], env.shapes, env.action_dim))
        self.timings = Timings()                                # seconds per loop phase
        self.updater = Updater(self.algo, config, self.schedule, learner,
                               learner.place_state(init(init_key)), key, self.timings,
                               lambda: self.checkpointer.latest_step())
        self.step = 0                                           # environment steps stored
        self.episodes = 0
        self.latest = {}                                        # latest returns for the progress bar
        self.collector = make_collector(config, self, env.shapes, env.float_dtypes, env.action_dim,
                                        self.run_dir, self.timings)
        self.replay = self.collector.replay
        self.config_changes: dict[str, tuple] = {}              # resumed with these (honoured)
        self._rate_start = (time.perf_counter(), 0)            # (time, step) steps/s counts from
        self.checkpointer = RunCheckpoints(self.run_dir, config, env.checkpoint_info(config.agent),
                                           self.updater, self.collector)
        self.stop = StopRequest(self.checkpointer.latest_step)  # set by SIGINT / SIGTERM in run()
        if resume:
            try:
                counters, self.config_changes = self.checkpointer.restore(self.schedule.total_steps)
            except BaseException:
                self.close()         # Orbax's threads would print pages at interpreter exit
                raise
            self.step, self.episodes, self.latest = counters["step"], counters["episodes"], counters["latest"]
            self._seconds_before = counters.get("run_seconds")
            resumed_step = self.step
        self.log = RunLog(self.run_dir, resume_step=resumed_step)

    @property
    def state(self):
        """The agent state that acts next."""
        return self.updater.state

    @property
    def run_seconds(self) -> float | None:
        """Wall seconds the run has trained to this step, over its processes: the time between a
        stop and its resume, and steps redone after a resume, do not count (None: unknown)."""
        if self._seconds_before is None:
            return None
        return self._seconds_before + time.perf_counter() - self._process_start

    def _timed(self, metrics: dict) -> dict:
        """``metrics`` with ``run_seconds`` added where it is known."""
        seconds = self.run_seconds
        return metrics if seconds is None else {**metrics, "run_seconds": round(seconds, 1)}

    @property
    def updates(self) -> int:
        """Train steps done: the policy version."""
        return self.updater.updates

    def next_key(self) -> jax.Array:
        """The key to use now, split off the run's key stream (on the device)."""
        return self.updater.next_key()

    def save(self) -> None:
        """Checkpoints everything the loop owns at the current step (once per step)."""
        with self.timings("checkpoint"):
            self.checkpointer.save(self.step, self.episodes, self.latest, self.run_seconds)

    def collect_step(self) -> dict[str, float] | None:
        """Stores the collector's records until one environment step arrived; returns episode
        stats when that step ended an episode."""
        while True:
            self.stop.check()                    # a safe point: nothing in flight while waiting
            for record, episode in self.collector.steps(timeout=WAIT_S):
                if not record["is_first"]:
                    self.step += 1
                    if episode is not None:
                        self.episodes += 1
                    return episode

    def _train(self) -> None:
        """A train step (:class:`updater.Updater`) whose metrics and state are checked before the
        state is used: before the collector acts with it (every `sync_every` train steps), before
        an evaluation or checkpoint, else after the next step is dispatched."""
        previous = self.updater.train(self.replay, self.step)
        if previous is not None:
            self._check_pending(previous)
        if self.updates % self.collector.sync_every == 0:
            self._check_pending()
            self.collector.push_policy()

    def _check_pending(self, pending=None) -> None:
        """Checks a train step (default: the latest unchecked one) and logs its metrics."""
        checked = self.updater.check_pending(pending)
        if checked is not None and self.schedule.logs(checked[0]):
            with self.timings("log"):
                step, metrics = checked
                start_time, start_step = self._rate_start
                metrics["steps_per_second"] = (step - start_step) / max(time.perf_counter() - start_time, 1e-9)
                metrics["updates"] = float(self.updates)                            # gradient steps
                metrics["pretrain_updates"] = float(self.updater.pretrain_updates)  # model-only ones
                metrics.update(self.collector.metrics())                             # e.g. actor restarts
                metrics.update({f"seconds/{phase}": seconds                          # wall s per loop
                                for phase, seconds in self.timings.items()})         # phase, so far
                self.log.write(step, self._timed(metrics), prefix="train/")

    def evaluate(self) -> dict[str, float]:
        """Evaluation episodes (no action repeat) with the figures written under eval/<step>/."""
        self._check_pending()
        with self.timings("evaluate"):
            summary = self.evaluator(self.state, self.step)
        self.log.write(self.step, self._timed(summary), prefix="eval/")
        self.latest["eval_return"] = summary["return"]
        return summary

    def _iteration(self) -> dict[str, float] | None:
        """One environment step stored, and what the schedule runs after it; returns the
        evaluation's summary where one ran."""
        episode, schedule, summary = self.collect_step(), self.schedule, None
        if episode is not None:
            with self.timings("log"):
                self.log.write(self.step, episode, prefix="train_episode/")
            self.latest["train_return"] = round(episode["return"], 2)
        if schedule.trains(self.step) and self.replay.can_sample():
            self.updater.pretrain_model(self.replay, self.step,
                                        functools.partial(self.log.write, prefix="pretrain/"))
            for _ in range(schedule.updates_per_step):
                self._train()
        if schedule.evaluates(self.step):
            summary = self.evaluate()
        if schedule.checkpoints(self.step):
            self._check_pending()
            self.save()
        return summary

    def run(self) -> dict[str, float]:
        """Trains until `train.total_steps`; checkpoints on the way and at the end.

        SIGINT / SIGTERM: checkpoint at the next safe point, print the resume command, raise
        `Interrupted`. A non-finite metric or state stops the run with FloatingPointError naming
        the step and the terms, before that state is used or saved, so the latest checkpoint
        stays finite. A resumed run that had already finished returns its final evaluation.
        The collector starts here and is closed (every thread, process or Ray actor stopped)
        before it returns or raises; steps actors sent beyond `total_steps` are not stored.
        """
        total, final = self.schedule.total_steps, self.run_dir / FINAL_EVAL_FILE
        if self.step >= total and final.exists():
            print(f"{self.run_dir} already finished at step {self.step} (train.total_steps={total}); "
                  f"extend it with --config.train.total_steps=N", flush=True)
            return json.loads(final.read_text())
        if self.config_changes:
            save_config(self.config, self.run_dir)
            print("resume with " + ", ".join(f"{k}: {a!r} -> {b!r}"
                                             for k, (a, b) in self.config_changes.items()), flush=True)
            self.config_changes = {}
        progress = Progress(total, initial=self.step)
        self._rate_start = (time.perf_counter(), self.step)
        summary = self.evaluator.written(self.step)                # before a resume
        with stop_requests(self.stop.request):
            try:
                self.collector.start()
                while self.step < total:
                    self.stop.check()
                    summary = self._iteration() or summary
                    with self.timings("log"):
                        progress.update(1, **self.latest)
                self._check_pending()
                if not summary or not self.schedule.evaluates(self.step):
                    summary = self.evaluate()
                self.save()
            except StopRequested:
                self.collector.close()
                self._check_pending()
                self.save()
                raise Interrupted.at_checkpoint(self.stop.signum, self.step, self.run_dir) from None
            finally:
                self.collector.close()
                progress.close()
                self.log.close()
        write_atomic(final, json.dumps(summary, indent=2))
        return summary

    def close(self) -> None:
        """Releases the checkpoint manager (and its threads); the trainer saves no more."""
        self.checkpointer.close()
