"""The host training loop: collect with the filtered latent policy, train, evaluate, checkpoint, log.

The replay lives on the host; `agent.train_step` is the one jitted function (optionally compiled
over a device mesh, `train.sharding`). Collection follows `train.actors.backend`:
  inline   the loop steps its own environment between train steps. Every piece of state it owns
           (agent state, filter state, keys, replay, the pickled environment mid-episode, numpy
           generators, counters) goes into each checkpoint, so an interrupted run resumed with
           `resume=True` continues exactly where it stopped.
  thread / process / ray
           `actors.py`: N actors step their own environments concurrently with training and
           stream steps into one replay shard each; the loop counts the environment steps it
           receives and trains once every `train_every` of them (the same train ratio as inline),
           pushing a policy copy to the actors every `param_sync_every` train steps. Resume
           restores agent, replay and counters; actors restart with new episodes (not exact).
Each stored step records `policy_version`: the number of train steps done by the acting policy.
"""

from __future__ import annotations

import contextlib
import json
import pickle
import time
from collections import defaultdict
from pathlib import Path

import jax
import ml_collections
import numpy as np

from jax_interp_drive import actors, agent, baselines, envs, evaluation, sac_state, sharding
from jax_interp_drive.checkpoint import Checkpointer
from jax_interp_drive.config import merge_config
from jax_interp_drive.logger import MetricsLogger, Progress, make_run_dir
from jax_interp_drive.replay import SequenceReplay

CONFIG_FILE = "config.json"
WAIT_S = 0.2                  # actor mode: longest wait for a message between fault checks
TRANSFER_GUARD_LEVELS = ("allow", "log", "disallow", "log_explicit", "disallow_explicit")


def algorithm(name: str):
    """The module implementing agent `name` with the agent API (default_config, init, train_step,
    initial_filter_state, act; decode and predict where it has a latent model). Each agent's
    hyperparameters live in the config group of the same name."""
    if name == "latent_sac":
        return agent
    if name == "sac_state":
        return sac_state
    if name not in baselines.ALGORITHMS:
        raise ValueError(f"unknown agent '{name}' (known: latent_sac, sac_state, "
                         f"{', '.join(baselines.ALGORITHMS)})")
    return baselines.ALGORITHMS[name]


def save_config(config: ml_collections.ConfigDict, run_dir: Path) -> None:
    """Writes the resolved config as JSON (and YAML-like text for people) into the run directory."""
    (run_dir / CONFIG_FILE).write_text(config.to_json_best_effort(indent=2, sort_keys=True))


def load_config(run_dir: Path) -> ml_collections.ConfigDict:
    """Reads the resolved config saved with a run."""
    path = Path(run_dir) / CONFIG_FILE
    if not path.exists():
        raise FileNotFoundError(f"{path} not found: is {run_dir} a run directory?")
    return ml_collections.ConfigDict(_lists_to_tuples(json.loads(path.read_text())))


def _lists_to_tuples(value):
    """JSON has no tuples; the configs hold sequences as tuples (hashable, for jit)."""
    if isinstance(value, dict):
        return {k: _lists_to_tuples(v) for k, v in value.items()}
    if isinstance(value, list):
        return tuple(_lists_to_tuples(v) for v in value)
    return value


