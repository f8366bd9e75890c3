"""Orbax checkpoints of the whole training state: agent pytree + host state, validated on restore.

A checkpoint step directory holds three orbax items written together:
  ``agent``     the agent pytree's non-empty array leaves as a nested dict named by their paths
                (``actor/params/...``, ``critic/opt_state/0/mu/...``), so plain Orbax
                (``ocp.StandardCheckpointer().restore(step_dir / "agent")``) restores it named;
  ``host``      the host state's non-empty numpy arrays (replay storage, ...);
                (orbax refuses empty items: an item without arrays is left out, and
                zero-size arrays live in the manifest alone);
  ``manifest``  JSON: each agent leaf's path, name, shape, dtype and CRC-32; the host state's
                structure, its arrays' shapes, dtypes and CRC-32s, and its scalar/string values;
                the caller's ``info`` (JSON, e.g. what the agent observes).
Everything is arrays, numbers and strings: nothing read back is unpickled or executed.
Saves are synchronous and atomic: orbax writes into ``<step>.orbax-checkpoint-tmp*`` and renames it
to ``<step>`` only once everything is written; older checkpoints beyond ``max_to_keep`` are deleted
only after that rename, and leftover tmp directories of interrupted saves are removed when a
``Checkpointer`` opens the directory; a save that fails raises :class:`CheckpointWriteError` naming
the directory and the error. A symbolic link in the directory is refused by name when it opens, so
neither restore nor the cleanup of old checkpoints ever follows one. Restore compares the stored
manifest with the caller's template and the data with its checksums, and raises
:class:`CheckpointError` naming the first mismatching leaf path. Restoring the latest checkpoint falls back to the newest valid one when newer
ones are corrupt or truncated (:class:`CorruptCheckpointError`): each skipped one is named in a
one-line warning on stderr and moved to ``<directory>_corrupt/<step>`` (once a valid one is found),
so later saves can reuse its step; a template mismatch or another format is never skipped (every
checkpoint of a run has the same tree and format).
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sys
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp

from jax_interp_drive.config import flatten_named

FORMAT_VERSION = 2   # 1: agent leaves keyed by index and the environment pickled (refused)
_ITEMS = ("agent", "host", "manifest")
_JSON_SCALARS = (bool, int, float, str, type(None))


class CheckpointError(ValueError):
    """A checkpoint is missing, corrupt, truncated, of another format, or does not match the
    restore template."""


class CorruptCheckpointError(CheckpointError):
    """A checkpoint's files are damaged: unreadable, truncated, or failing a checksum."""


class CheckpointWriteError(CheckpointError):
    """A checkpoint could not be written (the checkpoints already complete are untouched)."""


