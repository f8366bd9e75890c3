"""Tests for metrics logging, run directories and the progress display."""

import io
import json
import math
import struct
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest
from tensorboardX.proto import event_pb2

from jax_interp_drive.logger import MetricsLogger, Progress, make_run_dir, read_metrics


def read_tensorboard_scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """tag -> [(step, value)] from the TFRecord event files in ``run_dir``."""
    scalars: dict[str, list[tuple[int, float]]] = {}
    for event_file in sorted(run_dir.glob("events.out.tfevents.*")):
        data = event_file.read_bytes()
        offset = 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12 : offset + 12 + length])
            offset += 12 + length + 4  # length, length crc, payload, payload crc
            for value in event.summary.value:
                scalars.setdefault(value.tag, []).append((event.step, value.simple_value))
    return scalars


def test_write_and_read_back(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        logger.write(10, {"loss": 0.5, "episodes": 3, "alpha": np.float32(0.25), "q": jnp.asarray(2.0)})
        logger.write(20, {"return": -1.5, "length": np.int64(40)}, prefix="eval")
        logger.write(30, {"return": 2.0}, prefix="eval/")
    records = read_metrics(tmp_path)
    assert len(records) == 3 and records[2]["eval/return"] == 2.0
    assert records[0]["step"] == 10 and isinstance(records[0]["wall_time"], float)
    assert records[0]["loss"] == 0.5 and records[0]["alpha"] == 0.25 and records[0]["q"] == 2.0
    assert records[0]["episodes"] == 3 and isinstance(records[0]["episodes"], int)
    assert records[1] == {"step": 20, "wall_time": records[1]["wall_time"], "eval/return": -1.5, "eval/length": 40}
    assert records[1]["wall_time"] >= records[0]["wall_time"]


def test_non_finite_values_are_kept_as_strings(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        logger.write(1, {"a": float("nan"), "b": np.inf, "c": -np.inf, "d": 1.0})
    line = (tmp_path / "metrics.jsonl").read_text().strip()

    def refuse(constant):
        raise AssertionError(f"non-standard JSON constant {constant}")

    raw = json.loads(line, parse_constant=refuse)  # standard JSON
    assert (raw["a"], raw["b"], raw["c"], raw["d"]) == ("nan", "inf", "-inf", 1.0)
    record = read_metrics(tmp_path / "metrics.jsonl")[0]
    assert math.isnan(record["a"]) and record["b"] == math.inf and record["c"] == -math.inf


def test_tensorboard_scalars_written(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        for step in range(3):
            logger.write(step * 100, {"loss": 1.0 / (step + 1)}, prefix="train")
        logger.write(300, {"return": float("nan")}, prefix="eval")
    scalars = read_tensorboard_scalars(tmp_path)
    assert [step for step, _ in scalars["train/loss"]] == [0, 100, 200]
    np.testing.assert_allclose([value for _, value in scalars["train/loss"]], [1.0, 0.5, 1 / 3], rtol=1e-6)
    assert scalars["eval/return"][0][0] == 300 and math.isnan(scalars["eval/return"][0][1])


def test_reopened_logger_appends(tmp_path):
    for step in (1, 2):
        with MetricsLogger(tmp_path) as logger:
            logger.write(step, {"x": step})
    assert [record["x"] for record in read_metrics(tmp_path)] == [1, 2]


def test_bad_metrics_raise(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        with pytest.raises(ValueError, match="'vec' must be a real scalar, got float32\\[3\\]"):
            logger.write(1, {"vec": np.zeros(3, np.float32)})
        with pytest.raises(ValueError, match="'name' must be a real scalar, got str"):
            logger.write(1, {"name": "hello"})
        with pytest.raises(ValueError, match="reserved"):
            logger.write(1, {"step": 3})
        with pytest.raises(ValueError, match="non-negative int"):
            logger.write(-1, {"x": 1.0})
    with pytest.raises(ValueError, match="closed"):
        logger.write(2, {"x": 1.0})
    assert read_metrics(tmp_path) == []  # nothing half-written


def test_read_metrics_reports_broken_line(tmp_path):
    (tmp_path / "metrics.jsonl").write_text('{"step": 1}\n{"step": 2, "x"\n')
    with pytest.raises(ValueError, match="metrics.jsonl:2 is not a JSON line"):
        read_metrics(tmp_path)


def test_progress_logs_lines_when_not_a_tty(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    stream = io.StringIO()
    with Progress(200, log_every_percent=10, stream=stream) as progress:
        assert not progress.interactive
        for step in range(200):
            progress.update(1, episode_return=float(step), eval_return=1.5)
    lines = stream.getvalue().splitlines()
    assert len(lines) == 10
    assert lines[0].startswith("env steps 20/200 (10%)")
    assert lines[-1].startswith("env steps 200/200 (100%)")
    assert "steps/s" in lines[-1] and "ETA 0:00:00" in lines[-1]
    assert "episode_return=199" in lines[-1] and "eval_return=1.5" in lines[-1]


def test_progress_initial_and_jumps(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    stream = io.StringIO()
    progress = Progress(100, initial=45, log_every_percent=10, stream=stream)
    progress.update(4)  # 49: below the next mark (50)
    assert stream.getvalue() == ""
    progress.update(30)  # 79: crosses 50, 60, 70 -> one line
    progress.update(1)  # 80
    progress.close()
    lines = stream.getvalue().splitlines()
    assert [line.split(" (")[0] for line in lines] == ["env steps 79/100", "env steps 80/100"]
    with pytest.raises(ValueError, match="initial"):
        Progress(10, initial=11, stream=stream)


class FakeTerminal(io.StringIO):
    def isatty(self):
        return True


def test_progress_bar_on_tty_unless_ci(monkeypatch):
    monkeypatch.delenv("CI", raising=False)
    terminal = FakeTerminal()
    with Progress(50, stream=terminal) as progress:
        assert progress.interactive
        progress.update(25, eval_return=3.25)
    output = terminal.getvalue()
    assert "env steps" in output and "25/50" in output and "eval_return=3.25" in output and "step/s" in output

    monkeypatch.setenv("CI", "true")
    terminal = FakeTerminal()
    with Progress(50, log_every_percent=50, stream=terminal) as progress:
        assert not progress.interactive
        progress.update(25)
    assert terminal.getvalue().startswith("env steps 25/50 (50%)")


def test_make_run_dir_unique(tmp_path):
    first = make_run_dir(tmp_path / "logs", "urban")
    second = make_run_dir(tmp_path / "logs", "urban")
    assert first != second and first.is_dir() and second.is_dir()
    assert first.name.startswith("urban_") and second.name.startswith(first.name)
    for bad in ("", "a/b", ".."):
        with pytest.raises(ValueError, match="plain directory name"):
            make_run_dir(tmp_path, bad)


def test_resumed_logger_drops_lines_after_the_checkpoint_and_a_torn_line(tmp_path):
    with MetricsLogger(tmp_path) as logger:
        for step in (10, 20, 30):
            logger.write(step, {"loss": float(step)}, prefix="train")
    with (tmp_path / "metrics.jsonl").open("a") as file:
        file.write('{"step": 40, "train/lo')                 # killed mid-write
    with MetricsLogger(tmp_path, resume_step=20) as logger:    # resumed from the step-20 checkpoint
        logger.write(30, {"loss": 31.0}, prefix="train")
    assert [(r["step"], r["train/loss"]) for r in read_metrics(tmp_path)] == [(10, 10.0), (20, 20.0),
                                                                              (30, 31.0)]
    purge = []   # TensorBoard is told to hide the old events from step 21 on
    for event_file in sorted(tmp_path.glob("events.out.tfevents.*")):
        data, offset = event_file.read_bytes(), 0
        while offset < len(data):
            (length,) = struct.unpack("<Q", data[offset : offset + 8])
            event = event_pb2.Event.FromString(data[offset + 12 : offset + 12 + length])
            offset += 12 + length + 4
            if event.HasField("session_log") and event.session_log.status == event.session_log.START:
                purge.append(event.step)
    assert purge == [21]
