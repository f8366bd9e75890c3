"""Every fault names itself in one line: signals at any instant, unwritable or linked checkpoints,
non-finite or mistyped policies, observations without what the policy reads, late config checks."""

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp
import pytest
from test_checkpoint import make_agent, make_host_state
from tiny import tiny_config

import jax_interp_drive as jid
from jax_interp_drive import signals, training
from jax_interp_drive.checkpoint import Checkpointer, CheckpointError, CheckpointWriteError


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
    monkeypatch.setattr(signals.os, "_exit", exits.append)     # the process stays for the test
    compile_ = _slow_compilation()
    with signals.StopSignals(requests.append, stage="again"):
        sender = _send_later((0.1, signal.SIGINT), (0.1, signal.SIGINT))
        compile_()
        sender.join()
        deadline = time.monotonic() + 5
        while not exits and time.monotonic() < deadline:
            time.sleep(0.01)
    assert exits == [130] and requests == [signal.SIGINT]


def test_one_signal_outside_the_loop_exits_at_once_and_handlers_come_back(monkeypatch):
    exits = []
    monkeypatch.setattr(signals.os, "_exit", exits.append)
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    with signals.StopSignals():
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


@pytest.mark.parametrize("agent, field, value, message", [
    ("latent_sac", "sac_transitions", 9, "latent_sac.sac_transitions + n_step <= seq_len is required"),
    ("latent_sac", "model_batch", 0, "latent_sac.model_batch must be in [1, batch_size]"),
    ("sac_state", "n_step", 0, "sac_state.sac_transitions + n_step <= seq_len is required"),
    ("dqn", "epsilon", 2.0, "dqn.epsilon must be in [0, 1], got 2.0"),
    ("td3", "policy_delay", 0, "td3.num_critics and policy_delay must be >= 1"),
    ("sac", "seq_len", 1, "sac.seq_len must be >= 2"),
    ("latent_sac", "no_such_field", 1, "unknown config key 'latent_sac.no_such_field'"),
])
def test_agent_rules_stop_before_the_run_directory_naming_the_full_path(tmp_path, agent, field,
                                                                       value, message):
    config = tiny_config(tmp_path)
    config.agent = agent
    config[agent][field] = value
    with pytest.raises(ValueError, match=re.escape(message)):
        training.Trainer(config, run_dir=tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_a_failed_checkpoint_write_is_one_line_and_keeps_the_latest(tmp_path, monkeypatch):
    with Checkpointer(tmp_path / "ckpt") as checkpointer:
        checkpointer.save(1, make_agent(1), make_host_state(1))

        def unwritable(self, step, *args, **kwargs):
            raise PermissionError(13, "Permission denied",
                                  str(self.directory / f"{step}.orbax-checkpoint-tmp"))

        monkeypatch.setattr(ocp.CheckpointManager, "save", unwritable)
        with pytest.raises(CheckpointWriteError) as error:
            checkpointer.save(2, make_agent(2), make_host_state(2))
    assert str(error.value) == (
        f"cannot write checkpoint step 2 in {tmp_path / 'ckpt'}: PermissionError: [Errno 13] "
        f"Permission denied: '{tmp_path / 'ckpt' / '2.orbax-checkpoint-tmp'}' (the latest complete "
        f"checkpoint: step 1)")
    monkeypatch.undo()
    with Checkpointer(tmp_path / "ckpt") as reopened:
        assert reopened.all_steps() == [1] and reopened.restore(make_agent(0))[0] == 1


def test_symlinked_steps_are_refused_by_name_and_never_followed(tmp_path):
    directory = tmp_path / "ckpt"
    with Checkpointer(directory, max_to_keep=1) as checkpointer:
        checkpointer.save(1, make_agent(1), {})
    elsewhere = tmp_path / "elsewhere"
    shutil.copytree(directory / "1", elsewhere)
    (directory / "7").symlink_to(elsewhere, target_is_directory=True)
    for read_only in (False, True):
        with pytest.raises(CheckpointError, match=f"{re.escape(str(directory / '7'))} is a symbolic link"):
            Checkpointer(directory, max_to_keep=1, read_only=read_only)
    assert sorted(p.name for p in elsewhere.iterdir()) == sorted(p.name for p in (directory / "1").iterdir())


def _copy(finished_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run.run_dir, run_dir)
    return run_dir


def test_load_policy_refuses_a_non_finite_parameter_by_leaf(finished_run, tmp_path):
    run_dir = _copy(finished_run, tmp_path)
    with Checkpointer(run_dir / "checkpoints") as checkpointer:
        _, state, host = checkpointer.restore(finished_run.state)
        info = json.loads((run_dir / "checkpoints" / "40" / "manifest" / "metadata").read_text())["info"]
        leaves, treedef = jax.tree_util.tree_flatten_with_path(state)
        index = next(i for i, (path, _) in enumerate(leaves) if "actor" in jax.tree_util.keystr(path)
                     and jnp.issubdtype(leaves[i][1].dtype, jnp.floating))
        poisoned = [leaf for _, leaf in leaves]
        poisoned[index] = poisoned[index].at[(0,) * poisoned[index].ndim].set(jnp.nan)
        checkpointer.save(60, jax.tree_util.tree_unflatten(treedef, poisoned), host, info)
    with pytest.raises(CheckpointError, match=re.escape(
            f"checkpoint step 60 in {run_dir / 'checkpoints'}: agent leaf "
            f"{jax.tree_util.keystr(leaves[index][0])} is not finite")):
        jid.load_policy(run_dir)
    assert jid.load_policy(run_dir, step=40).step == 40


@pytest.mark.parametrize("edit, message", [
    (lambda c: c["env"].update(num_vehicles="eight"), "bad value for config key 'env.num_vehicles'"),
    (lambda c: c["latent_sac"].update(bogus=1), "unknown config key 'latent_sac.bogus'"),
    (lambda c: c["eval"].update(action_repeat=0), "eval.action_repeat must be a positive int, got 0"),
])
def test_load_policy_refuses_a_bad_config_json_by_field(finished_run, tmp_path, edit, message):
    run_dir = _copy(finished_run, tmp_path)
    config = json.loads((run_dir / "config.json").read_text())
    edit(config)
    (run_dir / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match=re.escape(f"{run_dir / 'config.json'}: {message}")):
        jid.load_policy(run_dir)


def test_load_policy_logs_nothing_and_names_what_an_observation_lacks(finished_run, caplog):
    with caplog.at_level("INFO", logger="absl"):
        policy = jid.load_policy(finished_run.run_dir)
    assert not [r for r in caplog.records if r.levelno >= 30], [r.getMessage() for r in caplog.records]
    observation = {name: np.zeros((16, 16, 3), np.uint8) for name in ("camera", "lidar", "birdeye")}
    with pytest.raises(ValueError, match=re.escape(
            "the observation has no 'speed': the policy reads camera, lidar, speed (the observation "
            "has camera, lidar, birdeye); policy.make_env() makes an environment that provides them")):
        policy.predict(observation)


def test_a_config_missing_a_newer_field_is_refused_by_name():
    from experiments import urban_cpu
    config = urban_cpu.get_config()
    del config.train["updates_per_step"]          # as saved before the field existed
    with pytest.raises(ValueError, match=r"^train\.updates_per_step is missing"):
        training.validate_config(config)