class Checkpointer:
    """Saves and restores ``(step, agent_state, host_state)`` under ``directory``.

    ``read_only=True`` opens an existing directory for restoring alone: nothing is created,
    cleaned up or moved there (a corrupt checkpoint is skipped with its warning, not moved).
    """

    def __init__(self, directory: str | Path, max_to_keep: int = 3, read_only: bool = False):
        if not isinstance(max_to_keep, int) or max_to_keep < 1:
            raise ValueError(f"max_to_keep must be a positive int, got {max_to_keep!r}")
        self.directory = Path(directory).absolute()
        self.read_only = read_only
        if read_only and not self.directory.is_dir():
            raise CheckpointError(f"no checkpoint directory {self.directory}")
        entries = list(self.directory.iterdir()) if self.directory.is_dir() else []
        links = sorted(p.name for p in entries if p.is_symlink())
        if links:      # orbax would read a link as a step and its cleanup would delete through it
            raise CheckpointError(f"{self.directory / links[0]} is a symbolic link: a checkpoint directory "
                                  f"holds step directories only (links are never followed); remove it")
        options = ocp.CheckpointManagerOptions(
            max_to_keep=None if read_only else max_to_keep,     # read-only: orbax's own settings
            save_interval_steps=0 if read_only else 1,
            enable_async_checkpointing=False,
            cleanup_tmp_directories=not read_only,
            create=not read_only,
            read_only=read_only,
        )
        with _without_read_only_notice():
            self._manager = ocp.CheckpointManager(self.directory, options=options, item_names=_ITEMS)

    def latest_step(self) -> int | None:
        """The newest complete checkpoint's step, or None if there is none."""
        return self._manager.latest_step()

    def all_steps(self) -> list[int]:
        """Steps of all complete checkpoints, oldest first."""
        return sorted(self._manager.all_steps())

    def save(self, step: int, agent_state: Any, host_state: Mapping[str, Any],
             info: Mapping[str, Any] | None = None) -> None:
        """Writes a checkpoint for ``step`` and returns once it is complete on disk.

        Args:
          step: non-negative training step, greater than every existing checkpoint's step.
          agent_state: a pytree of jax/numpy arrays (e.g. the AgentState with its optimizer
            states); its leaves are stored under their path names (``actor/params/...``).
          host_state: nested dict (str keys) of numpy arrays, ints, floats, bools, strings, None.
          info: JSON-serialisable facts about the checkpoint (read back by :meth:`restore`).

        Raises:
          ValueError: a step not above the latest checkpoint's, a typed PRNG key leaf, two leaves
            with the same name, or an unsupported host_state value (named by its path).
          CheckpointWriteError: the write failed (one line: the directory and the error).
        """
        if self.read_only:
            raise ValueError(f"{self.directory} was opened read-only")
        if not isinstance(step, int | np.integer) or isinstance(step, bool) or step < 0:
            raise ValueError(f"checkpoint step must be a non-negative int, got {step!r}")
        step = int(step)
        latest = self._manager.latest_step()
        if latest is not None and step <= latest:  # orbax would silently skip this save
            raise ValueError(f"a checkpoint for step {latest} >= {step} already exists in {self.directory}")
        agent_arrays, agent_manifest = {}, []
        for path, leaf in jax.tree_util.tree_flatten_with_path(agent_state)[0]:
            if isinstance(leaf, jax.Array) and jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.prng_key):
                raise ValueError(
                    f"agent leaf {jax.tree_util.keystr(path)} is a typed PRNG key: checkpoint "
                    "jax.random.key_data(key) and rebuild it with jax.random.wrap_key_data"
                )
            array = np.asarray(jax.device_get(leaf))
            name = leaf_name(path)
            agent_manifest.append({"path": jax.tree_util.keystr(path), "key": name, **_array_entry(array)})
            if array.size:
                _insert(agent_arrays, name, array)
        host_arrays: dict[str, np.ndarray] = {}
        host_manifest = _encode_host(host_state, "host_state", host_arrays)
        manifest = {"format": FORMAT_VERSION, "step": step, "agent": agent_manifest, "host": host_manifest,
                    "info": dict(info or {})}
        items = {"manifest": ocp.args.JsonSave(manifest)}
        if agent_arrays:  # orbax refuses empty items
            items["agent"] = ocp.args.StandardSave(agent_arrays)
        if host_arrays:
            items["host"] = ocp.args.StandardSave(host_arrays)
        try:
            saved = self._manager.save(step, args=ocp.args.Composite(**items))
            self._manager.wait_until_finished()
        except Exception as error:      # a full disk, a read-only or vanished directory, ...
            raise CheckpointWriteError(
                f"cannot write checkpoint step {step} in {self.directory}: {type(error).__name__}: "
                f"{_first_line(error)} (the latest complete checkpoint: step {latest})") from error
        if not saved:
            raise RuntimeError(f"orbax declined to save step {step} in {self.directory}")

    def restore(self, agent_template: Any, step: int | None = None, host: bool = True
                ) -> tuple[int, Any, dict[str, Any]]:
        """Loads checkpoint ``step`` (default: the newest valid one) into ``agent_template``'s structure.

        Args:
          agent_template: a pytree with the expected structure, shapes and dtypes (e.g. a freshly
            initialised agent state, or its ``jax.eval_shape``); its leaf types decide the restored
            types (jax.Array leaves come back as jax arrays on the default device, numpy leaves as
            numpy). A callable is called with the checkpoint's ``info`` and returns the template.
          step: a given step is restored or raises; ``None`` tries the newest first and skips
            (warning, moving it aside unless read-only) each corrupt one.
          host: False restores the agent alone (the host item is not read; ``{}`` is returned).

        Returns:
          ``(step, agent_state, host_state)``.

        Raises:
          CheckpointError: no (valid) checkpoint, a corrupt or truncated ``step``, another format,
            or a tree structure, shape or dtype that differs from the template (the message names
            the leaf).
        """
        steps = self.all_steps()
        if step is not None:
            if step not in steps:
                raise CheckpointError(f"no checkpoint for step {step} in {self.directory} (have {steps})")
            return self._restore_step(agent_template, step, host)
        if not steps:
            raise CheckpointError(f"no checkpoint found in {self.directory}")
        skipped: list[tuple[int, CorruptCheckpointError]] = []
        for candidate in reversed(steps):
            try:
                restored = self._restore_step(agent_template, candidate, host)
            except CorruptCheckpointError as error:
                skipped.append((candidate, error))
                continue
            for bad, error in skipped:   # moved aside only once a valid one is found
                moved = ""
                if not self.read_only:
                    aside = self.directory.with_name(self.directory.name + "_corrupt") / str(bad)
                    aside.parent.mkdir(exist_ok=True)
                    if aside.is_symlink():          # never delete or move through a link
                        aside.unlink()
                    shutil.rmtree(aside, ignore_errors=True)
                    shutil.move(self.directory / str(bad), aside)
                    moved = f"; moved step {bad} to {aside}"
                print(f"warning: skipped corrupt checkpoint step {bad} ({_first_line(error)}); "
                      f"restored step {candidate} instead{moved}", file=sys.stderr, flush=True)
            if skipped and not self.read_only:
                self._manager.reload()
            return restored
        newest, error = skipped[0]
        raise CorruptCheckpointError(f"no valid checkpoint in {self.directory} (steps {steps} are all "
                                     f"corrupt); the newest: {error}") from error

    def _restore_step(self, agent_template: Any, step: int, host: bool) -> tuple[int, Any, dict[str, Any]]:
        where = f"checkpoint step {step} in {self.directory}"
        try:
            manifest = self._manager.restore(step, args=ocp.args.Composite(manifest=ocp.args.JsonRestore()))[
                "manifest"
            ]
        except Exception as error:  # orbax/tensorstore raise many types for damaged files
            raise CorruptCheckpointError(
                f"{where} is corrupt or truncated: cannot read its manifest ({_first_line(error)})"
            ) from error
        if not isinstance(manifest, Mapping) or "format" not in manifest:
            raise CorruptCheckpointError(f"{where} has no valid manifest (format {FORMAT_VERSION} expected)")
        if manifest["format"] != FORMAT_VERSION:   # never skipped: every checkpoint of the run has it
            raise CheckpointError(
                f"{where} is in checkpoint format {manifest['format']!r}, this code reads format "
                f"{FORMAT_VERSION} only: format 1 stored the environment as a pickle, which would run "
                f"code from the run directory, so it is not restored (start a new run)")
        if callable(agent_template):
            agent_template = agent_template(manifest["info"])
        template_leaves, treedef = jax.tree_util.tree_flatten_with_path(agent_template)
        _check_template(manifest["agent"], template_leaves, where)
        restore_args = {}
        if any(_size(entry) for entry in manifest["agent"]):
            restore_args["agent"] = ocp.args.StandardRestore()
        if host and _host_array_entries(manifest["host"]):
            restore_args["host"] = ocp.args.StandardRestore()
        try:
            restored = {}
            if restore_args:
                restored = self._manager.restore(step, args=ocp.args.Composite(**restore_args))
        except Exception as error:
            raise CorruptCheckpointError(f"{where} is corrupt or truncated: {_first_line(error)}") from error
        agent_arrays = flatten_named(restored.get("agent") or {})  # inverse of _insert
        host_arrays = restored.get("host") or {}
        agent_leaves = []
        for entry, (_, template_leaf) in zip(manifest["agent"], template_leaves, strict=True):
            array = _verified_array(entry, agent_arrays, f"{where}: agent leaf {entry['path']}")
            agent_leaves.append(_like(template_leaf, array))
        host_state = _decode_host(manifest["host"], host_arrays, where) if host else {}
        return step, jax.tree_util.tree_unflatten(treedef, agent_leaves), host_state

    def close(self) -> None:
        """Releases the orbax manager."""
        self._manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


