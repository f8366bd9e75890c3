"""Host-side sequence replay: a numpy ring buffer of time steps sampled as fixed-length windows.

Step convention (CONTRIBUTING.md): step ``t`` holds the observation ``o_t`` (one uint8 image per
observation name), ``action[t]`` — the float32 action that *led to* ``o_t`` (zeros where
``is_first[t]``), ``reward[t]`` — the float32 reward of that transition (0 where ``is_first[t]``),
and the bool flags ``is_first`` (``o_t`` starts an episode), ``is_terminal`` (true terminal, no
bootstrap) and ``is_truncated`` (time limit, bootstrap through it).

Each step is stored once, in preallocated per-field arrays of shape ``(capacity, ...)``. A window
of ``seq_len`` consecutive steps is the contiguous slice ``storage[s:s + seq_len]`` (a view, no
per-window copy); ``sample`` copies ``batch_size`` such views into ``(B, seq_len, ...)`` batch
arrays (fresh ones the caller owns, or a previous batch passed as ``out``). A window never spans
the ring's write head (it would join the newest steps to the oldest) and never wraps around the
end of the storage arrays, so the ``seq_len - 1`` steps at the physical start of the storage
never end a window: a bias of ``(seq_len - 1) / capacity`` (1e-4 at the defaults) in exchange
for storing each step once. Windows may cross episode boundaries; ``add`` enforces that the
step after a terminal or truncated step has ``is_first`` set, so ``is_first`` always marks where
a window changes episode.

With ``terminal_fraction > 0`` that share of each batch's windows (rounded, at random rows) is
drawn instead among the windows that hold a terminal step (a collision, a completed route or
leaving the lane) in their last ``terminal_span`` steps, the steps whose rewards the agent's
transitions read; the rest stay uniform. The terminal transitions are the only ones whose value
is not bootstrapped; no importance weight corrects the oversampling. At 0 (the default) sampling
draws exactly the same numbers as without it. With ``terminal_reward_below`` set only the terminal
steps whose reward is below it count (the collisions, where the reward carries the collision
cost).

Optional scalar side fields (``side_fields``, e.g. ``{"policy_version": np.int32}``) are stored
and sampled like the reward: one value per step, ``(B, L)`` in a batch. An actor run keeps one
replay shard per actor behind one sampler (:class:`ActorReplay`).
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from typing import Any

import ml_collections
import numpy as np

STEP_FLAGS = ("is_first", "is_terminal", "is_truncated")   # the bool flags of every stored step
RESERVED_KEYS = ("action", "reward", *STEP_FLAGS)
# Per-step side fields of the replay (bookkeeping, not training inputs): the policy version (train
# steps done when the acting parameters were copied) and, in an actor run, the actor of the step.
SIDE_FIELDS = {"policy_version": np.int32, "actor": np.int16}


def default_config() -> ml_collections.ConfigDict:
    """Paper defaults: 1e5 stored steps, windows drawn uniformly (no terminal oversampling).

    ``terminal_collisions_only`` restricts ``terminal_fraction`` to the windows ending near a
    collision (a terminal reward below half the collision cost, ``collector.terminal_sampling``).
    """
    return ml_collections.ConfigDict({"capacity": 100_000, "terminal_fraction": 0.0,
                                      "terminal_collisions_only": False})


def collision_threshold(r_collision: float) -> float:
    """The reward below which a terminal step is a collision: −r_collision / 2 (the collision
    cost outweighs what one step can otherwise earn or lose)."""
    return -0.5 * float(r_collision)


def available_memory_bytes() -> int:
    """Bytes of memory available to new allocations (psutil if installed, else os.sysconf)."""
    try:
        import psutil
    except ImportError:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    return int(psutil.virtual_memory().available)


class SequenceReplay:
    """Uniform replay of ``seq_len``-step windows over a ring buffer of single steps."""

    def __init__(
        self,
        capacity: int,
        seq_len: int,
        observation_spec: Mapping[str, tuple[int, ...]],
        action_dim: int,
        seed: int | np.random.Generator,
        side_fields: Mapping[str, Any] | None = None,
        observation_dtypes: Mapping[str, Any] | None = None,
        terminal_fraction: float = 0.0,
        terminal_span: int = 1,
        terminal_reward_below: float | None = None,
    ):
        """Allocates the storage after checking that it fits in available memory.

        Args:
          capacity: number of steps stored; the oldest are overwritten beyond it.
          seq_len: window length T+1 returned by ``sample``.
          observation_spec: observation name -> shape, e.g. ``{"camera": (64, 64, 3)}`` (uint8
            images unless ``observation_dtypes`` says otherwise).
          action_dim: size A of the float32 action vector.
          seed: an int seed or a numpy ``Generator`` (used directly, not copied).
          side_fields: extra per-step scalar fields, name -> numeric numpy dtype (e.g. the
            policy version that produced the step); ``add`` then requires them.
          observation_dtypes: observation name -> numpy dtype where it is not uint8 (e.g. the
            float32 privileged ``state`` vector).
          terminal_fraction: share in [0, 1] of each batch drawn among the windows with a terminal
            step in their last ``terminal_span`` steps (module docstring).
          terminal_span: in [1, seq_len]; the agent's ``sac_transitions + n_step - 1``.
          terminal_reward_below: where set, only terminal steps with a reward below it count
            for ``terminal_fraction`` (e.g. ``-r_collision / 2``: the collisions); None: all.

        Raises:
          ValueError: a non-positive size, a terminal fraction outside [0, 1] or span outside
            [1, seq_len], ``capacity < seq_len``, or a bad observation name/shape.
          MemoryError: the storage would not fit; states the bytes needed and available.
        """
        if not isinstance(seq_len, int | np.integer) or seq_len < 1:
            raise ValueError(f"seq_len must be a positive int, got {seq_len!r}")
        if not isinstance(capacity, int | np.integer) or capacity < seq_len:
            raise ValueError(f"capacity must be an int >= seq_len={seq_len}, got {capacity!r}")
        if not isinstance(action_dim, int | np.integer) or action_dim < 1:
            raise ValueError(f"action_dim must be a positive int, got {action_dim!r}")
        if not observation_spec:
            raise ValueError("observation_spec must name at least one observation")
        if not 0.0 <= terminal_fraction <= 1.0:
            raise ValueError(f"replay.terminal_fraction must be in [0, 1], got {terminal_fraction!r}")
        if not isinstance(terminal_span, int | np.integer) or not 1 <= terminal_span <= seq_len:
            raise ValueError(f"terminal_span must be an int in [1, seq_len={seq_len}], got {terminal_span!r}")
        if terminal_reward_below is not None and not np.isfinite(terminal_reward_below):
            raise ValueError(f"terminal_reward_below must be a finite float or None, got {terminal_reward_below!r}")
        self.terminal_fraction = float(terminal_fraction)
        self.terminal_span = int(terminal_span)
        self.terminal_reward_below = None if terminal_reward_below is None else float(terminal_reward_below)
        self.capacity = int(capacity)
        self.seq_len = int(seq_len)
        self.action_dim = int(action_dim)
        self.observation_spec = {name: _image_shape(name, shape) for name, shape in observation_spec.items()}
        # field name -> (per-step shape, dtype)
        dtypes = dict(observation_dtypes or {})
        unknown = sorted(set(dtypes) - set(self.observation_spec))
        if unknown:
            raise ValueError(f"observation_dtypes names {unknown}, not in observation_spec {sorted(self.observation_spec)}")
        self._fields: dict[str, tuple[tuple[int, ...], np.dtype]] = {
            name: (shape, np.dtype(dtypes.get(name, np.uint8))) for name, shape in self.observation_spec.items()
        }
        self._fields["action"] = ((self.action_dim,), np.dtype(np.float32))
        self._fields["reward"] = ((), np.dtype(np.float32))
        for flag in STEP_FLAGS:
            self._fields[flag] = ((), np.dtype(np.bool_))
        self.side_fields = {}
        for name, dtype in (side_fields or {}).items():
            if name in self._fields:
                raise ValueError(f"side field '{name}' clashes with a replay field {sorted(self._fields)}")
            dtype = np.dtype(dtype)
            if dtype.kind not in "iuf":
                raise ValueError(f"side field '{name}' needs a numeric dtype, got {dtype}")
            self.side_fields[name] = dtype
            self._fields[name] = ((), dtype)
        needed = self.nbytes
        available = available_memory_bytes()
        if needed > available:
            raise MemoryError(
                f"SequenceReplay(capacity={self.capacity}) needs {needed} bytes "
                f"({needed / 2**30:.2f} GiB) but only {available} bytes "
                f"({available / 2**30:.2f} GiB) are available; lower replay.capacity"
            )
        # np.zeros maps pages lazily: memory is committed as steps are written.
        self._storage = {
            key: np.zeros((self.capacity, *shape), dtype) for key, (shape, dtype) in self._fields.items()
        }
        self._rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self._size = 0  # number of valid stored steps
        self._head = 0  # index the next step is written to

    @property
    def nbytes(self) -> int:
        """Bytes of the storage arrays at full capacity."""
        per_step = sum(
            int(np.prod(shape, dtype=np.int64)) * dtype.itemsize for shape, dtype in self._fields.values()
        )
        return self.capacity * per_step

    def __len__(self) -> int:
        """Number of steps currently stored."""
        return self._size

    def add(self, step: Mapping[str, Any]) -> None:
        """Stores one time step (see the module docstring for the convention).

        Arrays must have the exact dtype and shape of the spec (nothing is cast); ``reward`` may
        also be a Python float and the flags Python bools.

        Raises:
          ValueError: a missing/unexpected key, a wrong dtype/shape, a non-finite action/reward,
            or a step that breaks the convention (non-zero action/reward on a first step, or an
            episode continuing after a terminal/truncated step or at the very first add).
        """
        missing = [key for key in self._fields if key not in step]
        unexpected = [key for key in step if key not in self._fields]
        if missing or unexpected:
            raise ValueError(f"replay step keys mismatch: missing {missing}, unexpected {unexpected}")
        values = {key: self._checked_value(key, step[key]) for key in self._fields}
        if not (np.all(np.isfinite(values["action"])) and np.isfinite(values["reward"])):
            raise ValueError(f"non-finite action {values['action']} or reward {values['reward']}")
        if values["is_first"]:
            if np.any(values["action"] != 0) or values["reward"] != 0:
                raise ValueError("a step with is_first=True must have a zero action and zero reward")
        elif self._size == 0:
            raise ValueError("the first step added to an empty replay must have is_first=True")
        else:
            last = (self._head - 1) % self.capacity
            if self._storage["is_terminal"][last] or self._storage["is_truncated"][last]:
                raise ValueError("the step after a terminal or truncated step must have is_first=True")
        for key, value in values.items():
            self._storage[key][self._head] = value
        self._head = (self._head + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def can_sample(self) -> bool:
        """Whether at least one complete window is stored."""
        return self._num_windows()[0] > 0

    def sample(self, batch_size: int, out: dict[str, np.ndarray] | None = None) -> dict[str, np.ndarray]:
        """Draws ``batch_size`` windows uniformly (with replacement) over all valid windows.

        Args:
          batch_size: number of windows B.
          out: optionally a previous batch of the same shapes to overwrite in place (about 1.7x
            faster: no fresh pages); only pass it once that batch is no longer in use.

        Returns:
          Arrays ``(B, seq_len, ...)``: images uint8 ``(B, L, H, W, C)``, ``action`` float32
          ``(B, L, A)``, ``reward`` float32 ``(B, L)``, flags bool ``(B, L)``; fresh unless ``out``.
        """
        if not isinstance(batch_size, int | np.integer) or batch_size < 1:
            raise ValueError(f"batch_size must be a positive int, got {batch_size!r}")
        num_valid, excluded_start, num_excluded = self._num_windows()
        if num_valid <= 0:
            raise ValueError(f"cannot sample: {self._size} steps stored, a window needs {self.seq_len}")
        batch = self._batch_buffers(batch_size) if out is None else self._checked_out(batch_size, out)
        starts = self._rng.integers(0, num_valid, size=batch_size)  # (B,)
        starts[starts >= excluded_start] += num_excluded  # skip windows spanning the write head
        num_terminal = round(self.terminal_fraction * batch_size)
        if num_terminal:
            candidates = self._terminal_window_starts(excluded_start, num_excluded)
            if candidates.size:
                rows = self._rng.choice(batch_size, size=num_terminal, replace=False)
                starts[rows] = candidates[self._rng.integers(0, candidates.size, size=num_terminal)]
        for key, array in self._storage.items():
            target = batch[key]  # (B, L, ...)
            for row, start in enumerate(starts.tolist()):
                target[row] = array[start : start + self.seq_len]  # a window view, copied once
        return batch

    def state_dict(self) -> dict[str, Any]:
        """Everything needed for an exact restore, including the sampling rng state.

        ``data`` holds views of the stored steps (no copy): save them before adding more steps.
        Values are numpy arrays, ints and JSON strings.
        """
        return {
            "capacity": self.capacity,
            "seq_len": self.seq_len,
            "action_dim": self.action_dim,
            "observation_spec": json.dumps({k: list(dims) for k, dims in self.observation_spec.items()}),
            "size": self._size,
            "head": self._head,
            "rng_state": json.dumps(self._rng.bit_generator.state),
            "data": {key: array[: self._size] for key, array in self._storage.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a ``state_dict()`` exactly (storage, write position and rng state).

        Raises:
          ValueError: naming the first entry whose value or shape differs from this replay's
            configuration, or a missing entry.
        """
        missing = sorted(set(self.state_dict()) - set(state))
        if missing:
            raise ValueError(f"replay state is missing entries {missing}")
        for key in ("capacity", "seq_len", "action_dim"):
            own = getattr(self, key)
            if int(state[key]) != own:
                raise ValueError(f"replay state '{key}' is {state[key]}, this replay has {own}")
        spec = {name: tuple(shape) for name, shape in json.loads(str(state["observation_spec"])).items()}
        if spec != self.observation_spec:
            raise ValueError(f"replay state observation_spec {spec} != this replay's {self.observation_spec}")
        size, head = int(state["size"]), int(state["head"])
        consistent = head == size if size < self.capacity else 0 <= head < self.capacity
        if not (0 <= size <= self.capacity and consistent):
            raise ValueError(
                f"replay state has inconsistent size={size}, head={head} for capacity {self.capacity}"
            )
        data = state["data"]
        if set(data) != set(self._fields):
            raise ValueError(f"replay state data has fields {sorted(data)}, expected {sorted(self._fields)}")
        for key, (shape, dtype) in self._fields.items():
            array = np.asarray(data[key])
            if array.shape != (size, *shape) or array.dtype != dtype:
                raise ValueError(
                    f"replay state data['{key}'] is {array.dtype}{list(array.shape)}, "
                    f"expected {dtype}{[size, *shape]}"
                )
        rng_state = json.loads(str(state["rng_state"]))
        if rng_state.get("bit_generator") != self._rng.bit_generator.state["bit_generator"]:
            raise ValueError(
                f"replay state rng is {rng_state.get('bit_generator')}, "
                f"this replay uses {self._rng.bit_generator.state['bit_generator']}"
            )
        for key in self._fields:
            self._storage[key][:size] = data[key]
            self._storage[key][size:] = 0
        self._size, self._head = size, head
        self._rng.bit_generator.state = rng_state

    def _batch_buffers(self, batch_size: int) -> dict[str, np.ndarray]:
        return {
            key: np.empty((batch_size, self.seq_len, *shape), dtype)
            for key, (shape, dtype) in self._fields.items()
        }

    def _checked_out(self, batch_size: int, out: Mapping[str, np.ndarray]) -> Mapping[str, np.ndarray]:
        """Returns ``out`` if it matches a batch of ``batch_size`` windows, else raises naming the field."""
        if set(out) != set(self._fields):
            raise ValueError(f"sample out= has fields {sorted(out)}, expected {sorted(self._fields)}")
        for key, (shape, dtype) in self._fields.items():
            expected = (batch_size, self.seq_len, *shape)
            if not isinstance(out[key], np.ndarray) or out[key].shape != expected or out[key].dtype != dtype:
                raise ValueError(f"sample out['{key}'] must be a {dtype} array of shape {expected}")
        return out

    def _checked_value(self, key: str, value: Any) -> np.ndarray:
        """Returns ``value`` as an array of the field's exact dtype/shape, or raises naming ``key``."""
        shape, dtype = self._fields[key]
        if (key == "reward" or key in self.side_fields) and isinstance(value, float | int) \
                and not isinstance(value, bool):
            return np.asarray(value, dtype)
        if key in STEP_FLAGS and isinstance(value, bool):
            return np.asarray(value)
        if not isinstance(value, np.ndarray | np.generic):
            raise ValueError(f"replay step '{key}' must be a numpy {dtype} array, got {type(value).__name__}")
        if value.dtype != dtype or value.shape != shape:
            raise ValueError(
                f"replay step '{key}' is {value.dtype}{list(value.shape)}, expected {dtype}{list(shape)}"
            )
        return np.asarray(value)

    def _terminal_window_starts(self, excluded_start: int, num_excluded: int) -> np.ndarray:
        """Starts of the valid windows whose last ``terminal_span`` steps hold a terminal step
        (below ``terminal_reward_below`` where set; a window with two such terminals is listed
        twice)."""
        is_terminal = self._storage["is_terminal"][: self._size]  # (size,)
        if self.terminal_reward_below is not None:
            is_terminal = is_terminal & (self._storage["reward"][: self._size] < self.terminal_reward_below)
        terminals = np.flatnonzero(is_terminal)  # (N,)
        offsets = np.arange(self.seq_len - self.terminal_span, self.seq_len)  # terminal's index in the window
        starts = (terminals[:, None] - offsets[None, :]).ravel()  # (N * span,)
        valid = (starts >= 0) & (starts <= self._size - self.seq_len)
        valid &= ~((starts >= excluded_start) & (starts < excluded_start + num_excluded))
        return starts[valid]

    def _num_windows(self) -> tuple[int, int, int]:
        """(valid window count, first excluded start, excluded count) for the current fill."""
        last_start = self._size - self.seq_len  # windows never wrap the physical array end
        excluded_start = max(0, self._head - self.seq_len + 1)
        excluded_end = min(self._head - 1, last_start)  # windows [s, s+L) containing head-1 and head
        num_excluded = max(0, excluded_end - excluded_start + 1)
        return last_start + 1 - num_excluded, excluded_start, num_excluded


