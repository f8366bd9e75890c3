"""Collection backends: environment actors streaming finished steps into the learner's replay.

``train.actors.backend`` picks one: ``inline`` (the Trainer steps its own environment; no actors),
``thread`` (actor threads in the learner process), ``process`` (spawned local subprocesses) or
``ray`` (Ray actors, on a local instance or a cluster). Each of the ``num_actors`` actors owns an
environment whose resets draw train-split seeds (``envs.scenarios``) from the root seed and its
index, stepped by its own ``acting.EpisodeStepper``
(the one episode loop), and a copy of the policy (host numpy arrays put on its own device, never
the learner's donated buffers). It sends one message per replay record (the reset observation or
one environment step) together with the policy version that chose the action, its episode
statistics when an episode ends, its own env / act seconds, and its own record counter and a
CRC-32 of the record (:func:`record_checksum`): the pool checks each actor's counter for gaps and
duplicates as it hands steps to the learner, chains the checksums per shard, and
:func:`verify_replay` recomputes that chain from what replay holds.

The learner keeps one replay shard per actor (``replay.ActorReplay``), so a window never mixes two
actors; a restarted actor begins a new episode (``is_first``) in its own shard, after every step
its previous incarnation delivered. A pool (:func:`make_pool`) feeds one bounded message queue,
detects actors that died or sent nothing for ``actor_timeout_s`` (``startup_timeout_s`` before
their first message; time the learner spends back-pressuring does not count), logs them, restarts
them, and on ``close`` stops every thread, process or Ray actor it started.

Ray actors may be pinned to nodes that offer a custom resource (``ray_actor_resource``, e.g. the
worker nodes started with ``--resources='{"actor_node": 4}'``). An actor lost with its node is
restarted like any other; while no live node offers the resource it is placed on any node (logged),
and it moves back (stopped after its call in flight, restarted there) once a node offers it again.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import multiprocessing.connection
import os
import pickle
import queue
import signal
import threading
import time
import traceback
import zlib
from collections.abc import Callable, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np

from jax_interp_drive import acting, algorithms, envs
from jax_interp_drive.networks import CONV_BACKENDS, FORCE_CONV_BACKEND_ENV

BACKENDS = ("inline", "thread", "process", "ray")
POLL_S = 0.05                      # how often waiting threads look at their stop flags

log = logging.getLogger(__name__)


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
    if config.backend not in BACKENDS:
        raise ValueError(f"train.actors.backend must be one of {BACKENDS}, got '{config.backend}'")
    for name in ("num_actors", "param_sync_every", "max_pending_steps", "ray_chunk_steps"):
        if config[name] < 1:
            raise ValueError(f"train.actors.{name} must be >= 1, got {config[name]}")
    for name in ("actor_timeout_s", "startup_timeout_s"):
        if config[name] <= 0:
            raise ValueError(f"train.actors.{name} must be > 0, got {config[name]}")
    if config.actor_conv_backend and config.actor_conv_backend not in CONV_BACKENDS:
        raise ValueError(f"train.actors.actor_conv_backend must be '' or one of {CONV_BACKENDS}, "
                         f"got '{config.actor_conv_backend}'")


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


def _make_env_actor(config, index: int, seed_words: tuple, random_steps: int) -> EnvActor:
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
            actor = _make_env_actor(*self._actor_args(index))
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


def _process_main(config, index, seed_words, random_steps, step_conn, policy_conn) -> None:
    """Entry point of an actor process: step, send, and take the newest pushed policy."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the learner's to handle
    try:
        actor = _make_env_actor(config, index, seed_words, random_steps)
        actor.set_policy(*pickle.loads(policy_conn.recv_bytes()))
        while True:
            latest = None
            while policy_conn.poll():
                latest = policy_conn.recv_bytes()
            if latest is not None:
                actor.set_policy(*pickle.loads(latest))
            for message in actor.step():
                step_conn.send(("step", *message))
    except (EOFError, BrokenPipeError):
        return                                     # the learner went away
    except Exception:
        step_conn.send(("error", traceback.format_exc(limit=5)))
        raise


