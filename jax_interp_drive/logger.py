"""Run directories, metrics (``metrics.jsonl`` + TensorBoard) and the training progress bar.

``metrics.jsonl`` holds one JSON object per ``MetricsLogger.write`` call:
``{"step": int, "wall_time": unix seconds, "<prefix>/<name>": value, ...}``. Integers stay
integers, other numbers are floats; non-finite values are written as the strings ``"nan"``,
``"inf"`` and ``"-inf"`` (standard JSON has no NaN; a null would hide which one it was) and
:func:`read_metrics` turns them back into floats. TensorBoard receives the same scalars.

A resumed run opens the logger with ``resume_step``, the step of the checkpoint it continues from:
lines of later steps (written after that checkpoint by the interrupted process) and a torn last
line are dropped from ``metrics.jsonl``, and TensorBoard is told to purge its events from
``resume_step + 1`` on, so the steps written again appear once.
"""

from __future__ import annotations

import contextlib
import datetime
import json
import math
import os
import sys
import time
from collections import defaultdict
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import tqdm
from tensorboardX import SummaryWriter

METRICS_FILE = "metrics.jsonl"
_NON_FINITE = {"nan": math.nan, "inf": math.inf, "-inf": -math.inf}
_RESERVED = ("step", "wall_time")


def make_run_dir(log_dir: str | Path, name: str) -> Path:
    """Creates and returns a new ``log_dir/<name>_<YYYYmmdd-HHMMSS>[_k]`` directory."""
    if not name or name in (".", "..") or os.sep in name or (os.altsep and os.altsep in name):
        raise ValueError(f"run name must be a plain directory name, got {name!r}")
    log_dir = Path(log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    base = f"{name}_{datetime.datetime.now().strftime('%Y%m%d-%H%M%S')}"
    for attempt in range(10_000):
        run_dir = log_dir / (base if attempt == 0 else f"{base}_{attempt}")
        try:
            run_dir.mkdir()
        except FileExistsError:
            continue
        return run_dir
    raise RuntimeError(f"could not create a unique run directory for {base!r} in {log_dir}")


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    """Parses a ``metrics.jsonl`` file (or a run directory containing one), non-finite values restored."""
    path = Path(path)
    if path.is_dir():
        path = path / METRICS_FILE
    records = []
    with path.open() as file:
        for line_number, line in enumerate(file, 1):
            try:
                record = json.loads(line)
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}:{line_number} is not a JSON line ({error})") from None
            records.append({key: _NON_FINITE.get(value, value) if isinstance(value, str) else value
                            for key, value in record.items()})
    return records


