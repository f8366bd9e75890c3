"""Environment actors streaming finished steps into the learner's replay: the actor, the
backend-independent :class:`ActorPool` and its thread backend (``actor_processes.py``: processes, Ray).

Each of the ``num_actors`` actors owns an environment whose resets draw train-split seeds
(``envs.scenarios``) from the root seed and its index, stepped by its own ``acting.EpisodeStepper``
(the one episode loop), and a copy of the policy (host numpy arrays put on its own device, never
the learner's donated buffers). It sends one message per replay record (the reset observation or
one environment step) together with the policy version that chose the action, its episode
statistics when an episode ends, its own env / act seconds, and its own record counter and a
CRC-32 of the record (:func:`record_checksum`): the pool checks each actor's counter for gaps and
duplicates as it hands steps to the learner, chains the checksums per shard, and
:func:`verify_replay` recomputes that chain from what replay holds.

The learner keeps one replay shard per actor (``replay.ActorReplay``), so a window never mixes two
actors; a restarted actor begins a new episode (``is_first``) in its own shard, after every step
its previous incarnation delivered. A pool feeds one bounded message queue, detects actors that
died or sent nothing for ``actor_timeout_s`` (``startup_timeout_s`` before their first message;
time the learner spends back-pressuring does not count), logs them, restarts them, and on
``close`` stops every thread, process or Ray actor it started.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
import traceback
import zlib
from collections.abc import Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from jax_interp_drive import acting, algorithms, envs

POLL_S = 0.05                      # how often waiting threads look at their stop flags

log = logging.getLogger(__name__)


def policy_snapshot(state: Any) -> Any:
    """A host (numpy) copy of the agent state for acting: optimizer states become 0-d
    placeholders (``act`` never reads them), so pushes carry parameters only. Blocks until the
    state is computed; safe to call right before ``train_step`` donates it."""
    def copy(path, leaf):
        if "opt_state" in jax.tree_util.keystr(path):
            return np.zeros((), leaf.dtype)
        return np.array(leaf)    # a copy: a host view of a CPU buffer would see it donated
    return jax.tree_util.tree_map_with_path(copy, state)


class EnvActor:
    """One actor: its environment and episode stepper, policy copy, key stream and random phase;
    ``step`` produces the next replay records."""

    def __init__(self, algo, config: ml_collections.ConfigDict, index: int, seed_words: tuple,
                 random_steps: int):
        self.algo, self.index, self.config = algo, index, config
        self.rng = np.random.default_rng([config.seed, 3, index, *seed_words])
        self.key = jax.random.key(int(self.rng.integers(2**31)))
        self.train_stream = (config.seed, 3, index, *seed_words)     # its episodes' train-split seeds
        self.random_steps = random_steps       # remaining uniform-random steps of this actor
        self.env = envs.make_env(config.env, action_repeat=config.train.action_repeat)
        self.state = self.stepper = None
        self.version = -1
        self.sent = 0                          # records produced by this incarnation

    def set_policy(self, snapshot: Any, version: int) -> None:
        """Acts from now on with ``snapshot`` (a host copy of the agent state), put on this actor's device."""
        if version <= self.version:
            return
        self.state = jax.device_put(snapshot)
        if self.stepper is None:
            self.stepper = acting.EpisodeStepper(
                self.algo, self.env, self.algo.initial_filter_state(self.state), rng=self.rng,
                train_stream=self.train_stream, transfer_guard=self.config.train.get("transfer_guard", "disallow"))
            self._compile_act()
        self.version = version

    def _compile_act(self) -> None:
        """Compiles ``act`` before the first step, so that the hang clock never counts compiling."""
        blank = {name: np.zeros(space.shape, space.dtype)
                 for name, space in self.env.observation_space.spaces.items()}
        acting.policy_action(self.algo, self.state, self.stepper.filter_state, blank,
                             np.zeros(self.stepper.action_dim, np.float32), True, jax.random.key(0))

    def step(self) -> list[tuple[dict, dict | None, dict[str, float]]]:
        """One environment step (after a reset when an episode ended): a message per replay
        record, ``(record, episode stats when one ended, {"env": s, "act": s})``."""
        if self.state is None:
            raise RuntimeError(f"actor {self.index} has no policy yet: call set_policy first")
        self.key, act_key = acting.split_key(self.key)
        step = self.stepper.step(self.state, act_key, explore=self.random_steps > 0,
                                 side={"policy_version": np.int32(self.version), "actor": np.int16(self.index)})
        self.random_steps = max(0, self.random_steps - 1)
        *reset, record = step.records
        messages = [(first, None, {"env": step.seconds["reset"], "act": 0.0}) for first in reset]
        messages.append((record, step.episode, {"env": step.seconds["env"], "act": step.seconds["act"]}))
        out = []
        for message in messages:
            out.append((*message, (self.sent, record_checksum(message[0]))))
            self.sent += 1
        return out