@contextlib.contextmanager
def _without_read_only_notice():
    """Drops orbax's "Given directory is read only" warning, logged whenever a read-only manager
    opens (a policy loads); every other message passes."""
    def keep(record: logging.LogRecord) -> bool:
        return not str(record.msg).startswith("Given directory is read only")

    logger = logging.getLogger("absl")
    logger.addFilter(keep)
    try:
        yield
    finally:
        logger.removeFilter(keep)


def leaf_name(path: tuple) -> str:
    """A pytree leaf's path as the ``/``-joined name it is stored under, e.g. ``actor/params/
    params/Dense_0/kernel`` (attribute, dict key or sequence index per level)."""
    parts = []
    for entry in path:
        part = next((str(getattr(entry, field)) for field in ("name", "key", "idx")
                     if hasattr(entry, field)), str(entry))
        if not part or "/" in part:
            raise ValueError(f"agent leaf {jax.tree_util.keystr(path)} has a path entry {part!r} "
                             "that cannot name a stored array (empty or containing '/')")
        parts.append(part)
    if not parts:
        raise ValueError("agent_state must be a container of arrays, not a single array")
    return "/".join(parts)


def _insert(tree: dict, name: str, array: np.ndarray) -> None:
    """Puts ``array`` at the nested position ``name`` (``a/b/c``) of ``tree``."""
    *parents, last = name.split("/")
    node = tree
    for part in parents:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ValueError(f"agent leaf name {name} runs through another leaf")
    if last in node:
        raise ValueError(f"two agent leaves are named {name}")
    node[last] = array


