"""Where the training loop's replay records come from: the :class:`Collector` interface and its
backends, one per ``train.actors.backend`` (registered in :data:`COLLECTORS`).

  inline   :class:`InlineCollector`: the loop's own environment, stepped between train steps by
           one ``acting.EpisodeStepper`` with the loop's current state and key stream. Its
           episode goes into each checkpoint as plain data (its reset seed and generator state and
           the actions since, replayed on restore; the filter state; the random-phase generator),
           so a resumed run continues exactly where it stopped. Nothing read back is unpickled.
  thread / process / ray
           :class:`PoolCollector` over an actor pool (``actors.py``, ``actor_processes.py``): N
           actors step their own environments concurrently with training and stream steps into
           one replay shard each, acting with a policy copy pushed every ``param_sync_every`` train
           steps. Resume restores agent, replay and counters; actors restart with new episodes
           (not exact).
Each stored step records ``policy_version``: the number of train steps done by the acting policy.
"""

from __future__ import annotations

import abc
import json
from collections.abc import Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import jax
import ml_collections
import numpy as np

from jax_interp_drive import acting, actor_processes, actors, algorithms, envs
from jax_interp_drive.config import merge_config
from jax_interp_drive.networks import CONV_BACKENDS
from jax_interp_drive.replay import ActorReplay, SequenceReplay, collision_threshold
from jax_interp_drive.schedule import Schedule

if TYPE_CHECKING:
    from jax_interp_drive.logger import Timings

Message = tuple[dict, Any]     # (a stored replay record, the episode summary it ended or None)


def default_config() -> ml_collections.ConfigDict:
    """The ``train.actors`` group: inline collection (no actors) by default."""
    return ml_collections.ConfigDict({
        "backend": "inline",          # inline | thread | process | ray
        "num_actors": 1,
        "param_sync_every": 20,       # train steps between policy pushes to the actors
        "actor_timeout_s": 60.0,      # no step for this long: the actor is hung and restarted
        "startup_timeout_s": 600.0,   # allowance for an actor's first step (imports, compiling)
        "max_pending_steps": 16,      # received, not yet stored steps before back-pressure (bounds policy lag)
        "max_restarts": 100,          # per run; beyond it the run stops with RuntimeError
        "actor_platform": "cpu",      # JAX_PLATFORMS of process / Ray actors ("" inherits)
        "actor_xla_flags": "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1",
        # conv backend of process / Ray actors' act calls ("" inherits the agent's): one frame per
        # call, where XLA is faster than oneDNN and stays on one thread (oneDNN would use every core)
        "actor_conv_backend": "xla",
        "ray_address": "",            # "": start a local Ray instance; else e.g. "auto", "ray://h:10001"
        "ray_chunk_steps": 4,         # steps per Ray call
        "ray_actor_cpus": 1.0,
        # custom resource each Ray actor takes one unit of ("": none); where no live node offers
        # it, a lost actor restarts on any node and moves back when one does
        "ray_actor_resource": "",
    })


def validate_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming a bad ``train.actors`` field."""
    backends = tuple(COLLECTORS)
    if config.backend not in backends:
        raise ValueError(f"train.actors.backend must be one of {backends}, got '{config.backend}'")
    for name in ("num_actors", "param_sync_every", "max_pending_steps", "ray_chunk_steps"):
        if config[name] < 1:
            raise ValueError(f"train.actors.{name} must be >= 1, got {config[name]}")
    for name in ("actor_timeout_s", "startup_timeout_s"):
        if config[name] <= 0:
            raise ValueError(f"train.actors.{name} must be > 0, got {config[name]}")
    if config.actor_conv_backend and config.actor_conv_backend not in CONV_BACKENDS:
        raise ValueError(f"train.actors.actor_conv_backend must be '' or one of {CONV_BACKENDS}, "
                         f"got '{config.actor_conv_backend}'")


def curriculum_vehicles(config: ml_collections.ConfigDict, step: int) -> int:
    """The traffic density a training episode starting at environment step `step` gets:
    env.num_vehicles rising linearly to train.curriculum_vehicles over train.curriculum_steps
    (rounded; env.num_vehicles throughout where curriculum_vehicles is 0)."""
    start, final = config.env.num_vehicles, config.train.get("curriculum_vehicles", 0)
    if not final:
        return start
    steps = config.train.get("curriculum_steps", 0)
    return final if step >= steps else int(round(start + (final - start) * step / steps))


class Loop(Protocol):
    """What a collector reads of the training loop."""

    state: Any                 # the agent state that acts next
    updates: int               # its train steps: the policy version
    step: int                  # environment steps stored
    schedule: Schedule

    def next_key(self) -> jax.Array:
        """The key to use now, split off the run's key stream."""