def record_checksum(record: Mapping[str, Any]) -> int:
    """CRC-32 of a replay record's names and fields as replay stores them (sorted names; float64
    values, e.g. a Python reward, as float32)."""
    value = 0
    for name in sorted(record):
        array = np.asarray(record[name])
        if array.dtype == np.float64:
            array = array.astype(np.float32)
        value = zlib.crc32(np.ascontiguousarray(array).tobytes(), zlib.crc32(name.encode(), value))
    return value


def verify_replay(stats: Mapping[str, Any], replay) -> list[dict[str, Any]]:
    """Per actor shard of ``replay`` (a ``replay.ActorReplay``): records stored against records
    the pool handed over (``stats`` from :meth:`ActorPool.stats`), and whether the CRC chain of
    the stored records equals the chain of the checksums the actors computed (None once a shard
    filled up: its oldest records are gone)."""
    out = []
    for index, shard in enumerate(replay.shards):
        data = shard.state_dict()["data"]
        stored, matches = len(shard), None
        if stored < shard.capacity:
            chain = 0
            for row in range(stored):
                chain = zlib.crc32(record_checksum({name: data[name][row] for name in data})
                                   .to_bytes(4, "little"), chain)
            matches = chain == stats["checksums"][index]
        out.append({"actor": index, "stored": stored, "handed_over": stats["records"][index],
                    "checksum_matches": matches, "duplicates": stats["duplicates"][index],
                    "gaps": stats["gaps"][index]})
    return out


def make_env_actor(config, index: int, seed_words: tuple, random_steps: int) -> EnvActor:
    """The actor ``index`` of the experiment ``config``, with its agent."""
    return EnvActor(algorithms.get(config.agent), config, index, seed_words, random_steps)


