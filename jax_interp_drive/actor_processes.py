"""Actor processes: spawned local subprocesses (``process``) and Ray actors (``ray``), the
:class:`~jax_interp_drive.actors.ActorPool` backends whose actors run outside the learner process.

Each actor process or Ray actor runs with its own environment variables
(``train.actors.actor_platform``, ``actor_xla_flags``, ``actor_conv_backend``): by default on the
CPU, one thread, with XLA convolutions.

Ray actors may be pinned to nodes that offer a custom resource (``ray_actor_resource``, e.g. the
worker nodes started with ``--resources='{"actor_node": 4}'``). An actor lost with its node is
restarted like any other; while no live node offers the resource it is placed on any node (logged),
and it moves back (stopped after its call in flight, restarted there) once a node offers it again.
"""

from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import pickle
import signal
import threading
import time
import traceback
from collections.abc import Mapping
from typing import Any

import ml_collections

from jax_interp_drive.actors import POLL_S, ActorPool, make_env_actor
from jax_interp_drive.networks import FORCE_CONV_BACKEND_ENV

log = logging.getLogger(__name__)


def _process_main(config, index, seed_words, random_steps, step_conn, policy_conn) -> None:
    """Entry point of an actor process: step, send, and take the newest pushed policy."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C is the learner's to handle
    try:
        actor = make_env_actor(config, index, seed_words, random_steps)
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
        self.actor = make_env_actor(config, index, seed_words, random_steps)

    def collect(self, num_steps: int, policy: tuple | None) -> tuple[str, list]:
        """(this actor's node id, the messages of ``num_steps`` env steps)."""
        import ray

        if policy is not None:
            self.actor.set_policy(*policy)
        messages = [message for _ in range(num_steps) for message in self.actor.step()]
        return ray.get_runtime_context().get_node_id(), messages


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