class Collector(abc.ABC):
    """The loop's source of replay records, one interface for every backend.

    Args:
      config: the experiment config.
      loop: the training loop (:class:`Loop`).
      spec / dtypes / action_dim: the observation shapes, non-uint8 dtypes and the action size.
      run_dir: the run's directory.
      timings: the loop's seconds per phase; a collector adds its own phases.
    """

    replay_layout = ""         # what its replay stores: a checkpoint resumes into the same layout only
    sync_every = 1             # train steps between policy pushes (each pushed state is checked first)

    def __init__(self, config: ml_collections.ConfigDict, loop: Loop, spec: dict, dtypes: dict,
                 action_dim: int, run_dir: Path, timings: Timings):
        self.config, self.loop, self.run_dir, self.timings = config, loop, run_dir, timings
        self.actors_config = merge_config(default_config(), config.train.get("actors"), "train.actors")
        self.name = self.actors_config.backend
        self.algo = algorithms.get(config.agent)
        self.events: list[str] = []             # faults seen: actor deaths and hangs
        self.replay = self._make_replay(config, spec, dtypes, action_dim,
                                        np.random.default_rng([config.seed, 1]))

    @abc.abstractmethod
    def _make_replay(self, config, spec, dtypes, action_dim, rng):
        """The replay its records go to."""

    def start(self) -> None:
        """Begins collecting at the loop's step."""

    @abc.abstractmethod
    def steps(self, timeout: float) -> list[Message]:
        """Stores the next records in ``replay``: at most one environment step's, after the reset
        records before it; fewer (none, or resets only) if no more arrived within ``timeout`` s."""

    def push_policy(self) -> None:
        """The loop's state changed (and is checked): act with it from now on."""

    def metrics(self) -> dict[str, float]:
        """Its figures for the loop's train/ lines."""
        return {}

    def state_dict(self) -> dict[str, Any]:
        """Its entries of a checkpoint's host state, beside the loop's."""
        return {}

    def restore(self, host: Mapping[str, Any]) -> None:
        """Restores :meth:`state_dict`'s entries of ``host`` (whose ``counters`` are the loop's at the
        checkpoint; the loop takes them after this returns); ValueError naming what is bad."""

    def check_resumable(self, backend: str) -> None:
        """Raises ValueError if a checkpoint written with ``backend`` stores another replay layout."""
        if COLLECTORS[backend].replay_layout != self.replay_layout:
            raise ValueError(f"checkpoint in {self.run_dir} was written with train.actors.backend="
                             f"'{backend}'; inline and actor runs store different replays: resume "
                             f"with that backend")

    def close(self) -> None:
        """Stops collecting (every actor it started); idempotent."""


def terminal_sampling(config) -> dict[str, Any]:
    """The replay's terminal oversampling: ``replay.terminal_fraction`` over the window steps whose
    rewards the agent's transitions read (its last ``sac_transitions + n_step - 1``; the last step
    for agents that train on one transition per window); with ``replay.terminal_collisions_only``
    only the collisions (a terminal reward below ``replay.collision_threshold``).

    Raises:
      ValueError: ``terminal_collisions_only`` with a collision cost that is not positive.
    """
    agent = config[config.agent]
    span = agent.get("sac_transitions", 1) + agent.get("n_step", 1) - 1
    below = None
    if config.replay.terminal_collisions_only:
        cost = config.env.reward.r_collision
        if not cost > 0:
            raise ValueError(f"replay.terminal_collisions_only needs env.reward.r_collision > 0 (a "
                             f"collision's reward is told apart by its cost), got {cost!r}")
        below = collision_threshold(cost)
    return {"terminal_fraction": config.replay.terminal_fraction, "terminal_span": span,
            "terminal_reward_below": below}


class InlineCollector(Collector):
    """The loop's own environment: one environment step per :meth:`steps`, acting with the
    loop's current state and keys; resumes exactly."""

    replay_layout = "sequence"           # sync_every 1: each new state acts next, checked first

    def __init__(self, config, loop, spec, dtypes, action_dim, run_dir, timings):
        super().__init__(config, loop, spec, dtypes, action_dim, run_dir, timings)
        env = envs.EpisodeRecord(envs.make_env(config.env, action_repeat=config.train.action_repeat))
        self.stepper = acting.EpisodeStepper(
            self.algo, env, self.algo.initial_filter_state(loop.state),
            rng=np.random.default_rng([config.seed, 2]),              # random-phase actions
            train_stream=(config.seed,),                              # train split
            transfer_guard=config.train.get("transfer_guard", "disallow"))

    def _make_replay(self, config, spec, dtypes, action_dim, rng):
        return SequenceReplay(config.replay.capacity, config[config.agent].seq_len, spec, action_dim,
                              seed=rng, side_fields={"policy_version": np.int32},
                              observation_dtypes=dtypes, **terminal_sampling(config))

    def steps(self, timeout: float) -> list[Message]:
        """One environment step (action_repeat ticks), resetting first where an episode ended."""
        loop = self.loop
        act_key = loop.next_key()
        if self.stepper.obs is None:                 # an episode begins: the curriculum's density
            self._set_density(loop.step)
        step = self.stepper.step(loop.state, act_key, explore=loop.schedule.explores(loop.step),
                                 side={"policy_version": loop.updates})
        self.timings["env"] += step.seconds["reset"] + step.seconds["env"]
        self.timings["act"] += step.seconds["act"]
        with self.timings("replay_add"):
            for record in step.records:
                self.replay.add(record)
        *reset, record = step.records
        return [(first, None) for first in reset] + [(record, step.episode)]

    def _set_density(self, step: int) -> None:
        """The environment's NPC count for an episode beginning at `step` (next reset)."""
        self.stepper.env.unwrapped.traffic.num_vehicles = curriculum_vehicles(self.config, step)

    def state_dict(self) -> dict[str, Any]:
        return {"stepper": self.stepper.state_dict()}

    def restore(self, host: Mapping[str, Any]) -> None:
        """The episode under way: replayed from plain data (at its density), then checked."""
        try:
            step = json.loads(str(host["counters"]))["step"]       # the checkpoint's, not the loop's yet
            episode_steps = json.loads(str(host["stepper"]["counters"]))["episode_length"]
            self._set_density(step - episode_steps)                 # as when its episode began
            self.stepper.load_state_dict(host["stepper"])
        except (ValueError, KeyError, TypeError) as error:
            raise ValueError(f"bad environment state: {error}") from None


