"""The host training loop: collect, train, evaluate, checkpoint, log.

The replay lives on the host; the agent's `train_step` is the one jitted function (optionally
compiled over a device mesh, `train.sharding`). Replay records come from the run's
`collector.Collector` (`train.actors.backend`: the loop's own environment, or actors stepping
theirs concurrently with training); episodes are stepped by `acting.EpisodeStepper`, the one
episode loop of training, actors and evaluation. `schedule.Schedule` says when the loop trains,
evaluates and checkpoints. Every piece of state the loop owns (agent state, keys, replay,
counters, and the collector's own: the environment's episode as plain data where the loop steps
it) goes into each checkpoint, so a run resumed with `resume=True` continues where it stopped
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

import json
import signal
import sys
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jax_interp_drive import acting, algorithms, envs, evaluation, sharding
from jax_interp_drive.checkpoint import CheckpointError, Checkpointer
from jax_interp_drive.collector import make_collector
from jax_interp_drive.config import CONFIG_FILE, load_config, save_config, write_atomic
from jax_interp_drive.experiment import validate_config
from jax_interp_drive.logger import MetricsLogger, Progress, Timings, make_run_dir
from jax_interp_drive.replay import SIDE_FIELDS
from jax_interp_drive.resume import check_changes, has_checkpoint
from jax_interp_drive.schedule import Schedule
from jax_interp_drive.signals import Interrupted, stop_requests

WAIT_S = 0.2                  # longest wait for a collector's records between stop checks


class _StopRequested(Exception):
    """Raised at a safe point of the loop once a stop signal arrived."""


@jax.jit
def _finite_parts(state) -> dict[str, jax.Array]:
    """One bool per top-level field of `state` (e.g. '.actor_params'): all its float leaves finite."""
    parts: dict[str, list] = defaultdict(list)
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            parts[jax.tree_util.keystr(path[:1])].append(jnp.all(jnp.isfinite(leaf)))
    return {name: jnp.all(jnp.stack(flags)) for name, flags in parts.items()}


class Trainer:
    """Owns one run: its agent state, learner, collector and replay, evaluator, logger and checkpoints."""

    def __init__(self, config: ml_collections.ConfigDict, run_dir: Path | None = None,
                 resume: bool = False):
        validate_config(config)               # before any directory or expensive object exists
        if run_dir is not None and not resume and has_checkpoint(run_dir):
            raise ValueError(f"{run_dir} already holds a run with checkpoints: continue it with "
                             f"--resume {run_dir}, or pick another --run_dir")
        self.algo = algorithms.get(config.agent)
        self.agent_config = config[config.agent]
        self.config = config
        self.schedule = Schedule.from_config(config)
        inputs = acting.policy_inputs(self.agent_config)   # the observations the policy reads
        if "state" in inputs:           # an oracle (sac_state): the env adds its privileged vector
            config.env.observe_state = True
        measurements = tuple(name for name in inputs if name in envs.urban.MEASUREMENTS)
        if measurements:                # e.g. the speedometer: the env adds those observations
            config.env.measurements = tuple(dict.fromkeys(tuple(config.env.measurements) + measurements))
        self.transfer_guard = config.train.get("transfer_guard", "disallow")  # absent in old runs
        # First, before any computation: it may join a multi-host job (jax.distributed).
        self.learner = sharding.make_learner(self.algo.train_step, config.train.get("sharding"))
        self.run_dir = Path(run_dir) if run_dir else make_run_dir(config.train.log_dir,
                                                                  config.train.name)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_config(config, self.run_dir)
        # The step whose later metric lines a resumed (or restarted) run drops: see logger.py.
        self.resumed_step = 0 if (self.run_dir / "metrics.jsonl").exists() else None
        self.evaluator = evaluation.Evaluator(self.algo, config, self.run_dir)
        spaces = self.evaluator.env.observation_space.spaces
        spec = {name: space.shape for name, space in spaces.items()}
        dtypes = {name: space.dtype for name, space in spaces.items() if space.dtype != np.uint8}
        self.action_dim = int(self.evaluator.env.action_space.shape[0])
        # What the agent observes, in every checkpoint: a policy loads without an environment.
        self.checkpoint_info = {"agent": config.agent, "action_dim": self.action_dim,
                                "observation_spec": {name: [list(space.shape), space.dtype.name]
                                                     for name, space in spaces.items()}}

        root = jax.random.key(config.seed)
        init_key, self.key = jax.random.split(root)
        # One jitted program instead of ~180 small eager ones: 17.6 -> 10.1 s at the CPU preset,
        # bit-identical parameters.
        init = jax.jit(lambda key: self.algo.init(key, self.agent_config, spec, self.action_dim))
        self.state = self.learner.place_state(init(init_key))
        self.step = 0                                           # environment steps stored
        self.updates = 0                                        # train steps done
        self.pretrain_updates = 0                               # model-only steps done
        self.episodes = 0
        self.latest = {}                                        # latest returns for the progress bar
        self.timings = Timings()                                # seconds per loop phase
        self.collector = make_collector(config, self, spec, dtypes, self.action_dim, self.run_dir,
                                        self.timings)
        self.replay = self.collector.replay
        self.stop_signal: int | None = None                     # set by SIGINT / SIGTERM in run()
        self.config_changes: dict[str, tuple] = {}              # resumed with these (honoured)
        self._pending = None                 # (step, device metrics, device finite flags) unchecked
        self._rate_start = (time.perf_counter(), 0)            # (time, step) steps/s counts from

        self.checkpointer = Checkpointer(self.run_dir / "checkpoints")
        if resume:
            try:
                self._restore()
            except BaseException:
                self.close()         # Orbax's threads would print pages at interpreter exit
                raise
            self.resumed_step = self.step
        self.logger: MetricsLogger | None = None                # opened by the first line logged

    # ----------------------------------------------------------------------------------- state
    def _host_state(self) -> dict:
        counters = {"step": self.step, "updates": self.updates, "episodes": self.episodes,
                    "pretrain_updates": self.pretrain_updates,
                    "latest": self.latest, "backend": self.collector.name}
        return {"replay": self.replay.state_dict(),
                "key": np.asarray(jax.device_get(jax.random.key_data(self.key))),
                "counters": json.dumps(counters),
                "config": self.config.to_json_best_effort(sort_keys=True),
                **self.collector.state_dict()}

    def save(self) -> None:
        """Checkpoints everything the loop owns at the current step (once per step)."""
        if self.checkpointer.latest_step() == self.step:
            return
        with self.timings("checkpoint"):
            self.checkpointer.save(self.step, self.state, self._host_state(), self.checkpoint_info)

    def _restore(self) -> None:
        step, agent_state, host = self.checkpointer.restore(self.state)
        changes = check_changes(str(host["config"]), self.config, self.run_dir)
        if self.schedule.total_steps < step:
            raise ValueError(f"train.total_steps={self.schedule.total_steps} is below the "
                             f"checkpoint's step {step} in {self.run_dir}")
        self.config_changes = changes                # written to config.json once run() resumes
        counters = json.loads(str(host["counters"]))
        self.collector.check_resumable(counters["backend"])
        self.state = self.learner.place_state(agent_state)
        self.key = jax.random.wrap_key_data(jax.device_put(host["key"]))
        self.replay.load_state_dict(host["replay"])
        self.step, self.episodes = counters["step"], counters["episodes"]
        self.updates = counters["updates"]
        self.pretrain_updates = counters["pretrain_updates"]
        self.latest = counters["latest"]
        try:
            self.collector.restore(host)
        except ValueError as error:
            raise CheckpointError(f"checkpoint step {step} in {self.checkpointer.directory}: "
                                  f"{error}") from None
        assert step == self.step, (step, self.step)

    # ------------------------------------------------------------------------------ collection
    def collect_step(self) -> dict[str, float] | None:
        """Stores the collector's records until one environment step arrived; returns episode
        stats when that step ended an episode."""
        while True:
            self._check_stop()                   # a safe point: nothing in flight while waiting
            for record, episode in self.collector.steps(timeout=WAIT_S):
                if not record["is_first"]:
                    self.step += 1
                    if episode is not None:
                        self.episodes += 1
                    return episode

    def next_key(self) -> jax.Array:
        """The key to use now, split off the run's key stream (on the device)."""
        with self._transfer_guard():
            self.key, key = acting.split_key(self.key)
        return key

    # ------------------------------------------------------------------------------- training
    def train_iteration(self):
        """One jitted train step on a fresh replay batch; returns the (device) metrics. The new
        state is unchecked: `run` checks it (`_check_pending`) before using it."""
        with self.timings("sample"):
            batch = self.replay.sample(self.learner.local_batch_size(self.agent_config.batch_size))
            for name in SIDE_FIELDS:                     # bookkeeping, not a training input
                batch.pop(name, None)
        with self.timings("train"), self._transfer_guard():   # the batch is the one transfer
            self.state, metrics = self.learner.train_step(self.state, batch, self.next_key())
        self.updates += 1
        return metrics

    def pretrain_model(self) -> None:
        """``model_pretrain_steps`` (agent config) latent-model-only updates on the data stored so far (the
        random phase), before the first SAC update: SLAC's ``initial_learning_steps`` (the paper's
        code sets 0). Progress is printed; the last step's metrics go to ``pretrain/*`` at the
        current environment step (so a resume drops them with the other lines after its
        checkpoint)."""
        total = self.schedule.pretrain_steps
        if self.pretrain_updates >= total:
            return
        if "model_train_step" not in self.algo.CAPABILITIES:
            raise ValueError(f"{self.config.agent}.model_pretrain_steps={total} needs an agent "
                             f"with a latent model; '{self.config.agent}' has none")
        batch_size = self.agent_config.batch_size
        log_every = max(1, total // 20)
        while self.pretrain_updates < total:
            with self.timings("sample"):
                batch = self.replay.sample(batch_size)
            with self.timings("pretrain"), self._transfer_guard():
                train_key = self.next_key()
                self.state, metrics = self.algo.model_train_step(self.state, jax.device_put(
                    {k: v for k, v in batch.items() if k not in SIDE_FIELDS}), train_key)
            self.pretrain_updates += 1
            metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
            bad = sorted(k for k, v in metrics.items() if not np.isfinite(v))
            if bad:             # the state is not used to act nor saved
                raise FloatingPointError(
                    f"training diverged at step {self.step} (pre-training step "
                    f"{self.pretrain_updates}): non-finite {', '.join(bad)}; this state was not "
                    f"used or saved")
            if self.pretrain_updates % log_every == 0 or self.pretrain_updates == total:
                if self.pretrain_updates == total:
                    self._log(self.step, {**metrics, "updates": float(total)}, prefix="pretrain/")
                print(f"model pre-training {self.pretrain_updates}/{total}: "
                      f"elbo={metrics['model/elbo']:.1f}", flush=True)

    def _train(self) -> None:
        """A train step whose metrics and state finiteness are checked before the state is used:
        before the collector acts with it (every `sync_every` train steps), before an evaluation
        or checkpoint, else after the next step is dispatched (overlapping the fetch with it)."""
        metrics = self.train_iteration()
        with self.timings("train"), self._transfer_guard():
            finite = _finite_parts(self.state)
        previous, self._pending = self._pending, (self.step, metrics, finite)
        if previous is not None:
            self._check_pending(previous)
        if self.updates % self.collector.sync_every == 0:
            self._check_pending()
            self.collector.push_policy()

    def _check_pending(self, pending=None) -> None:
        """Fetches, checks and logs a train step's metrics (default: the latest unchecked one)."""
        if pending is None:
            pending, self._pending = self._pending, None
            if pending is None:
                return
        step, metrics, finite = pending
        with self.timings("train"):              # waits for that step's computation
            metrics, finite = jax.device_get((metrics, finite))
        with self.timings("log"):
            self._check_and_log(step, metrics, finite)

    def evaluate(self) -> dict[str, float]:
        """Evaluation episodes (no action repeat) with the figures written under eval/<step>/."""
        summary = self.evaluator(self.state, self.step)
        self._log(self.step, summary, prefix="eval/")
        self.latest["eval_return"] = summary["return"]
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
        schedule = self.schedule
        final = self.run_dir / "final_eval.json"
        if self.step >= schedule.total_steps and final.exists():
            print(f"{self.run_dir} already finished at step {self.step} (train.total_steps="
                  f"{schedule.total_steps}); extend it with --config.train.total_steps=N", flush=True)
            return json.loads(final.read_text())
        if self.config_changes:
            save_config(self.config, self.run_dir)
            print("resume with " + ", ".join(f"{k}: {a!r} -> {b!r}"
                                             for k, (a, b) in self.config_changes.items()), flush=True)
            self.config_changes = {}
        progress = Progress(schedule.total_steps, initial=self.step)
        self._rate_start = (time.perf_counter(), self.step)
        summary = self.evaluator.written(self.step)                # before a resume
        with stop_requests(self._request_stop):
            try:
                self.collector.start()
                while self.step < schedule.total_steps:
                    self._check_stop()
                    episode = self.collect_step()
                    with self.timings("log"):
                        if episode is not None:
                            self._log(self.step, episode, prefix="train_episode/")
                            self.latest["train_return"] = round(episode["return"], 2)
                    if schedule.trains(self.step) and self.replay.can_sample():
                        self.pretrain_model()
                        for _ in range(schedule.updates_per_step):
                            self._train()
                    if schedule.evaluates(self.step):
                        self._check_pending()
                        with self.timings("evaluate"):
                            summary = self.evaluate()
                    if schedule.checkpoints(self.step):
                        self._check_pending()
                        self.save()
                    with self.timings("log"):
                        progress.update(1, **self.latest)
                self._check_pending()
                if not summary or not schedule.evaluates(self.step):
                    with self.timings("evaluate"):
                        summary = self.evaluate()
                self.save()
            except _StopRequested:
                self.collector.close()
                self._check_pending()
                self.save()
                name = signal.Signals(self.stop_signal).name
                message = (f"{name} at step {self.step}: checkpoint written; continue with "
                           f"python -m experiments.run --resume {self.run_dir}")
                print("\n" + message, flush=True)
                raise Interrupted(self.stop_signal, message) from None
            finally:
                self.collector.close()
                progress.close()
                self._close_logger()
        write_atomic(final, json.dumps(summary, indent=2))
        return summary

    def _check_stop(self) -> None:
        if self.stop_signal is not None:
            raise _StopRequested

    def _request_stop(self, signum: int) -> None:
        """A stop signal while the loop runs: honoured by `_check_stop` at the next safe point."""
        self.stop_signal = signum
        print(f"\n{signal.Signals(signum).name}: stopping at the next safe point to write a "
              f"checkpoint (send it again to exit at once, losing the steps since step "
              f"{self.checkpointer.latest_step() or 0})", file=sys.stderr, flush=True)

    def _log(self, step: int, metrics: dict, prefix: str) -> None:
        if self.logger is None:       # a resumed run first drops lines written after its checkpoint
            self.logger = MetricsLogger(self.run_dir, resume_step=self.resumed_step)
            self.resumed_step = None
        self.logger.write(step, metrics, prefix=prefix)

    def _close_logger(self) -> None:
        if self.logger is not None:
            self.logger.close()
            self.logger = None

    def close(self) -> None:
        """Releases the checkpoint manager (and its threads); the trainer saves no more."""
        self.checkpointer.close()

    def _transfer_guard(self):
        """``jax.transfer_guard`` at ``train.transfer_guard`` for acting and training: with
        "disallow", any host<->device copy besides the explicit batch, policy inputs and action is
        an error."""
        return jax.transfer_guard(self.transfer_guard)

    def _check_and_log(self, step: int, metrics: dict, finite_state: dict | None = None) -> None:
        """Stops on a non-finite metric or state part; writes one line every `train.log_every` steps."""
        metrics = {k: float(v) for k, v in metrics.items()}
        bad = sorted(k for k, v in metrics.items() if not np.isfinite(v))
        bad += [f"state{name}" for name, ok in sorted((finite_state or {}).items()) if not ok]
        if bad:
            latest = self.checkpointer.latest_step()
            raise FloatingPointError(
                f"training diverged at step {step} (train step {self.updates}): non-finite "
                f"{', '.join(bad)}; this state was not used or saved"
                + (f", the latest checkpoint (step {latest}) is finite" if latest is not None else ""))
        if self.schedule.logs(step):
            start_time, start_step = self._rate_start
            elapsed = time.perf_counter() - start_time
            metrics["steps_per_second"] = (step - start_step) / max(elapsed, 1e-9)
            metrics["updates"] = float(self.updates)                   # gradient steps done
            metrics["pretrain_updates"] = float(self.pretrain_updates)  # model-only ones
            metrics.update(self.collector.metrics())                    # e.g. actor restarts
            self._log(step, metrics, prefix="train/")