class ProcessActors(ActorPool):
    """Spawned local actor processes: steps come back on a pipe read by a receiver thread,
    policies go out through one sender thread per actor (so a hung actor never blocks the learner)."""

    backend = "process"

    def __init__(self, *args):
        super().__init__(*args)
        self.context = multiprocessing.get_context("spawn")
        self.processes: list = [None] * self.num_actors
        self.step_conns: list = [None] * self.num_actors
        self.policy_conns: list = [None] * self.num_actors
        self.eof = [True] * self.num_actors
        self.policy_changed = threading.Condition(self._lock)
        self.policy_message = (self.policy[1], _pickled(self.policy))   # (version, bytes)
        self.receiver = threading.Thread(target=self._receive, name="actor-receiver", daemon=True)
        self.senders: list[threading.Thread] = []

    def start(self):
        super().start()
        self.receiver.start()

    def _launch(self, index):
        step_reader, step_writer = self.context.Pipe(duplex=False)
        policy_reader, policy_writer = self.context.Pipe(duplex=False)
        environment = _actor_environment(self.actors_config)
        process = self.context.Process(
            target=_process_main, args=(*self._actor_args(index), step_writer, policy_reader),
            name=f"env-actor-{index}", daemon=True)
        with _environment(environment):            # spawn copies os.environ at start
            process.start()
        step_writer.close()                         # the child's end: EOF once the child exits
        policy_reader.close()
        self.pids.append(process.pid)
        with self._lock:
            self.processes[index], self.step_conns[index] = process, step_reader
            self.policy_conns[index], self.eof[index] = policy_writer, False
        sender = threading.Thread(target=self._send_loop, args=(index, policy_writer),
                                  name=f"policy-sender-{index}", daemon=True)
        self.senders.append(sender)
        sender.start()

    def _send_loop(self, index, conn):
        sent = None
        try:
            while True:
                with self._lock:
                    while (self.policy_message[0] == sent and not self._closed
                           and self.policy_conns[index] is conn):
                        self.policy_changed.wait(POLL_S * 10)
                    if self._closed or self.policy_conns[index] is not conn:
                        return
                    sent, payload = self.policy_message
                conn.send_bytes(payload)
        except OSError:
            return                                  # the actor died; its restart gets a new sender
        finally:
            conn.close()

    def _send_policy(self):
        snapshot, version = self.policy
        message = (version, _pickled((snapshot, version)))   # once for all actors
        with self._lock:
            self.policy_message = message
            self.policy_changed.notify_all()

    def _receive(self):
        while not self._closed:
            with self._lock:
                conns = {conn: i for i, conn in enumerate(self.step_conns) if not self.eof[i]}
            if not conns:
                time.sleep(POLL_S)
                continue
            for conn in multiprocessing.connection.wait(list(conns), timeout=POLL_S):
                index = conns[conn]
                incarnation = self.incarnation[index]
                try:
                    message = conn.recv()
                except (EOFError, OSError):
                    with self._lock:
                        self.eof[index] = True      # everything the process sent is read
                    conn.close()
                    continue
                self._deliver(index, incarnation, message)

    def _has_unread_steps(self, index: int) -> bool:
        # One reader thread serves every pipe: while it waits to deliver one actor's step, the
        # others' steps queue in their pipes. An actor whose pipe is empty is silent on its own
        # (e.g. hung), and must not be kept alive by the others' back-pressure.
        if self.eof[index] or self.step_conns[index] is None:
            return False
        try:
            return self.step_conns[index].poll()
        except (OSError, ValueError):
            return False

    def _ended(self, index):
        process = self.processes[index]
        return self.eof[index] and not process.is_alive()

    def _kill(self, index):
        self.processes[index].kill()               # SIGKILL works on stopped processes too

    def _stop_all(self):
        with self._lock:
            self.policy_changed.notify_all()
        for process in self.processes:
            if process is not None and process.is_alive():
                process.terminate()
        for process in self.processes:
            if process is not None:
                process.join(timeout=10)
                if process.is_alive():
                    process.kill()
                    process.join()
        if self.receiver.is_alive():
            self.receiver.join(timeout=10)
        for sender in self.senders:
            sender.join(timeout=10)
        for conn in self.step_conns:
            if conn is not None:
                conn.close()