class ActorReplay:
    """One :class:`SequenceReplay` shard per actor behind one uniform window sampler.

    ``capacity`` is split evenly. ``sample`` draws each row's shard with probability proportional
    to the shard's window count (``len − seq_len + 1``; once a shard wraps this overcounts by at
    most ``seq_len − 1`` windows, the same for every full shard), then the window inside it;
    each shard applies ``terminal_fraction`` to the rows it draws.
    """

    def __init__(self, num_actors: int, capacity: int, seq_len: int,
                 observation_spec: Mapping[str, tuple[int, ...]], action_dim: int,
                 seed: np.random.Generator, observation_dtypes: Mapping[str, Any] | None = None,
                 terminal_fraction: float = 0.0, terminal_span: int = 1,
                 terminal_reward_below: float | None = None):
        if capacity // num_actors < seq_len:
            raise ValueError(f"replay.capacity={capacity} split over {num_actors} actors leaves "
                             f"{capacity // num_actors} steps per shard, fewer than seq_len={seq_len}")
        self.seq_len = seq_len
        self._rng = seed
        self.shards = [SequenceReplay(capacity // num_actors, seq_len, observation_spec, action_dim,
                                      seed=np.random.default_rng(seed.integers(2**63)),
                                      side_fields=SIDE_FIELDS, observation_dtypes=observation_dtypes,
                                      terminal_fraction=terminal_fraction, terminal_span=terminal_span,
                                      terminal_reward_below=terminal_reward_below)
                       for _ in range(num_actors)]

    def __len__(self) -> int:
        return sum(len(shard) for shard in self.shards)

    def add(self, actor: int, step: Mapping[str, Any]) -> None:
        """Stores one step of ``actor`` (its ``actor`` field must match)."""
        if int(step["actor"]) != actor:
            raise ValueError(f"step of actor {int(step['actor'])} added to shard {actor}")
        self.shards[actor].add(step)

    def can_sample(self) -> bool:
        return any(shard.can_sample() for shard in self.shards)

    def sample(self, batch_size: int) -> dict[str, np.ndarray]:
        """``batch_size`` windows (B, seq_len, ...), each from one actor's shard, rows in random order."""
        eligible = [i for i, shard in enumerate(self.shards) if shard.can_sample()]
        if not eligible:
            raise ValueError(f"cannot sample: no shard holds a window of {self.seq_len} steps")
        weights = np.array([len(self.shards[i]) - self.seq_len + 1 for i in eligible], np.float64)
        owners = self._rng.choice(len(eligible), size=batch_size, p=weights / weights.sum())  # (B,)
        batch = None
        for position, shard_index in enumerate(eligible):
            rows = np.flatnonzero(owners == position)
            if rows.size == 0:
                continue
            part = self.shards[shard_index].sample(int(rows.size))
            if batch is None:
                batch = {key: np.empty((batch_size, *value.shape[1:]), value.dtype)
                         for key, value in part.items()}
            for key, value in part.items():
                batch[key][rows] = value
        return batch

    def state_dict(self) -> dict[str, Any]:
        return {"rng_state": json.dumps(self._rng.bit_generator.state),
                "shards": {str(i): shard.state_dict() for i, shard in enumerate(self.shards)}}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        shards = state["shards"]
        if len(shards) != len(self.shards):
            raise ValueError(f"replay state has {len(shards)} actor shards, this run has "
                             f"{len(self.shards)} actors (train.actors.num_actors)")
        for i, shard in enumerate(self.shards):
            shard.load_state_dict(shards[str(i)])
        self._rng.bit_generator.state = json.loads(str(state["rng_state"]))


def _image_shape(name: str, shape: Any) -> tuple[int, ...]:
    if name in RESERVED_KEYS:
        raise ValueError(f"observation name '{name}' clashes with a reserved replay key {RESERVED_KEYS}")
    shape = tuple(shape)
    if not shape or not all(isinstance(dim, int | np.integer) and dim > 0 for dim in shape):
        raise ValueError(f"observation '{name}' needs a shape of positive ints, got {shape}")
    return tuple(int(dim) for dim in shape)