def _array_entry(array: np.ndarray) -> dict[str, Any]:
    """Manifest entry for one array: shape, dtype and a CRC-32 of its bytes."""
    flat_bytes = np.ascontiguousarray(array).reshape(-1).view(np.uint8)  # no copy if contiguous
    return {
        "shape": list(array.shape),
        "dtype": array.dtype.name,
        "crc32": zlib.crc32(flat_bytes) if array.size else 0,
    }


def _size(entry: Mapping[str, Any]) -> int:
    return int(np.prod(entry["shape"], dtype=np.int64))


def _encode_host(value: Any, path: str, arrays: dict[str, np.ndarray]) -> dict[str, Any]:
    """Manifest node for a host value; non-empty arrays go to ``arrays`` under a fresh key."""
    if isinstance(value, Mapping):
        children = {}
        for key, child in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{path} has a non-string key {key!r}; host_state keys must be strings")
            children[key] = _encode_host(child, f"{path}['{key}']", arrays)
        return {"dict": children}
    if isinstance(value, np.ndarray | np.generic):
        array = np.asarray(value)
        if array.dtype.kind not in "biufc":
            raise ValueError(f"{path} has dtype {array.dtype}; only bool/int/float/complex arrays are saved")
        key = ""
        if array.size:
            key = f"array_{len(arrays):05d}"
            arrays[key] = array
        return {"array": key, "scalar": isinstance(value, np.generic), **_array_entry(array)}
    if isinstance(value, _JSON_SCALARS):
        return {"value": value}
    raise ValueError(
        f"{path} is a {type(value).__name__}; host_state holds numpy arrays, ints, floats, bools, "
        "strings, None and dicts of them (encode anything else as JSON text)"
    )


