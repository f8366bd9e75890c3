"""Every fault names itself in one line: signals at any instant, unwritable or linked checkpoints,
non-finite or mistyped policies, observations without what the policy reads, late config checks."""

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import pytest

from jax_interp_drive import training


def _slow_compilation():
    """XLA compiling a fresh program (~1 s): the main thread stays in native code, where Python
    runs a signal handler once for any number of deliveries."""
    def chain(x):
        for _ in range(20):
            x = jnp.sin(x @ x.T) * (time.time_ns() % 1000 / 1000)   # a fresh constant: no cache hit
        return x
    lowered = jax.jit(chain).lower(jnp.zeros((8, 8)))
    return lowered.compile


def _send_later(*delays_and_signals):
    def send():
        for delay, signum in delays_and_signals:
            time.sleep(delay)
            os.kill(os.getpid(), signum)
    thread = threading.Thread(target=send)
    thread.start()
    return thread


def test_two_signals_during_one_native_call_exit_at_once(monkeypatch):
    exits, requests = [], []
    monkeypatch.setattr(training.os, "_exit", exits.append)     # the process stays for the test
    compile_ = _slow_compilation()
    with training.StopSignals(requests.append, stage="again"):
        sender = _send_later((0.1, signal.SIGINT), (0.1, signal.SIGINT))
        compile_()
        sender.join()
        deadline = time.monotonic() + 5
        while not exits and time.monotonic() < deadline:
            time.sleep(0.01)
    assert exits == [130] and requests == [signal.SIGINT]


def test_one_signal_outside_the_loop_exits_at_once_and_handlers_come_back(monkeypatch):
    exits = []
    monkeypatch.setattr(training.os, "_exit", exits.append)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with training.StopSignals():
        _send_later((0.0, signal.SIGTERM)).join()
        deadline = time.monotonic() + 5
        while not exits and time.monotonic() < deadline:
            time.sleep(0.01)
    assert exits == [143]
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def _cli(*args, **kwargs):
    return subprocess.Popen([sys.executable, "-m", "experiments.run", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, **kwargs)


def test_signals_during_start_up_and_restore_exit_in_one_line(finished_run, tmp_path):
    config_file = tmp_path / "tiny.py"
    config_file.write_text("from tests.tiny import tiny_config\n\n\ndef get_config():\n"
                           f"    return tiny_config({str(tmp_path)!r})\n")
    run_dir = tmp_path / "run"
    process = _cli("--config", str(config_file), "--run_dir", str(run_dir))
    deadline = time.monotonic() + 600
    while not (run_dir / "config.json").exists():          # start-up: the run is being built
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 143, output
    assert output.strip().splitlines() == [
        "SIGTERM during start-up or restore, before the first step: exiting at once with 143"]
    assert json.loads((run_dir / "config.json").read_text())["seed"] == 0   # whole, or absent
    assert not (run_dir / "checkpoints").exists() or not any((run_dir / "checkpoints").iterdir())

    resumed = tmp_path / "resumed"                           # restore: a corrupt latest checkpoint
    shutil.copytree(finished_run.run_dir, resumed)           # is skipped with its warning line
    manifest_file = resumed / "checkpoints" / "40" / "manifest" / "metadata"
    manifest = json.loads(manifest_file.read_text())
    manifest["agent"][0]["crc32"] ^= 1                      # stands in for a damaged file
    manifest_file.write_text(json.dumps(manifest))
    process = _cli("--resume", str(resumed), "--config.train.total_steps=60")
    lines = []
    while not lines or not lines[-1].startswith("warning: skipped corrupt checkpoint step 40"):
        lines.append(process.stdout.readline().rstrip("\n"))
        assert process.poll() is None, lines
    process.send_signal(signal.SIGINT)
    rest, _ = process.communicate(timeout=600)
    assert process.returncode == 130, rest
    assert rest.strip().splitlines() == [
        "SIGINT during start-up or restore, before the first step: exiting at once with 130"], rest
    assert sorted(p.name for p in (resumed / "checkpoints").iterdir()) == ["20"]
    assert (resumed / "checkpoints_corrupt" / "40").is_dir()     # moved whole, by one rename