class ActorPool:
    """The backend-independent part: message queue, liveness clocks, restarts, shutdown.

    Messages from ``get`` are ``(actor, record, episode | None, timings)``; what ``get`` handed
    over is counted per actor (:meth:`stats`). Subclasses implement
    ``_launch(i)``, ``_ended(i)`` (the incarnation is gone and everything it sent is queued),
    ``_kill(i)``, ``_send_policy()`` and ``_stop_all()``.
    """

    backend = ""

    def __init__(self, config: ml_collections.ConfigDict, actors_config: ml_collections.ConfigDict,
                 snapshot: Any, version: int, learner_step: int):
        self.config, self.actors_config = config, actors_config
        self.num_actors = self.actors_config.num_actors
        self.messages: queue.Queue = queue.Queue()
        self.policy = (snapshot, version)
        share = math.ceil(max(0, config.train.random_steps - learner_step) / self.num_actors)
        self.random_share = [share] * self.num_actors
        self.learner_step = learner_step
        self.incarnation = [0] * self.num_actors
        self.received = [0] * self.num_actors          # env steps delivered, all incarnations
        self.records = [0] * self.num_actors           # records handed over (reset ones too)
        self.checksums = [0] * self.num_actors         # CRC chain of their actor-side checksums
        self.duplicates = [0] * self.num_actors        # records whose counter did not advance
        self.gaps = [0] * self.num_actors              # records missing inside an incarnation
        self.last_sent: list[tuple[int, int]] = [(-1, -1)] * self.num_actors  # (incarnation, counter)
        self.lost_calls = [0] * self.num_actors        # calls in flight when their actor died
        self.last_seen = [0.0] * self.num_actors
        self.started = [False] * self.num_actors      # sent its first message
        self.errors: dict[int, str] = {}
        self.restarts = 0
        self.pids: list[int] = []                      # every process started, for shutdown checks
        self._lock = threading.Lock()
        self._closed = False

    # ---------------------------------------------------------------- used by the learner
    def start(self) -> None:
        for index in range(self.num_actors):
            self._launch_fresh(index)

    def get(self, timeout: float) -> tuple | None:
        """The next message, or None after ``timeout`` seconds."""
        try:
            index, record, episode, timings, (incarnation, counter, checksum) = \
                self.messages.get(timeout=timeout)
        except queue.Empty:
            return None
        last_incarnation, last_counter = self.last_sent[index]
        expected = last_counter + 1 if incarnation == last_incarnation else 0
        if counter < expected:
            self.duplicates[index] += 1
            log.error(f"actor {index} sent record {counter} of incarnation {incarnation} twice: dropped")
            return self.get(timeout)
        self.gaps[index] += counter - expected
        self.last_sent[index] = (incarnation, counter)
        self.records[index] += 1
        self.checksums[index] = zlib.crc32(checksum.to_bytes(4, "little"), self.checksums[index])
        if not record["is_first"]:
            self.received[index] += 1
        return index, record, episode, timings

    def stats(self) -> dict[str, Any]:
        """Per actor: records and env steps handed over, their checksum chain, duplicates
        dropped, gaps, calls lost in flight; restarts in all."""
        return {"backend": self.backend, "records": list(self.records), "steps": list(self.received),
                "checksums": list(self.checksums), "duplicates": list(self.duplicates),
                "gaps": list(self.gaps), "lost_calls": list(self.lost_calls),
                "restarts": self.restarts}

    def push_policy(self, snapshot: Any, version: int) -> None:
        """Makes ``snapshot`` (a :func:`policy_snapshot`) the policy every actor acts with next."""
        with self._lock:
            self.policy = (snapshot, version)
        self._send_policy()

    def check(self) -> list[str]:
        """Restarts actors that died or hung; returns one line per event (also logged)."""
        events = []
        now = time.monotonic()
        for index in range(self.num_actors):
            limit = (self.actors_config.actor_timeout_s if self.started[index]
                     else self.actors_config.startup_timeout_s)
            if self._ended(index):
                reason = self.errors.pop(index, "exited")
            elif now - self.last_seen[index] > limit:
                self._kill(index)
                reason = f"sent nothing for {now - self.last_seen[index]:.1f} s (limit {limit} s)"
                if not self._wait_ended(index):
                    self.errors[index] = reason       # next check restarts it, and says why
                    continue
            else:
                continue
            self.restarts += 1
            event = (f"{self.backend} actor {index} (incarnation {self.incarnation[index]}) "
                     f"{reason}; restart {self.restarts} after {self.received[index]} steps")
            log.warning(event)
            events.append(event)
            if self.restarts > self.actors_config.max_restarts:
                raise RuntimeError(f"{self.restarts} actor restarts exceed train.actors.max_restarts"
                                   f"={self.actors_config.max_restarts}; last: {event}")
            self.incarnation[index] += 1
            self._launch_fresh(index)
        return events

    def close(self) -> None:
        """Stops every actor (and process) this pool started; idempotent."""
        if self._closed:
            return
        self._closed = True
        self._stop_all()

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()

    # ----------------------------------------------------------------------- helpers
    def _launch_fresh(self, index: int) -> None:
        self.started[index] = False
        self.last_seen[index] = time.monotonic()
        self._launch(index)

    def _actor_args(self, index: int) -> tuple:
        """(config, index, seed words, random steps left) for this incarnation."""
        random_left = max(0, self.random_share[index] - self.received[index])
        hosts = (jax.process_index(),) if jax.process_count() > 1 else ()   # one stream per host
        return (self.config, index, (*hosts, self.learner_step, self.incarnation[index]), random_left)

    def _deliver(self, index: int, incarnation: int, message: tuple) -> bool:
        """Queues a message of ``index``'s ``incarnation``; False (dropped) if that incarnation was
        replaced. Blocks (back-pressure, refreshing the liveness clocks) while the queue is full."""
        while True:
            with self._lock:
                if self._closed or incarnation != self.incarnation[index]:
                    return False
                if self.messages.qsize() < self.actors_config.max_pending_steps:
                    kind, *payload = message
                    if kind == "error":
                        self.errors[index] = payload[0]
                        return True
                    self.started[index] = True
                    self.last_seen[index] = time.monotonic()
                    *payload, (counter, checksum) = payload
                    self.messages.put((index, *payload, (incarnation, counter, checksum)))
                    return True
                now = time.monotonic()
                for other in range(self.num_actors):    # back-pressure is not a hang
                    if other == index or self._has_unread_steps(other):
                        self.last_seen[other] = now
            time.sleep(POLL_S / 5)

    def _has_unread_steps(self, index: int) -> bool:
        """Whether actor ``index`` may have sent steps that back-pressure keeps the pool from
        reading (so its silence proves nothing). True where the backend cannot tell."""
        return True

    def _wait_ended(self, index: int, timeout: float = 10.0) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self._ended(index):
                return True
            time.sleep(POLL_S)
        return False

    def _launch(self, index: int) -> None:
        raise NotImplementedError

    def _ended(self, index: int) -> bool:
        raise NotImplementedError

    def _kill(self, index: int) -> None:
        raise NotImplementedError

    def _send_policy(self) -> None:
        raise NotImplementedError

    def _stop_all(self) -> None:
        raise NotImplementedError


