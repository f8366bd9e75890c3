"""The host training loop: collect with the filtered latent policy, train, evaluate, checkpoint, log.

The replay lives on the host; the agent's `train_step` is the one jitted function (optionally
compiled over a device mesh, `train.sharding`). Episodes are stepped by `acting.EpisodeStepper`,
the one episode loop of training, actors and evaluation. Collection follows `train.actors.backend`:
  inline   the loop steps its own environment between train steps. Every piece of state it owns
           (agent state, filter state, keys, replay, the environment's episode as plain data: its
           reset seed and generator state and the actions since, replayed on restore; numpy
           generators, counters) goes into each checkpoint, so an interrupted run resumed with
           `resume=True` continues exactly where it stopped. Nothing read back is unpickled.
  thread / process / ray
           `actors.py`: N actors step their own environments concurrently with training and
           stream steps into one replay shard each; the loop counts the environment steps it
           receives and trains once every `train_every` of them (the same train ratio as inline),
           pushing a policy copy to the actors every `param_sync_every` train steps. Resume
           restores agent, replay and counters; actors restart with new episodes (not exact).
Each stored step records `policy_version`: the number of train steps done by the acting policy.

Stopping: SIGINT and SIGTERM request a stop that `run` honours at its next safe point (between
loop iterations, never while a donated train step is in flight): it checkpoints, prints the resume
command and raises `Interrupted` (exit code 128 + signal). A second signal exits at once.
Every train step's metrics and the new state are checked for non-finite values before that state
acts, is pushed to actors, evaluated or checkpointed; a diverged state is never saved.
Resuming honours the config fields in `resume.RESUMABLE` (e.g. a larger `train.total_steps`
extends a run) and refuses any other change by name.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jax_interp_drive import acting, actors, algorithms, envs, evaluation, sharding
from jax_interp_drive.checkpoint import CheckpointError, Checkpointer
from jax_interp_drive.config import CONFIG_FILE, load_config, merge_config, save_config, write_atomic
from jax_interp_drive.experiment import validate_config
from jax_interp_drive.logger import MetricsLogger, Progress, make_run_dir
from jax_interp_drive.replay import SIDE_FIELDS, ActorReplay, SequenceReplay
from jax_interp_drive.resume import check_changes, has_checkpoint

WAIT_S = 0.2                  # actor mode: longest wait for a message between fault checks


class Interrupted(KeyboardInterrupt):
    """`Trainer.run` stopped on a signal after writing a checkpoint; `exit_code` = 128 + signal."""

    def __init__(self, signum: int, message: str):
        super().__init__(message)
        self.signum, self.exit_code = signum, 128 + signum


class _StopRequested(Exception):
    """Raised at a safe point of the loop once a stop signal arrived."""


class StopSignals:
    """SIGINT and SIGTERM of a training process, from start-up to exit (main thread only).

    While a loop accepts stop requests (``on_request`` given), the first signal sets ``requested``
    and calls ``on_request(signum)`` (the loop honours it at its next safe point) and a second one
    exits at once; otherwise (start-up, restore) the first one exits at once. Exiting at once
    prints one line naming the signal and ends the process with 128 + signal, even while the main
    thread is inside a compilation: a thread counts the deliveries from ``signal.set_wakeup_fd``'s
    pipe, because Python runs a handler once for all the deliveries of one native call. The run's
    config, summaries and checkpoints are written by renaming, so none is left half-written.
    """

    SIGNALS = (signal.SIGINT, signal.SIGTERM)

    def __init__(self, on_request=None, stage: str = "during start-up, before the first step"):
        self.on_request, self.stage = on_request, stage    # on_request(signum): a loop accepts
        self.requested: int | None = None
        self._deliveries = 0

    def __enter__(self) -> StopSignals:
        read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)        # set_wakeup_fd's requirement
        self._previous = {signum: signal.signal(signum, self._handle) for signum in self.SIGNALS}
        self._previous_fd = signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        threading.Thread(target=self._count, args=(read_fd,), daemon=True, name="stop-signals").start()
        return self

    def __exit__(self, *exc_info) -> None:
        signal.set_wakeup_fd(self._previous_fd)
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        os.close(self._write_fd)                      # the counting thread reads EOF and ends

    def _handle(self, signum, frame) -> None:
        """The Python-level handler (main thread, between bytecodes): a stop request."""
        if self.on_request is not None and self.requested is None:
            self.requested = signum
            self.on_request(signum)

    def _count(self, read_fd: int) -> None:
        """Every delivery, as the C-level handler writes it to the wakeup pipe."""
        with os.fdopen(read_fd, "rb", buffering=0) as pipe:
            while data := pipe.read(64):
                for signum in data:
                    if signum not in self.SIGNALS:
                        continue
                    self._deliveries += 1
                    if self.on_request is None or self._deliveries > 1:
                        name, code = signal.Signals(signum).name, 128 + signum
                        line = f"\n{name} {self.stage}: exiting at once with {code}\n"
                        os.write(sys.stderr.fileno(), line.encode())    # takes no lock
                        os._exit(code)


def curriculum_vehicles(config: ml_collections.ConfigDict, step: int) -> int:
    """The traffic density a training episode starting at environment step `step` gets:
    env.num_vehicles rising linearly to train.curriculum_vehicles over train.curriculum_steps
    (rounded; env.num_vehicles throughout where curriculum_vehicles is 0)."""
    start, final = config.env.num_vehicles, config.train.get("curriculum_vehicles", 0)
    if not final:
        return start
    steps = config.train.get("curriculum_steps", 0)
    return final if step >= steps else int(round(start + (final - start) * step / steps))


@jax.jit
def _finite_parts(state) -> dict[str, jax.Array]:
    """One bool per top-level field of `state` (e.g. '.actor_params'): all its float leaves finite."""
    parts: dict[str, list] = defaultdict(list)
    for path, leaf in jax.tree_util.tree_flatten_with_path(state)[0]:
        if jnp.issubdtype(leaf.dtype, jnp.inexact):
            parts[jax.tree_util.keystr(path[:1])].append(jnp.all(jnp.isfinite(leaf)))
    return {name: jnp.all(jnp.stack(flags)) for name, flags in parts.items()}


class Trainer:
    """Owns one run: its environment, agent state, replay, logger and checkpoints."""

    def __init__(self, config: ml_collections.ConfigDict, run_dir: Path | None = None,
                 resume: bool = False):
        validate_config(config)               # before any directory or expensive object exists
        if run_dir is not None and not resume and has_checkpoint(run_dir):
            raise ValueError(f"{run_dir} already holds a run with checkpoints: continue it with "
                             f"--resume {run_dir}, or pick another --run_dir")
        self.algo = algorithms.get(config.agent)
        self.agent_config = config[config.agent]
        self.config = config
        self.actors_config = merge_config(actors.default_config(), config.train.get("actors"),
                                          "train.actors")
        self.inline = self.actors_config.backend == "inline"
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
        self.eval_env = envs.make_env(config.env, action_repeat=config.eval.action_repeat)
        spaces = self.eval_env.observation_space.spaces
        spec = {name: space.shape for name, space in spaces.items()}
        dtypes = {name: space.dtype for name, space in spaces.items() if space.dtype != np.uint8}
        # What the agent observes, in every checkpoint: a policy loads without an environment.
        self.checkpoint_info = {"agent": config.agent, "action_dim": int(self.eval_env.action_space.shape[0]),
                                "observation_spec": {name: [list(space.shape), space.dtype.name]
                                                     for name, space in spaces.items()}}
        self.action_dim = int(self.eval_env.action_space.shape[0])

        root = jax.random.key(config.seed)
        init_key, self.key = jax.random.split(root)
        # One jitted program instead of ~180 small eager ones: 17.6 -> 10.1 s at the CPU preset,
        # bit-identical parameters.
        init = jax.jit(lambda key: self.algo.init(key, self.agent_config, spec, self.action_dim))
        self.state = self.learner.place_state(init(init_key))
        replay_rng = np.random.default_rng([config.seed, 1])
        self.stepper: acting.EpisodeStepper | None = None      # inline: the loop's own episodes
        if self.inline:
            self.replay = SequenceReplay(config.replay.capacity, self.agent_config.seq_len, spec,
                                         self.action_dim, seed=replay_rng,
                                         side_fields={"policy_version": np.int32},
                                         observation_dtypes=dtypes)
            env = envs.EpisodeRecord(envs.make_env(config.env, action_repeat=config.train.action_repeat))
            self.stepper = acting.EpisodeStepper(
                self.algo, env, self.algo.initial_filter_state(self.state),
                rng=np.random.default_rng([config.seed, 2]),              # random-phase actions
                train_stream=(config.seed,), transfer_guard=self.transfer_guard)   # train split
        else:                        # actors own their environments, one replay shard each
            self.replay = ActorReplay(self.actors_config.num_actors, config.replay.capacity,
                                      self.agent_config.seq_len, spec, self.action_dim,
                                      seed=replay_rng, observation_dtypes=dtypes)
        self.step = 0                                           # environment steps stored
        self.updates = 0                                        # train steps done
        self.pretrain_updates = 0                               # model-only steps done
        self.episodes = 0
        self.latest = {}                                        # latest returns for the progress bar
        self.timings: dict[str, float] = defaultdict(float)     # seconds per loop phase
        self.pool: actors.ActorPool | None = None               # actor mode, while run() runs
        self.actor_events: list[str] = []                       # actor deaths and hangs seen
        self.actor_stats: dict = {}            # the closed pool's stats, replay verified (actors.json)
        self.policy_lag = 0                                     # updates - version of the last step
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
                    "latest": self.latest, "backend": self.actors_config.backend}
        host = {"replay": self.replay.state_dict(),
                "key": np.asarray(jax.device_get(jax.random.key_data(self.key))),
                "counters": json.dumps(counters),
                "config": self.config.to_json_best_effort(sort_keys=True)}
        if self.inline:
            host["stepper"] = self.stepper.state_dict()
        return host

    def save(self) -> None:
        """Checkpoints everything the loop owns at the current step (once per step)."""
        if self.checkpointer.latest_step() == self.step:
            return
        with self._timed("checkpoint"):
            self.checkpointer.save(self.step, self.state, self._host_state(), self.checkpoint_info)

    def _restore(self) -> None:
        step, agent_state, host = self.checkpointer.restore(self.state)
        changes = check_changes(str(host["config"]), self.config, self.run_dir)
        if self.config.train.total_steps < step:
            raise ValueError(f"train.total_steps={self.config.train.total_steps} is below the "
                             f"checkpoint's step {step} in {self.run_dir}")
        self.config_changes = changes                # written to config.json once run() resumes
        counters = json.loads(str(host["counters"]))
        if counters["backend"] != self.actors_config.backend and "inline" in (
                counters["backend"], self.actors_config.backend):
            raise ValueError(f"checkpoint in {self.run_dir} was written with train.actors.backend="
                             f"'{counters['backend']}'; inline and actor runs store different "
                             f"replays: resume with that backend")
        self.state = self.learner.place_state(agent_state)
        self.key = jax.random.wrap_key_data(jax.device_put(host["key"]))
        self.replay.load_state_dict(host["replay"])
        self.step, self.episodes = counters["step"], counters["episodes"]
        self.updates = counters["updates"]
        self.pretrain_updates = counters["pretrain_updates"]
        self.latest = counters["latest"]
        if self.inline:          # the episode under way: replayed from plain data, then checked
            try:
                episode_steps = json.loads(str(host["stepper"]["counters"]))["episode_length"]
                self._set_density(self.step - episode_steps)      # as when its episode began
                self.stepper.load_state_dict(host["stepper"])
            except (ValueError, KeyError, TypeError) as error:
                raise CheckpointError(f"checkpoint step {step} in {self.checkpointer.directory}: bad "
                                      f"environment state: {error}") from None
        assert step == self.step, (step, self.step)

    # ------------------------------------------------------------------------------ collection
    def collect_step(self) -> dict[str, float] | None:
        """One environment step (action_repeat ticks) of the inline stepper, its records stored;
        returns episode stats when one ends."""
        if not self.inline:
            raise RuntimeError(f"collect_step steps the inline environment; with train.actors."
                               f"backend='{self.actors_config.backend}' the actors collect")
        with self._transfer_guard():
            self.key, act_key = acting.split_key(self.key)
        if self.stepper.obs is None:                 # an episode begins: the curriculum's density
            self._set_density(self.step)
        step = self.stepper.step(self.state, act_key, explore=self.step < self.config.train.random_steps,
                                 side={"policy_version": self.updates})
        self.timings["env"] += step.seconds["reset"] + step.seconds["env"]
        self.timings["act"] += step.seconds["act"]
        with self._timed("replay_add"):
            for record in step.records:
                self.replay.add(record)
        self.step += 1
        if step.episode is not None:
            self.episodes += 1
        return step.episode

    def _set_density(self, step: int) -> None:
        """The inline environment's NPC count for an episode beginning at `step` (next reset)."""
        self.stepper.env.unwrapped.traffic.num_vehicles = curriculum_vehicles(self.config, step)

    def _receive_step(self) -> dict[str, float] | None:
        """Actor mode: stores actor messages until one environment step arrived (restarting dead
        or hung actors meanwhile); returns episode stats when that step ended an episode."""
        while True:
            self._check_stop()                   # a safe point: nothing in flight while waiting
            with self._timed("wait"):
                message = self.pool.get(timeout=WAIT_S)
                self.actor_events += self.pool.check()
            if message is None:
                continue
            index, record, episode, actor_timings = message
            for phase, seconds in actor_timings.items():
                self.timings[f"actor_{phase}"] += seconds
            with self._timed("replay_add"):
                self.replay.add(index, record)
            self.policy_lag = self.updates - int(record["policy_version"])
            if not record["is_first"]:
                self.step += 1
                if episode is not None:
                    self.episodes += 1
                return episode

    def _sync_policy(self) -> None:
        """Pushes a host copy of the current policy to the actors (before the next donation)."""
        with self._timed("sync"):
            self.pool.push_policy(actors.policy_snapshot(self.state), self.updates)

    # ------------------------------------------------------------------------------- training
    def train_iteration(self):
        """One jitted train step on a fresh replay batch; returns the (device) metrics. The new
        state is unchecked: `run` checks it (`_check_pending`) before using it."""
        with self._timed("sample"):
            batch = self.replay.sample(self.learner.local_batch_size(self.agent_config.batch_size))
            for name in SIDE_FIELDS:                     # bookkeeping, not a training input
                batch.pop(name, None)
        with self._timed("train"), self._transfer_guard():   # the batch is the one transfer
            self.key, train_key = acting.split_key(self.key)
            self.state, metrics = self.learner.train_step(self.state, batch, train_key)
            if self.inline:            # the next act waits for it anyway: time it as training
                jax.block_until_ready(self.state)
        self.updates += 1
        return metrics

    def pretrain_model(self) -> None:
        """``model_pretrain_steps`` (agent config) latent-model-only updates on the data stored so far (the
        random phase), before the first SAC update: SLAC's ``initial_learning_steps`` (the paper's
        code sets 0). Progress is printed; the last step's metrics go to ``pretrain/*`` at the
        current environment step (so a resume drops them with the other lines after its
        checkpoint)."""
        total = int(self.agent_config.get("model_pretrain_steps", 0))
        if self.pretrain_updates >= total:
            return
        if "model_train_step" not in self.algo.CAPABILITIES:
            raise ValueError(f"{self.config.agent}.model_pretrain_steps={total} needs an agent "
                             f"with a latent model; '{self.config.agent}' has none")
        batch_size = self.agent_config.batch_size
        log_every = max(1, total // 20)
        while self.pretrain_updates < total:
            with self._timed("sample"):
                batch = self.replay.sample(batch_size)
            with self._timed("pretrain"), self._transfer_guard():
                self.key, train_key = acting.split_key(self.key)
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
        at once inline (it acts next), else before the next policy push, evaluation or checkpoint
        (or after the next step is dispatched, overlapping the fetch with it)."""
        metrics = self.train_iteration()
        with self._timed("train"), self._transfer_guard():
            finite = _finite_parts(self.state)
        previous, self._pending = self._pending, (self.step, metrics, finite)
        if previous is not None:
            self._check_pending(previous)
        if self.inline or self.updates % self.actors_config.param_sync_every == 0:
            self._check_pending()
        if self.pool is not None and self.updates % self.actors_config.param_sync_every == 0:
            self._sync_policy()

    def _check_pending(self, pending=None) -> None:
        """Fetches, checks and logs a train step's metrics (default: the latest unchecked one)."""
        if pending is None:
            pending, self._pending = self._pending, None
            if pending is None:
                return
        step, metrics, finite = pending
        with self._timed("train"):              # waits for that step's computation
            metrics, finite = jax.device_get((metrics, finite))
        with self._timed("log"):
            self._check_and_log(step, metrics, finite)

    def evaluate(self) -> dict[str, float]:
        """Evaluation episodes (no action repeat) with the figures written under eval/<step>/."""
        cfg = self.config.eval
        # Keys of their own, so evaluating (or not) never changes the training stream.
        eval_key, figure_key = jax.random.split(
            jax.random.fold_in(jax.random.key(self.config.seed + 1), self.step))
        summary, episodes = evaluation.evaluate(
            self.algo, self.state, self.eval_env, eval_key, episodes=cfg.episodes, split=cfg.split,
            deterministic=cfg.deterministic, gamma=self.agent_config.gamma,
            record_episodes=cfg.record_episodes, keep_last=cfg.failure_frames)
        out = self.run_dir / "eval" / f"{self.step:08d}"
        evaluation.write_figures(out, self.algo, self.state, episodes, cfg, figure_key,
                                 step=self.step, dt=self.config.env.dt)
        write_atomic(out / "summary.json", json.dumps(summary, indent=2))
        write_atomic(out / "episodes.json", json.dumps(evaluation.episode_rows(episodes), indent=2))
        self._log(self.step, summary, prefix="eval/")
        self.latest["eval_return"] = summary["return"]
        return summary

    def run(self) -> dict[str, float]:
        """Trains until `train.total_steps`; checkpoints on the way and at the end.

        SIGINT / SIGTERM: checkpoint at the next safe point, print the resume command, raise
        `Interrupted`. A non-finite metric or state stops the run with FloatingPointError naming
        the step and the terms, before that state is used or saved, so the latest checkpoint
        stays finite. A resumed run that had already finished returns its final evaluation.
        In actor mode the actors are started here and stopped (every thread, process or Ray
        actor) before it returns or raises; steps they sent beyond `total_steps` are not stored.
        """
        cfg = self.config.train
        final = self.run_dir / "final_eval.json"
        if self.step >= cfg.total_steps and final.exists():
            print(f"{self.run_dir} already finished at step {self.step} (train.total_steps="
                  f"{cfg.total_steps}); extend it with --config.train.total_steps=N", flush=True)
            return json.loads(final.read_text())
        if self.config_changes:
            save_config(self.config, self.run_dir)
            print("resume with " + ", ".join(f"{k}: {a!r} -> {b!r}"
                                             for k, (a, b) in self.config_changes.items()), flush=True)
            self.config_changes = {}
        progress = Progress(cfg.total_steps, initial=self.step)
        self._rate_start = (time.perf_counter(), self.step)
        done = self.run_dir / "eval" / f"{self.step:08d}" / "summary.json"   # before a resume
        summary = json.loads(done.read_text()) if self.step and done.exists() else {}
        with self._stop_requests():
            try:
                if not self.inline:
                    self.pool = actors.make_pool(self.config, self.actors_config,
                                                 actors.policy_snapshot(self.state), self.updates,
                                                 self.step)
                    self.pool.start()
                while self.step < cfg.total_steps:
                    self._check_stop()
                    episode = self.collect_step() if self.inline else self._receive_step()
                    with self._timed("log"):
                        if episode is not None:
                            self._log(self.step, episode, prefix="train_episode/")
                            self.latest["train_return"] = round(episode["return"], 2)
                    if (self.step >= cfg.learning_starts and self.step % cfg.train_every == 0
                            and self.replay.can_sample()):
                        self.pretrain_model()
                        for _ in range(cfg.updates_per_step):
                            self._train()
                    if self.step % self.config.eval.every == 0:
                        self._check_pending()
                        with self._timed("evaluate"):
                            summary = self.evaluate()
                    if self.step % cfg.checkpoint_every == 0:
                        self._check_pending()
                        self.save()
                    with self._timed("log"):
                        progress.update(1, **self.latest)
                self._check_pending()
                if not summary or self.step % self.config.eval.every != 0:
                    with self._timed("evaluate"):
                        summary = self.evaluate()
                self.save()
            except _StopRequested:
                self._close_pool()
                self._check_pending()
                self.save()
                name = signal.Signals(self.stop_signal).name
                message = (f"{name} at step {self.step}: checkpoint written; continue with "
                           f"python -m experiments.run --resume {self.run_dir}")
                print("\n" + message, flush=True)
                raise Interrupted(self.stop_signal, message) from None
            finally:
                self._close_pool()
                progress.close()
                self._close_logger()
        write_atomic(final, json.dumps(summary, indent=2))
        return summary

    def _check_stop(self) -> None:
        if self.stop_signal is not None:
            raise _StopRequested

    @contextlib.contextmanager
    def _stop_requests(self):
        """While the loop runs and writes its last checkpoint, SIGINT and SIGTERM request a stop
        (honoured by `_check_stop`); a second signal exits at once (128 + signal, no checkpoint:
        `StopSignals`). Main thread only."""
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def request(signum):
            self.stop_signal = signum
            print(f"\n{signal.Signals(signum).name}: stopping at the next safe point to write a "
                  f"checkpoint (send it again to exit at once, losing the steps since step "
                  f"{self.checkpointer.latest_step() or 0})", file=sys.stderr, flush=True)

        with StopSignals(request, stage="again"):
            yield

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

    def _close_pool(self) -> None:
        if self.pool is not None:
            self.pool.close()
            stats = self.pool.stats()
            self.actor_stats = {**stats, "replay": actors.verify_replay(stats, self.replay)}
            (self.run_dir / "actors.json").write_text(json.dumps(self.actor_stats, indent=1))
            self.pool = None

    def _transfer_guard(self):
        """``jax.transfer_guard`` at ``train.transfer_guard`` for acting and training: with
        "disallow", any host<->device copy besides the explicit batch, policy inputs and action is
        an error."""
        return jax.transfer_guard(self.transfer_guard)

    @contextlib.contextmanager
    def _timed(self, phase: str):
        """Adds the block's wall seconds to `timings[phase]`."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self.timings[phase] += time.perf_counter() - start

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
        if step % self.config.train.log_every < self.config.train.train_every:
            start_time, start_step = self._rate_start
            elapsed = time.perf_counter() - start_time
            metrics["steps_per_second"] = (step - start_step) / max(elapsed, 1e-9)
            metrics["updates"] = float(self.updates)                   # gradient steps done
            metrics["pretrain_updates"] = float(self.pretrain_updates)  # model-only ones
            if self.pool is not None:
                metrics["actor_restarts"] = float(self.pool.restarts)
                metrics["actor_policy_lag"] = float(self.policy_lag)   # train steps behind
            self._log(step, metrics, prefix="train/")