def _host_array_entries(node: Mapping[str, Any]) -> list[Mapping[str, Any]]:
    if "dict" in node:
        return [entry for child in node["dict"].values() for entry in _host_array_entries(child)]
    return [node] if node.get("array") else []


def _decode_host(
    node: Mapping[str, Any], arrays: Mapping[str, np.ndarray], where: str, path: str = "host_state"
) -> Any:
    if "dict" in node:
        return {
            key: _decode_host(child, arrays, where, f"{path}['{key}']") for key, child in node["dict"].items()
        }
    if "array" in node:
        array = _verified_array(dict(node, key=node["array"]), arrays, f"{where}: {path}")
        return array[()] if node["scalar"] else array
    return node["value"]


def _verified_array(entry: Mapping[str, Any], arrays: Mapping[str, np.ndarray], what: str) -> np.ndarray:
    """The stored array for a manifest entry, checked against its shape, dtype and checksum."""
    shape, dtype = tuple(entry["shape"]), _dtype(entry["dtype"])
    if not _size(entry):
        return np.zeros(shape, dtype)
    if entry["key"] not in arrays:
        raise CorruptCheckpointError(f"{what} is missing from the stored arrays (truncated checkpoint)")
    array = np.asarray(arrays[entry["key"]])
    if array.shape != shape or array.dtype != dtype:
        raise CorruptCheckpointError(
            f"{what} is stored as {array.dtype}{list(array.shape)}, manifest says {dtype}{list(shape)}"
        )
    if _array_entry(array)["crc32"] != entry["crc32"]:
        raise CorruptCheckpointError(f"{what} fails its checksum: the checkpoint is corrupt")
    return array


def _check_template(entries: list[Mapping[str, Any]], template_leaves: list, where: str) -> None:
    """Raises naming the first leaf path whose presence, shape or dtype differs from the template."""
    stored_paths = [entry["path"] for entry in entries]
    template_paths = [jax.tree_util.keystr(path) for path, _ in template_leaves]
    if stored_paths != template_paths:
        missing = [path for path in template_paths if path not in stored_paths]
        unexpected = [path for path in stored_paths if path not in template_paths]
        raise CheckpointError(
            f"{where} has another tree structure than the template: template leaves missing from the "
            f"checkpoint {missing[:5]}, checkpoint leaves not in the template {unexpected[:5]}"
            + ("" if missing or unexpected else " (same leaves in another order)")
        )
    for entry, (path, leaf) in zip(entries, template_leaves, strict=True):
        shape, dtype = tuple(np.shape(leaf)), _dtype(_leaf_dtype(leaf))
        if tuple(entry["shape"]) != shape or _dtype(entry["dtype"]) != dtype:
            raise CheckpointError(
                f"{where}: leaf {jax.tree_util.keystr(path)} is {entry['dtype']}{entry['shape']} "
                f"in the checkpoint but {dtype}{list(shape)} in the template (another config?)"
            )


def _first_line(error: Exception) -> str:
    """An error's message cut to its first line (orbax/tensorstore errors span many)."""
    return str(error).strip().splitlines()[0][:300] if str(error).strip() else type(error).__name__


def _dtype(name: Any) -> np.dtype:
    """A numpy dtype from its name, including JAX's extra types (bfloat16, ...)."""
    return jax.numpy.dtype(name)


def _leaf_dtype(leaf: Any) -> np.dtype:
    return leaf.dtype if hasattr(leaf, "dtype") else np.asarray(leaf).dtype


def _like(template_leaf: Any, array: np.ndarray) -> Any:
    """``array`` as the template leaf's kind: jax array, numpy array/scalar, or Python scalar."""
    if isinstance(template_leaf, jax.Array | jax.ShapeDtypeStruct):
        return jax.numpy.asarray(array)
    if isinstance(template_leaf, np.generic):
        return array[()]
    if isinstance(template_leaf, bool | int | float | complex):
        return array.item()
    return array