class Trainer:
    """Owns one run: its environment, agent state, replay, logger and checkpoints."""

    def __init__(self, config: ml_collections.ConfigDict, run_dir: Path | None = None,
                 resume: bool = False):
        self.algo = algorithm(config.agent)
        if config.agent not in config:
            raise ValueError(f"config has no group '{config.agent}' for agent '{config.agent}'")
        self.agent_config = config[config.agent]
        self.config = config
        self.actors_config = merge_config(actors.default_config(), config.train.get("actors"),
                                          "train.actors")
        actors.validate_config(self.actors_config)
        self.inline = self.actors_config.backend == "inline"
        self.inputs = tuple(self.agent_config.inputs)     # the observations the policy reads
        if "state" in self.inputs:      # an oracle (sac_state): the env adds its privileged vector
            config.env.observe_state = True
        self.transfer_guard = config.train.get("transfer_guard", "disallow")  # absent in old runs
        if self.transfer_guard not in TRANSFER_GUARD_LEVELS:
            raise ValueError(f"train.transfer_guard must be one of {TRANSFER_GUARD_LEVELS}, "
                             f"got '{self.transfer_guard}'")
        # First, before any computation: it may join a multi-host job (jax.distributed).
        self.learner = sharding.make_learner(self.algo.train_step, config.train.get("sharding"))
        self.run_dir = Path(run_dir) if run_dir else make_run_dir(config.train.log_dir,
                                                                  config.train.name)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if not resume:
            save_config(config, self.run_dir)
        # Actors own their environments; inline, the loop steps its own.
        self.env = (envs.make_env(config.env, action_repeat=config.train.action_repeat)
                    if self.inline else None)
        self.eval_env = envs.make_env(config.env, action_repeat=config.eval.action_repeat)
        spaces = self.eval_env.observation_space.spaces
        spec = {name: space.shape for name, space in spaces.items()}
        dtypes = {name: space.dtype for name, space in spaces.items() if space.dtype != np.uint8}
        self.action_dim = int(self.eval_env.action_space.shape[0])

        root = jax.random.key(config.seed)
        init_key, self.key = jax.random.split(root)
        self.state = self.learner.place_state(
            self.algo.init(init_key, self.agent_config, spec, self.action_dim))
        self.filter_state = self.algo.initial_filter_state(self.state)
        replay_rng = np.random.default_rng([config.seed, 1])
        if self.inline:
            self.replay = SequenceReplay(config.replay.capacity, self.agent_config.seq_len, spec,
                                         self.action_dim, seed=replay_rng,
                                         side_fields={"policy_version": np.int32},
                                         observation_dtypes=dtypes)
        else:
            self.replay = actors.ActorReplay(self.actors_config.num_actors, config.replay.capacity,
                                             self.agent_config.seq_len, spec, self.action_dim,
                                             seed=replay_rng, observation_dtypes=dtypes)
        self.rng = np.random.default_rng([config.seed, 2])   # random-phase actions
        self.step = 0                                           # environment steps stored
        self.updates = 0                                        # train steps done
        self.pretrain_updates = 0                               # model-only steps done
        self.episodes = 0
        self.obs: dict[str, np.ndarray] | None = None          # None: the next step resets
        self.prev_action = np.zeros(self.action_dim, np.float32)
        self.is_first = True
        self.episode_return = 0.0
        self.episode_length = 0
        self.latest = {}                                        # latest returns for the progress bar
        self.timings: dict[str, float] = defaultdict(float)     # seconds per loop phase
        self.pool: actors.ActorPool | None = None               # actor mode, while run() runs
        self.actor_events: list[str] = []                       # actor deaths and hangs seen
        self.policy_lag = 0                                     # updates - version of the last step

        self.checkpointer = Checkpointer(self.run_dir / "checkpoints")
        if resume:
            self._restore()
        self.logger = MetricsLogger(self.run_dir)

    # ----------------------------------------------------------------------------------- state
    def _checkpoint_trees(self):
        return {"agent": self.state, "filter": self.filter_state,
                "key": jax.random.key_data(self.key)}

    def _host_state(self) -> dict:
        counters = {"step": self.step, "updates": self.updates, "episodes": self.episodes,
                    "pretrain_updates": self.pretrain_updates,
                    "is_first": self.is_first, "episode_return": self.episode_return,
                    "episode_length": self.episode_length, "rng": self.rng.bit_generator.state,
                    "latest": self.latest, "backend": self.actors_config.backend}
        host = {"replay": self.replay.state_dict(),
                "prev_action": self.prev_action,
                "counters": json.dumps(counters),
                "config": self.config.to_json_best_effort(sort_keys=True)}
        if self.inline:
            host["env"] = np.frombuffer(pickle.dumps(self.env), np.uint8)
        if self.obs is not None:
            host["obs"] = dict(self.obs)
        return host

    def save(self) -> None:
        """Checkpoints everything the loop owns at the current step (once per step)."""
        if self.checkpointer.latest_step() == self.step:
            return
        with self._timed("checkpoint"):
            self.checkpointer.save(self.step, self._checkpoint_trees(), self._host_state())

    def _restore(self) -> None:
        step, trees, host = self.checkpointer.restore(self._checkpoint_trees())
        saved = ml_collections.ConfigDict(_lists_to_tuples(json.loads(str(host["config"]))))
        name = self.config.agent
        if saved.agent != name or saved[name].to_dict() != self.agent_config.to_dict():
            raise ValueError(f"checkpoint in {self.run_dir} was written for another agent config "
                             f"({saved.agent}); resume with the run's own config "
                             f"({self.run_dir / CONFIG_FILE})")
        counters = json.loads(str(host["counters"]))
        if counters["backend"] != self.actors_config.backend and "inline" in (
                counters["backend"], self.actors_config.backend):
            raise ValueError(f"checkpoint in {self.run_dir} was written with train.actors.backend="
                             f"'{counters['backend']}'; inline and actor runs store different "
                             f"replays: resume with that backend")
        self.state = self.learner.place_state(trees["agent"])
        self.filter_state = trees["filter"]
        self.key = jax.random.wrap_key_data(trees["key"])
        self.replay.load_state_dict(host["replay"])
        if self.inline:
            self.env = pickle.loads(np.asarray(host["env"]).tobytes())
        self.prev_action = np.asarray(host["prev_action"], np.float32)
        self.step, self.episodes = counters["step"], counters["episodes"]
        self.updates = counters["updates"]
        self.pretrain_updates = counters.get("pretrain_updates", 0)   # absent in older runs
        self.is_first = counters["is_first"]
        self.episode_return = counters["episode_return"]
        self.episode_length = counters["episode_length"]
        self.rng.bit_generator.state = counters["rng"]
        self.latest = counters["latest"]
        self.obs = {k: np.asarray(v) for k, v in host["obs"].items()} if "obs" in host else None
        assert step == self.step, (step, self.step)

    # ------------------------------------------------------------------------------ collection
    def _reset_episode(self) -> None:
        seed = self.config.seed * 1_000_003 + self.episodes if self.episodes == 0 else None
        self.obs, _ = self.env.reset(seed=seed)
        self.prev_action = np.zeros(self.action_dim, np.float32)
        self.is_first = True
        self.episode_return, self.episode_length = 0.0, 0
        self.replay.add({**self.obs, "action": self.prev_action, "reward": np.float32(0.0),
                         "is_first": True, "is_terminal": False, "is_truncated": False,
                         "policy_version": self.updates})

    def collect_step(self) -> dict[str, float] | None:
        """One environment step (action_repeat ticks); returns episode stats when one ends."""
        if not self.inline:
            raise RuntimeError(f"collect_step steps the inline environment; with train.actors."
                               f"backend='{self.actors_config.backend}' the actors collect")
        if self.obs is None:
            with self._timed("env"):
                self._reset_episode()
        with self._timed("act"), self._transfer_guard():
            self.key, act_key = actors.split_key(self.key)
            action, self.filter_state = actors.policy_action(
                self.algo, self.state, self.filter_state, self.inputs, self.obs, self.prev_action,
                self.is_first, act_key)
            if self.step < self.config.train.random_steps:
                random_action = getattr(self.algo, "random_action", None)   # e.g. DQN's table rows
                action = (random_action(self.rng) if random_action else
                          self.rng.uniform(-1.0, 1.0, self.action_dim).astype(np.float32))
        with self._timed("env"):
            obs, reward, terminated, truncated, info = self.env.step(action)
        with self._timed("replay_add"):
            self.replay.add({**obs, "action": action, "reward": np.float32(reward),
                             "is_first": False, "is_terminal": bool(terminated),
                             "is_truncated": bool(truncated), "policy_version": self.updates})
        self.obs, self.prev_action, self.is_first = obs, action, False
        self.episode_return += float(reward)
        self.episode_length += 1
        self.step += 1
        if not (terminated or truncated):
            return None
        self.episodes += 1
        self.obs = None
        return actors.episode_summary(self.episode_return, self.episode_length, info)

    def _receive_step(self) -> dict[str, float] | None:
        """Actor mode: stores actor messages until one environment step arrived (restarting dead
        or hung actors meanwhile); returns episode stats when that step ended an episode."""
        while True:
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
        """One jitted train step on a fresh replay batch; returns the (device) metrics."""
        batch_size = self.agent_config.get("sac_batch", self.agent_config.get("batch_size"))
        with self._timed("sample"):
            batch = self.replay.sample(self.learner.local_batch_size(batch_size))
            for name in actors.SIDE_FIELDS:              # bookkeeping, not a training input
                batch.pop(name, None)
        with self._timed("train"), self._transfer_guard():   # the batch is the one transfer
            self.key, train_key = actors.split_key(self.key)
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
        model_train_step = getattr(self.algo, "model_train_step", None)
        if model_train_step is None:
            raise ValueError(f"{self.config.agent}.model_pretrain_steps={total} needs an agent "
                             f"with a latent model; '{self.config.agent}' has none")
        batch_size = self.agent_config.sac_batch
        log_every = max(1, total // 20)
        while self.pretrain_updates < total:
            with self._timed("sample"):
                batch = self.replay.sample(batch_size)
            with self._timed("pretrain"), self._transfer_guard():
                self.key, train_key = actors.split_key(self.key)
                self.state, metrics = model_train_step(self.state, jax.device_put(
                    {k: v for k, v in batch.items() if k not in actors.SIDE_FIELDS}), train_key)
            self.pretrain_updates += 1
            if self.pretrain_updates % log_every == 0 or self.pretrain_updates == total:
                metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
                if not metrics["loss/finite"]:
                    raise FloatingPointError(f"non-finite model loss at pre-training step "
                                             f"{self.pretrain_updates}: {metrics}")
                if self.pretrain_updates == total:
                    self.logger.write(self.step, {**metrics, "updates": float(total)}, prefix="pretrain/")
                print(f"model pre-training {self.pretrain_updates}/{total}: "
                      f"elbo={metrics['model/elbo']:.1f}", flush=True)

    def evaluate(self) -> dict[str, float]:
        """Evaluation episodes (no action repeat) with the figures written under eval/<step>/."""
        cfg = self.config.eval
        # Keys of their own, so evaluating (or not) never changes the training stream.
        eval_key, figure_key = jax.random.split(
            jax.random.fold_in(jax.random.key(self.config.seed + 1), self.step))
        summary, episodes = evaluation.evaluate(
            self.algo, self.state, self.eval_env, eval_key, episodes=cfg.episodes, seed=cfg.seed,
            deterministic=cfg.deterministic, gamma=self.agent_config.gamma,
            record_episodes=cfg.record_episodes, keep_last=cfg.failure_frames)
        out = self.run_dir / "eval" / f"{self.step:08d}"
        evaluation.write_figures(out, self.algo, self.state, episodes, cfg, figure_key)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        self.logger.write(self.step, summary, prefix="eval/")
        self.latest["eval_return"] = summary["return"]
        return summary

    def run(self) -> dict[str, float]:
        """Trains until `train.total_steps`; checkpoints on the way, at the end and on Ctrl-C.

        A non-finite loss stops the run with FloatingPointError and writes no checkpoint, so the
        last good one stays the latest. In actor mode the actors are started here and stopped
        (every thread, process or Ray actor) before it returns or raises; steps they sent beyond
        `total_steps` are not stored.
        """
        cfg = self.config.train
        progress = Progress(cfg.total_steps, initial=self.step)
        pending = None                       # the previous iteration's metrics (fetched late)
        start_time, start_step = time.perf_counter(), self.step
        summary = {}
        try:
            if not self.inline:
                self.pool = actors.make_pool(self.config, self.actors_config,
                                             actors.policy_snapshot(self.state), self.updates,
                                             self.step)
                self.pool.start()
            while self.step < cfg.total_steps:
                episode = self.collect_step() if self.inline else self._receive_step()
                with self._timed("log"):
                    if episode is not None:
                        self.logger.write(self.step, episode, prefix="train_episode/")
                        self.latest["train_return"] = round(episode["return"], 2)
                if (self.step >= cfg.learning_starts and self.step % cfg.train_every == 0
                        and self.replay.can_sample()):
                    self.pretrain_model()
                    metrics = self.train_iteration()
                    if self.pool is not None and self.updates % self.actors_config.param_sync_every == 0:
                        self._sync_policy()
                    if pending is not None:
                        with self._timed("train"):      # waits for that step's computation
                            pending = jax.device_get(pending)
                        with self._timed("log"):
                            self._check_and_log(pending, start_time, start_step)
                    pending = metrics
                if self.step % self.config.eval.every == 0:
                    with self._timed("evaluate"):
                        summary = self.evaluate()
                if self.step % cfg.checkpoint_every == 0:
                    self.save()
                with self._timed("log"):
                    progress.update(1, **self.latest)
            if pending is not None:
                self._check_and_log(jax.device_get(pending), start_time, start_step, force=True)
            if not summary or self.step % self.config.eval.every != 0:
                with self._timed("evaluate"):
                    summary = self.evaluate()
        except KeyboardInterrupt:
            self._close_pool()
            self.save()
            print(f"\ninterrupted at step {self.step}: checkpoint written; continue with "
                  f"python -m experiments.run --resume {self.run_dir}")
            raise
        finally:
            self._close_pool()
            progress.close()
            self.logger.close()
        self.save()
        (self.run_dir / "final_eval.json").write_text(json.dumps(summary, indent=2))
        return summary

    def _close_pool(self) -> None:
        if self.pool is not None:
            self.pool.close()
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

    def _check_and_log(self, metrics: dict, start_time: float, start_step: int,
                       force: bool = False) -> None:
        """Stops on a non-finite metric; writes one line every `train.log_every` steps."""
        metrics = {k: float(v) for k, v in metrics.items()}
        bad = sorted(k for k, v in metrics.items() if not np.isfinite(v))
        if bad:
            raise FloatingPointError(f"non-finite training metrics at step {self.step}: {bad}")
        if force or self.step % self.config.train.log_every < self.config.train.train_every:
            elapsed = time.perf_counter() - start_time
            metrics["steps_per_second"] = (self.step - start_step) / max(elapsed, 1e-9)
            metrics["updates"] = float(self.updates)                   # gradient steps done
            metrics["pretrain_updates"] = float(self.pretrain_updates)  # model-only ones
            if self.pool is not None:
                metrics["actor_restarts"] = float(self.pool.restarts)
                metrics["actor_policy_lag"] = float(self.policy_lag)   # train steps behind
            self.logger.write(self.step, metrics, prefix="train/")