class ThreadActors(ActorPool):
    """Actor threads in the learner process (they share its GIL and devices)."""

    backend = "thread"

    def __init__(self, *args):
        super().__init__(*args)
        self.threads: list[threading.Thread | None] = [None] * self.num_actors
        self.stops: list[threading.Event | None] = [None] * self.num_actors
        self.finished: list[threading.Event | None] = [None] * self.num_actors

    def _launch(self, index):
        stop, finished = threading.Event(), threading.Event()
        thread = threading.Thread(target=self._loop, args=(index, self.incarnation[index], stop, finished),
                                  name=f"env-actor-{index}", daemon=True)
        self.threads[index], self.stops[index], self.finished[index] = thread, stop, finished
        thread.start()

    def _loop(self, index, incarnation, stop, finished):
        try:
            actor = make_env_actor(*self._actor_args(index))
            version = -1
            while not stop.is_set():
                if self.policy[1] != version:
                    snapshot, version = self.policy
                    actor.set_policy(snapshot, version)
                if not all([self._deliver(index, incarnation, ("step", *message)) for message in actor.step()]):
                    break
        except Exception:   # reported to the learner, which restarts the actor
            self._deliver(index, incarnation, ("error", traceback.format_exc(limit=5)))
        finally:
            finished.set()

    def _ended(self, index):
        return self.finished[index].is_set()

    def _kill(self, index):
        # A thread cannot be killed: it stops at its next step, and _deliver drops what a
        # replaced incarnation sends; the replacement starts now.
        self.stops[index].set()
        self.finished[index].set()

    def _send_policy(self):
        pass                                   # threads read self.policy before each step

    def _stop_all(self):
        for stop in self.stops:
            if stop is not None:
                stop.set()
        for thread in self.threads:
            if thread is not None:
                thread.join(timeout=30)
