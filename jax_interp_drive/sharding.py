"""Data-parallel learner: the same ``train_step`` compiled over a ``jax.sharding.Mesh``.

The batch's leading (window) axis is split along the mesh's data axis and the agent state is
replicated, so k devices each process ``B / k`` windows of the global batch ``B`` and XLA's SPMD
partitioner inserts the gradient all-reduces; ``B`` (every agent's ``batch_size``) is global,
so scale it with k to train k× the batch. For the latent agent keep ``model_batch`` a multiple
of k too (its ELBO runs on the first ``model_batch`` windows).

Multi-host: set ``train.sharding.coordinator_address`` (``host:port`` of process 0),
``num_processes`` and, per host, ``process_id``; :func:`make_learner` then calls
``jax.distributed.initialize`` before anything else runs, the mesh spans every host's devices,
and each process feeds its own ``B / num_processes`` rows (from its own actors and replay),
assembled into the global batch with ``jax.make_array_from_process_local_data``. On CPU the
processes' collectives go through ``cpu_collectives`` (gloo, also jax 0.12's default; set
explicitly). ``benchmarks/two_process_learner.py`` runs two such processes on one machine.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

import jax
import ml_collections
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from jax_interp_drive.config import merge_config

TrainStep = Callable[[Any, Mapping[str, Any], jax.Array], tuple[Any, dict]]


def default_config() -> ml_collections.ConfigDict:
    """The ``train.sharding`` group: one device, no mesh, by default."""
    return ml_collections.ConfigDict({
        "num_devices": 0,             # 0: unsharded; -1: every device; k: the first k devices
        "axis": "data",
        "coordinator_address": "",    # multi-host: "host:port" of process 0 ("" = single host)
        "num_processes": 1,
        "process_id": 0,
        "cpu_collectives": "gloo",    # CPU cross-process collectives: gloo | mpi (jax's spelling)
    })


class Learner:
    """The unsharded learner: ``train_step`` as it is, the state where ``init`` put it."""

    def __init__(self, train_step: TrainStep):
        self._train_step = train_step

    def place_state(self, state: Any) -> Any:
        return state

    def local_batch_size(self, batch_size: int) -> int:
        """Rows this process samples for a global batch of ``batch_size``."""
        return batch_size

    def train_step(self, state: Any, batch: Mapping[str, np.ndarray], key: jax.Array):
        """One update; the host batch goes to the device in one explicit transfer."""
        return self._train_step(state, jax.device_put(dict(batch)), key)


class DataParallelLearner(Learner):
    """``train_step`` jitted with the batch sharded along ``axis`` and the state replicated
    (state donated, as in the unsharded step)."""

    def __init__(self, train_step: TrainStep, mesh: Mesh, axis: str = "data"):
        super().__init__(train_step)
        if axis not in mesh.axis_names:
            raise ValueError(f"mesh has axes {mesh.axis_names}, not the data axis '{axis}'")
        self.mesh, self.axis = mesh, axis
        self.replicated = NamedSharding(mesh, PartitionSpec())
        self.batch_sharding = NamedSharding(mesh, PartitionSpec(axis))
        self._sharded_step = jax.jit(
            train_step, in_shardings=(self.replicated, self.batch_sharding, self.replicated),
            out_shardings=(self.replicated, self.replicated), donate_argnums=0)

    @property
    def num_shards(self) -> int:
        return int(self.mesh.shape[self.axis])

    def place_state(self, state: Any) -> Any:
        """The state replicated on every mesh device."""
        return self._replicate(state)

    def _replicate(self, tree: Any) -> Any:
        """``tree`` (the same on every process) as arrays replicated over the mesh. Across
        processes each one contributes its local copy (``device_put`` refuses committed arrays
        for devices of other processes); PRNG keys travel as their key data."""
        if jax.process_count() == 1:
            return jax.device_put(tree, self.replicated)

        def put(leaf):
            if isinstance(leaf, jax.Array) and not leaf.is_fully_addressable:
                return leaf                                   # already global
            if jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
                return jax.random.wrap_key_data(put(jax.random.key_data(leaf)),
                                                impl=jax.random.key_impl(leaf))
            return jax.make_array_from_process_local_data(self.replicated, jax.device_get(leaf))
        return jax.tree.map(put, tree)

    def local_batch_size(self, batch_size: int) -> int:
        if batch_size % self.num_shards:
            raise ValueError(f"batch size {batch_size} is not divisible by the {self.num_shards} "
                             f"devices of the '{self.axis}' axis")
        return batch_size // jax.process_count()

    def shard_batch(self, batch: Mapping[str, np.ndarray]) -> dict[str, jax.Array]:
        """This process's rows (B / num_processes, ...) -> global arrays (B, ...) split along axis."""
        return {name: jax.make_array_from_process_local_data(self.batch_sharding, np.asarray(value))
                for name, value in batch.items()}

    def train_step(self, state: Any, batch: Mapping[str, np.ndarray], key: jax.Array):
        rows = {np.shape(value)[0] for value in batch.values()}
        if len(rows) != 1:
            raise ValueError(f"batch fields disagree on the leading (window) size: {sorted(rows)}")
        self.local_batch_size(rows.pop() * jax.process_count())
        return self._sharded_step(state, self.shard_batch(batch), self._replicate(key))


def make_mesh(num_devices: int = -1, axis: str = "data") -> Mesh:
    """A 1-D mesh over the first ``num_devices`` global devices (-1: all of them)."""
    devices = jax.devices()
    if num_devices == -1:
        num_devices = len(devices)
    if not 1 <= num_devices <= len(devices):
        raise ValueError(f"train.sharding.num_devices={num_devices}, but {len(devices)} devices "
                         f"are visible ({devices[0].platform})")
    return Mesh(np.array(devices[:num_devices]), (axis,))


def initialize_distributed(config: ml_collections.ConfigDict) -> None:
    """Joins the multi-host job named by ``coordinator_address`` (no-op when it is empty)."""
    if not config.coordinator_address:
        return
    if not 0 <= config.process_id < config.num_processes:
        raise ValueError(f"train.sharding.process_id={config.process_id} is outside "
                         f"[0, num_processes={config.num_processes})")
    try:
        jax.config.update("jax_cpu_collectives_implementation", config.cpu_collectives)
    except ValueError as error:
        raise ValueError(f"train.sharding.cpu_collectives='{config.cpu_collectives}': {error}") from None
    jax.distributed.initialize(coordinator_address=config.coordinator_address,
                               num_processes=config.num_processes, process_id=config.process_id)


def make_learner(train_step: TrainStep,
                 config: ml_collections.ConfigDict | Mapping | None = None) -> Learner:
    """The learner for ``train.sharding``: plain (num_devices 0) or data-parallel over a mesh."""
    config = merge_config(default_config(), config, "train.sharding")
    initialize_distributed(config)
    if config.num_devices == 0:
        if config.coordinator_address:
            raise ValueError("train.sharding.coordinator_address is set but num_devices=0: "
                             "a multi-host job needs a mesh (num_devices=-1)")
        return Learner(train_step)
    return DataParallelLearner(train_step, make_mesh(config.num_devices, config.axis), config.axis)