class RayActors(ActorPool):
    """Ray actors (one CPU each by default): a receiver thread keeps one ``collect`` call of
    ``ray_chunk_steps`` steps in flight per actor; a new policy is put in the object store once
    and handed to each actor with its next call. Env steps are counted per node (``stats``)."""

    backend = "ray"
    RESOURCE_CHECK_S = 2.0                         # how often a displaced actor looks for its node

    def __init__(self, *args):
        super().__init__(*args)
        try:
            import ray
        except ImportError:
            raise ImportError("train.actors.backend='ray' needs Ray: pip install "
                              "'jax-interp-drive[ray]' (or pip install ray)") from None
        self.ray = ray
        self.started_ray = not ray.is_initialized()
        if self.started_ray:
            address = self.actors_config.ray_address or None
            ray.init(address=address, include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        self.remote_class = ray.remote(_RayEnvActor)
        self.handles: list = [None] * self.num_actors
        self.inflight: dict = {}                   # object ref -> (index, incarnation, submitted)
        self.sent_version = [-1] * self.num_actors
        self.dead = [False] * self.num_actors
        self.policy_ref = None
        self.policy_ref_version = None
        self.displaced = [False] * self.num_actors  # placed anywhere: no node offered the resource
        self.resource_checked = 0.0
        self.node = [""] * self.num_actors          # node id of each actor's latest call
        self.steps_by_node: dict[str, int] = {}
        self.receiver = threading.Thread(target=self._receive, name="ray-receiver", daemon=True)

    def start(self):
        super().start()
        self.receiver.start()

    def _launch(self, index):
        environment = _actor_environment(self.actors_config)
        options = dict(num_cpus=self.actors_config.ray_actor_cpus, max_restarts=0,
                       runtime_env={"env_vars": {k: v for k, v in environment.items() if v}})
        resource = self.actors_config.ray_actor_resource
        displaced = bool(resource) and not self._resource_offered()
        if resource and not displaced:
            options["resources"] = {resource: 1}
        elif displaced:
            log.warning(f"no live Ray node offers resource '{resource}': ray actor {index} is "
                        f"placed on any node until one does")
        handle = self.remote_class.options(**options).remote(*self._actor_args(index))
        with self._lock:
            self.handles[index], self.dead[index], self.sent_version[index] = handle, False, -1
            self.displaced[index] = displaced
        self._submit(index)

    def _resource_offered(self) -> bool:
        """Whether a live node of the cluster offers one unit of ``ray_actor_resource``."""
        self.resource_checked = time.monotonic()
        return self.ray.cluster_resources().get(self.actors_config.ray_actor_resource, 0) >= 1

    def _move_back(self, index) -> bool:
        """Stops displaced actor ``index`` (between calls, nothing lost) once a node offers its
        resource again; ``check`` restarts it there."""
        if (not self.displaced[index] or time.monotonic() - self.resource_checked < self.RESOURCE_CHECK_S
                or not self._resource_offered()):
            return False
        self.ray.kill(self.handles[index], no_restart=True)
        with self._lock:
            self.errors[index] = (f"moves to a node offering resource "
                                  f"'{self.actors_config.ray_actor_resource}' again")
            self.dead[index] = True
        return True

    def _submit(self, index):
        with self._lock:
            version = self.policy[1]
            if self.policy_ref_version != version:
                self.policy_ref, self.policy_ref_version = self.ray.put(self.policy), version
            policy = self.policy_ref if self.sent_version[index] != version else None
            self.sent_version[index] = version
            ref = self.handles[index].collect.remote(self.actors_config.ray_chunk_steps, policy)
            self.inflight[ref] = (index, self.incarnation[index])

    def _receive(self):
        while not self._closed:
            with self._lock:
                refs = list(self.inflight)
            if not refs:
                time.sleep(POLL_S)
                continue
            ready, _ = self.ray.wait(refs, num_returns=1, timeout=POLL_S)
            for ref in ready:
                with self._lock:
                    index, incarnation = self.inflight.pop(ref)
                try:
                    node, steps = self.ray.get(ref)
                except Exception as error:      # RayActorError / RayTaskError: the actor is gone
                    with self._lock:
                        self.lost_calls[index] += 1
                        if incarnation == self.incarnation[index]:
                            self.errors[index] = f"failed: {type(error).__name__}: {error}"[:2000]
                            self.dead[index] = True
                    continue
                delivered = all([self._deliver(index, incarnation, ("step", *step)) for step in steps])
                if delivered:
                    with self._lock:
                        self.node[index] = node
                        taken = sum(not step[0]["is_first"] for step in steps)
                        self.steps_by_node[node] = self.steps_by_node.get(node, 0) + taken
                if delivered and not self._closed and not self._move_back(index):
                    self._submit(index)

    def stats(self):
        with self._lock:
            return {**super().stats(), "steps_by_node": dict(self.steps_by_node),
                    "node_of_actor": list(self.node)}

    def _ended(self, index):
        return self.dead[index]

    def _kill(self, index):
        self.ray.kill(self.handles[index], no_restart=True)

    def _send_policy(self):
        pass                                        # sent with each actor's next call

    def _stop_all(self):
        if self.receiver.is_alive():
            self.receiver.join(timeout=10)
        for handle in self.handles:
            if handle is not None:
                self.ray.kill(handle, no_restart=True)
        if self.started_ray:
            self.ray.shutdown()


class _RayEnvActor:
    """The Ray actor class (decorated with ``ray.remote`` at pool creation)."""

    def __init__(self, config, index, seed_words, random_steps):
        self.actor = _make_env_actor(config, index, seed_words, random_steps)

    def collect(self, num_steps: int, policy: tuple | None) -> tuple[str, list]:
        """(this actor's node id, the messages of ``num_steps`` env steps)."""
        import ray

        if policy is not None:
            self.actor.set_policy(*policy)
        messages = [message for _ in range(num_steps) for message in self.actor.step()]
        return ray.get_runtime_context().get_node_id(), messages


POOLS: dict[str, Callable[..., ActorPool]] = {
    "thread": ThreadActors, "process": ProcessActors, "ray": RayActors}


def make_pool(config: ml_collections.ConfigDict, actors_config: ml_collections.ConfigDict,
              snapshot: Any, version: int, learner_step: int) -> ActorPool:
    """The pool for ``actors_config.backend`` (not ``inline``), not yet started.

    config: the experiment config (env, agent, train.action_repeat / random_steps, seed);
    snapshot / version: the initial :func:`policy_snapshot` and its train-step count;
    learner_step: environment steps already stored (seeds new episodes, shortens the random phase).
    """
    validate_config(actors_config)
    if actors_config.backend == "inline":
        raise ValueError("train.actors.backend='inline' collects in the Trainer: there is no pool")
    return POOLS[actors_config.backend](config, actors_config, snapshot, version, learner_step)


def _pickled(value: Any) -> bytes:
    return pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)


def _actor_environment(actors_config: ml_collections.ConfigDict) -> dict[str, str]:
    """The environment variables of a process / Ray actor (empty ones inherit the learner's)."""
    return {"JAX_PLATFORMS": actors_config.actor_platform, "XLA_FLAGS": actors_config.actor_xla_flags,
            FORCE_CONV_BACKEND_ENV: actors_config.actor_conv_backend}


class _environment:
    """Temporarily sets environment variables (empty values are left unset)."""

    def __init__(self, values: Mapping[str, str]):
        self.values = {k: v for k, v in values.items() if v}
        self.saved: dict[str, str | None] = {}

    def __enter__(self):
        for key, value in self.values.items():
            self.saved[key] = os.environ.get(key)
            os.environ[key] = value

    def __exit__(self, *exc):
        for key, value in self.saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