class PoolCollector(Collector):
    """Actors of the backend's pool (:data:`POOLS`), started by :meth:`start`, stepping their own
    environments while the loop trains; one replay shard each."""

    replay_layout = "actor shards"

    def __init__(self, config, loop, spec, dtypes, action_dim, run_dir, timings):
        super().__init__(config, loop, spec, dtypes, action_dim, run_dir, timings)
        self.sync_every = self.actors_config.param_sync_every
        self.pool: actors.ActorPool | None = None       # while the loop runs
        self.stats: dict = {}              # the closed pool's stats, replay verified (actors.json)
        self.policy_lag = 0                # train steps behind: the latest stored record's policy

    def _make_replay(self, config, spec, dtypes, action_dim, rng):
        return ActorReplay(self.actors_config.num_actors, config.replay.capacity,
                           config[config.agent].seq_len, spec, action_dim, seed=rng,
                           observation_dtypes=dtypes, **terminal_sampling(config))

    def start(self) -> None:
        self.pool = make_pool(self.config, self.actors_config, actors.policy_snapshot(self.loop.state),
                              self.loop.updates, self.loop.step)
        self.pool.start()

    def steps(self, timeout: float) -> list[Message]:
        """The next actor message (restarting dead or hung actors meanwhile)."""
        with self.timings("wait"):
            message = self.pool.get(timeout=timeout)
            self.events += self.pool.check()
        if message is None:
            return []
        index, record, episode, actor_timings = message
        for phase, seconds in actor_timings.items():
            self.timings[f"actor_{phase}"] += seconds
        with self.timings("replay_add"):
            self.replay.add(index, record)
        self.policy_lag = self.loop.updates - int(record["policy_version"])
        return [(record, episode)]

    def push_policy(self) -> None:
        """A host copy of the loop's state to every actor (before the next donation)."""
        with self.timings("sync"):
            self.pool.push_policy(actors.policy_snapshot(self.loop.state), self.loop.updates)

    def metrics(self) -> dict[str, float]:
        if self.pool is None:
            return {}
        return {"actor_restarts": float(self.pool.restarts),
                "actor_policy_lag": float(self.policy_lag)}          # train steps behind

    def close(self) -> None:
        """Stops the pool, verifies replay against what it handed over, writes actors.json."""
        if self.pool is not None:
            self.pool.close()
            stats = self.pool.stats()
            self.stats = {**stats, "replay": actors.verify_replay(stats, self.replay)}
            (self.run_dir / "actors.json").write_text(json.dumps(self.stats, indent=1))
            self.pool = None


POOLS: dict[str, type[actors.ActorPool]] = {
    "thread": actors.ThreadActors, "process": actor_processes.ProcessActors,
    "ray": actor_processes.RayActors}
COLLECTORS: dict[str, type[Collector]] = {"inline": InlineCollector, **dict.fromkeys(POOLS, PoolCollector)}


def make_collector(config: ml_collections.ConfigDict, loop: Loop, spec: dict, dtypes: dict,
                   action_dim: int, run_dir: Path, timings: Timings) -> Collector:
    """The collector of ``train.actors.backend``."""
    backend = merge_config(default_config(), config.train.get("actors"), "train.actors").backend
    return COLLECTORS[backend](config, loop, spec, dtypes, action_dim, run_dir, timings)


def make_pool(config: ml_collections.ConfigDict, actors_config: ml_collections.ConfigDict,
              snapshot: Any, version: int, learner_step: int) -> actors.ActorPool:
    """The pool for ``actors_config.backend`` (not ``inline``), not yet started.

    config: the experiment config (env, agent, train.action_repeat / random_steps, seed);
    snapshot / version: the initial ``actors.policy_snapshot`` and its train-step count;
    learner_step: environment steps already stored (seeds new episodes, shortens the random phase).
    """
    validate_config(actors_config)
    if actors_config.backend not in POOLS:
        raise ValueError(f"train.actors.backend='{actors_config.backend}' collects in the Trainer: "
                         f"there is no pool")
    return POOLS[actors_config.backend](config, actors_config, snapshot, version, learner_step)