class MetricsLogger:
    """Appends scalar metrics to ``run_dir/metrics.jsonl`` and TensorBoard event files in ``run_dir``."""

    def __init__(self, run_dir: str | Path, resume_step: int | None = None):
        self.run_dir = Path(run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / METRICS_FILE
        if resume_step is not None and path.exists():
            _truncate_after(path, resume_step)
        self._file = path.open("a")
        self._writer = SummaryWriter(logdir=str(self.run_dir),
                                     purge_step=None if resume_step is None else resume_step + 1)
        self._closed = False

    def write(self, step: int, metrics: Mapping[str, Any], prefix: str = "") -> None:
        """Logs scalar ``metrics`` at ``step``; a ``prefix`` "eval" or "eval/" makes names "eval/<name>".

        Raises:
          ValueError: a bad step, an empty/reserved name, or a value that is not a real scalar.
        """
        if self._closed:
            raise ValueError(f"MetricsLogger for {self.run_dir} is closed")
        if isinstance(step, bool) or not isinstance(step, int | np.integer) or step < 0:
            raise ValueError(f"metrics step must be a non-negative int, got {step!r}")
        record: dict[str, Any] = {"step": int(step), "wall_time": time.time()}
        for name, value in metrics.items():
            if not isinstance(name, str) or not name:
                raise ValueError(f"metric names must be non-empty strings, got {name!r}")
            full_name = f"{prefix.rstrip('/')}/{name}" if prefix else name
            if full_name in _RESERVED:
                raise ValueError(f"metric name {full_name!r} is reserved for the record itself")
            record[full_name] = _scalar(full_name, value)
        self._file.write(json.dumps({key: _json_value(value) for key, value in record.items()}) + "\n")
        self._file.flush()
        for name, value in record.items():
            if name not in _RESERVED:
                self._writer.add_scalar(
                    name, float(value), global_step=record["step"], walltime=record["wall_time"]
                )

    def close(self) -> None:
        """Flushes and closes the files (idempotent)."""
        if not self._closed:
            self._file.close()
            self._writer.close()
            self._closed = True

    def __enter__(self) -> MetricsLogger:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


class RunLog:
    """A run's metric lines, opened by the first line written (a run that never logs leaves no
    file): a resumed or restarted run first drops the lines written after ``resume_step``
    (:class:`MetricsLogger`). Closing it and writing again appends."""

    def __init__(self, run_dir: str | Path, resume_step: int | None = None):
        self.run_dir, self.resume_step = Path(run_dir), resume_step
        self._logger: MetricsLogger | None = None

    def write(self, step: int, metrics: Mapping[str, Any], prefix: str = "") -> None:
        """:meth:`MetricsLogger.write`, opening the files first if needed."""
        if self._logger is None:
            self._logger = MetricsLogger(self.run_dir, resume_step=self.resume_step)
            self.resume_step = None
        self._logger.write(step, metrics, prefix=prefix)

    def close(self) -> None:
        """Flushes and closes the files (idempotent)."""
        if self._logger is not None:
            self._logger.close()
            self._logger = None


def _truncate_after(path: Path, step: int) -> None:
    """Keeps the lines of ``path`` with a step <= ``step`` (and drops unparsable ones), atomically."""
    kept = []
    for line in path.read_text().splitlines(keepends=True):
        try:
            record = json.loads(line)
        except json.JSONDecodeError:      # torn by a kill mid-write
            continue
        if isinstance(record, dict) and record.get("step", step + 1) <= step and line.endswith("\n"):
            kept.append(line)
    partial = path.with_name(path.name + ".tmp")
    partial.write_text("".join(kept))
    partial.replace(path)


def is_volatile(key: str) -> bool:
    """Whether a metrics.jsonl key differs between runs of the same seed (times and rates)."""
    return (key in ("wall_time", "train/steps_per_second") or key.startswith("train/seconds/")
            or key.endswith("/run_seconds"))


class Timings(defaultdict):
    """Wall seconds per loop phase; ``with timings("train"):`` adds the block's. The train log
    lines carry them as ``train/seconds/<phase>`` (since this process started: a resume restarts
    them from 0)."""

    def __init__(self):
        super().__init__(float)

    @contextlib.contextmanager
    def __call__(self, phase: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self[phase] += time.perf_counter() - start


class Progress:
    """Progress over environment steps: a tqdm bar on a terminal, periodic lines elsewhere.

    The bar shows steps, steps/s, ETA and the latest postfix values (e.g. ``eval_return``,
    ``episode_return``). When ``stream`` is not a TTY or the ``CI`` environment variable is set,
    the bar is disabled and one line is printed each time another ``log_every_percent`` of
    ``total_steps`` is done.
    """

    def __init__(
        self,
        total_steps: int,
        initial: int = 0,
        log_every_percent: float = 5.0,
        stream: TextIO | None = None,
    ):
        if not isinstance(total_steps, int | np.integer) or total_steps < 1:
            raise ValueError(f"total_steps must be a positive int, got {total_steps!r}")
        if not 0 <= initial <= total_steps:
            raise ValueError(f"initial must be in [0, total_steps={total_steps}], got {initial!r}")
        if not 0 < log_every_percent <= 100:
            raise ValueError(f"log_every_percent must be in (0, 100], got {log_every_percent!r}")
        self.total = int(total_steps)
        self.n = int(initial)
        self._initial = int(initial)
        self._stream = sys.stderr if stream is None else stream
        self._log_every = self.total * log_every_percent / 100
        self._next_log = (math.floor(self.n / self._log_every) + 1) * self._log_every
        self._postfix: dict[str, Any] = {}
        self._start = time.perf_counter()
        is_tty = getattr(self._stream, "isatty", lambda: False)()
        self.interactive = bool(is_tty) and not os.environ.get("CI")
        self._bar = tqdm.tqdm(
            total=self.total,
            initial=self.n,
            unit="step",
            desc="env steps",
            file=self._stream,
            dynamic_ncols=True,
            disable=not self.interactive,
        )

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advances by ``n`` steps; keyword values replace the shown postfix entries of that name."""
        if n < 0:
            raise ValueError(f"progress cannot go back: n={n}")
        self.n += n
        self._postfix.update({key: _format_postfix(value) for key, value in postfix.items()})
        if self.interactive:
            if postfix:
                self._bar.set_postfix(self._postfix, refresh=False)
            self._bar.update(n)
            return
        if self.n >= self._next_log:
            self._stream.write(self._line() + "\n")
            self._stream.flush()
            self._next_log = (math.floor(self.n / self._log_every) + 1) * self._log_every

    def close(self) -> None:
        self._bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()

    def _line(self) -> str:
        elapsed = time.perf_counter() - self._start
        rate = (self.n - self._initial) / elapsed if elapsed > 0 else 0.0
        remaining = max(self.total - self.n, 0)
        eta = str(datetime.timedelta(seconds=round(remaining / rate))) if rate > 0 else "?"
        parts = [f"env steps {self.n}/{self.total} ({100 * self.n / self.total:.0f}%)", f"{rate:.1f} steps/s",
                 f"ETA {eta}"]
        parts += [f"{key}={value}" for key, value in self._postfix.items()]
        return " | ".join(parts)


def _scalar(name: str, value: Any) -> int | float:
    """A logged value as int or float; raises naming ``name`` for anything but a real scalar."""
    if isinstance(value, bool | np.bool_):
        return int(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        return float(value)
    if hasattr(value, "shape") and hasattr(value, "dtype"):  # numpy / jax 0-d arrays
        array = np.asarray(value)
        if array.shape == () and array.dtype.kind in "biuf":
            return _scalar(name, array[()])
        raise ValueError(f"metric {name!r} must be a real scalar, got {array.dtype}{list(array.shape)}")
    raise ValueError(f"metric {name!r} must be a real scalar, got {type(value).__name__}")


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return "nan" if math.isnan(value) else ("inf" if value > 0 else "-inf")
    return value


def _format_postfix(value: Any) -> str:
    if isinstance(value, float | np.floating):
        return f"{float(value):.4g}"
    return str(value)
