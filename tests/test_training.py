"""End-to-end: a tiny training run produces every output; resume equals an uninterrupted run."""

import json
import os
import random
import shutil
import signal
import subprocess
import sys
import time

import imageio.v3 as iio
import jax
import ml_collections
import numpy as np
import pytest

from jax_interp_drive import collector, evaluation, experiment, training, viz
from jax_interp_drive.logger import is_volatile, read_metrics
from tiny import tiny_config


def test_run_directory_has_every_output(finished_run):
    run_dir, summary = finished_run.run_dir, finished_run.summary
    saved = training.load_config(run_dir)
    assert saved.train.total_steps == 40 and saved.latent_sac.inputs == ("camera", "lidar")
    records = read_metrics(run_dir / "metrics.jsonl")
    train = [r for r in records if "train/steps_per_second" in r]
    assert train, "no train metrics logged"
    # Train iterations from step 10 every 2 steps (the first at 10 is logged from step 12 on).
    assert [r["train/updates"] for r in train][-1] == (40 - 10) // 2 + 1
    assert train[-1]["train/pretrain_updates"] == 3
    seconds = {k: v for k, v in train[-1].items() if k.startswith("train/seconds/")}
    assert {"train/seconds/env", "train/seconds/act", "train/seconds/train"} <= set(seconds)
    assert all(v > 0 for v in seconds.values()), seconds
    for record in train:
        values = [v for k, v in record.items() if k.startswith("train/")]
        assert all(np.isfinite(values))
    assert any("train_episode/return" in r for r in records)
    evals = [r for r in records if "eval/return" in r]
    assert [r["step"] for r in evals] == [20, 40]
    assert 0.0 <= summary["mask_error_e"] <= 1.0
    assert summary["episodes"] == 1 and 1 <= summary["length_ticks"] <= 30
    assert json.loads((run_dir / "final_eval.json").read_text()) == summary
    assert list(run_dir.glob("events.out.tfevents*"))
    assert (run_dir / "checkpoints" / "40").is_dir()

    figures = run_dir / "eval" / "00000040"
    length = int(summary["length_ticks"])
    grid = iio.imread(figures / "frames.png")
    assert grid.dtype == np.uint8 and grid.ndim == 3 and grid.shape[2] == 3
    assert grid.shape[0] >= 2 * 128 and grid.shape[1] >= 3 * 128     # panels enlarged to 128 px
    import imageio
    with imageio.get_reader(figures / "episode.mp4") as video:   # one frame per agent step
        assert video.count_frames() == -(-length // saved.eval.action_repeat)
    assert iio.imread(figures / "prediction.png").shape[1] >= 4 * 128
    assert json.loads((figures / "summary.json").read_text())["return"] == pytest.approx(
        summary["return"])


def test_resume_gives_the_same_parameters_as_an_uninterrupted_run(tmp_path):
    first = training.Trainer(tiny_config(tmp_path / "a", total_steps=20))
    first.run()
    time.sleep(3.0)                                # stopped: this pause is not the run's time
    started = time.perf_counter()
    resumed = training.Trainer(tiny_config(tmp_path / "a", total_steps=40), run_dir=first.run_dir,
                               resume=True)
    assert resumed.step == 20 and len(resumed.replay) == len(first.replay)
    resumed.run()
    resumed_for = time.perf_counter() - started
    seconds = [r["eval/run_seconds"] for r in read_metrics(first.run_dir / "metrics.jsonl")
               if "eval/return" in r]
    assert len(seconds) == 2 and 0 < seconds[0] < seconds[1] <= seconds[0] + resumed_for + 0.5
    straight = training.Trainer(tiny_config(tmp_path / "b", total_steps=40))
    straight.run()
    assert int(straight.state.step) > int(first.state.step) > 0
    jax.tree.map(np.testing.assert_array_equal, resumed.state, straight.state)
    np.testing.assert_array_equal(resumed.replay.sample(4)["reward"],
                                  straight.replay.sample(4)["reward"])


def test_resume_with_another_model_config_is_refused(finished_run):
    run_dir = finished_run.run_dir
    config = training.load_config(run_dir)
    config.latent_sac.z2_dim = 12          # other shapes: the checkpoint names the leaf
    with pytest.raises(ValueError, match=r"kernel.*in the checkpoint but.*in the template"):
        training.Trainer(config, run_dir=run_dir, resume=True)
    config = training.load_config(run_dir)
    config.latent_sac.model_lr = 1e-3      # same shapes, other hyperparameters
    with pytest.raises(ValueError, match=r"with latent_sac.model_lr changed \(0.0001 in its checkpoint, "
                                         r"0.001 now\): .*another config"):
        training.Trainer(config, run_dir=run_dir, resume=True)


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "experiments.run", *args],
                          capture_output=True, text=True, timeout=600)


def _error_line(result) -> str:
    """The one line a refused command prints (and nothing else)."""
    assert result.returncode != 0 and result.stdout == "", (result.stdout, result.stderr)
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    return lines[0]


def test_cli_errors_are_one_line_naming_the_field(tmp_path):
    run_dir = tmp_path / "never"
    assert "unknown config field 'train.no_such_field' (fields of train:" in _error_line(
        _run_cli("--config", "urban_cpu.py", "--config.train.no_such_field=3"))
    assert "unknown config field 'bogus.x' (fields of the config:" in _error_line(
        _run_cli("--config", "urban_cpu.py", "--config.bogus.x=3"))
    assert "--config.train.total_steps=many" in _error_line(
        _run_cli("--config", "urban_cpu.py", "--config.train.total_steps=many"))
    assert "train.total_steps must be a positive int, got 0" in _error_line(_run_cli(
        "--config", "urban_cpu.py", "--run_dir", str(run_dir), "--config.train.total_steps=0"))
    line = _error_line(_run_cli("--config", "urban_cpu.py", "--run_dir", str(run_dir),
                                "--config.env.num_vehicles=2000"))
    assert "env.num_vehicles=2000 is more than the town holds: at most" in line
    assert not run_dir.exists()                      # nothing written for a bad config
    line = _error_line(_run_cli("--config", "no_such_config.py"))
    assert "urban_cpu.py" in line and "cli.py" not in line
    assert f"{tmp_path / 'config.json'} not found" in _error_line(_run_cli("--resume", str(tmp_path)))


def _records(run_dir):
    """metrics.jsonl without what differs between runs of the same seed (times, rates)."""
    return [{k: v for k, v in record.items() if not is_volatile(k)}
            for record in read_metrics(run_dir)]


def _assert_same_as_uninterrupted(run_dir, finished):
    resumed = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    assert resumed.step == 40
    jax.tree.map(np.testing.assert_array_equal, resumed.state, finished.state)
    resumed.close()
    assert _records(run_dir) == _records(finished.run_dir)   # no line missing, none twice


def _signal_after(trainer, calls: int, *signums):
    """Sends `signums` to this process right after the `calls`-th donated train step returns,
    before its result is stored: the instant a Ctrl-C used to lose the state."""
    train_step, count = trainer.updater.learner.train_step, [0]

    def wrapped(*args):
        out = train_step(*args)
        count[0] += 1
        if count[0] == calls:
            for signum in signums:
                os.kill(os.getpid(), signum)
        return out

    trainer.updater.learner.train_step = wrapped


def test_signals_at_several_instants_then_resume_exactly(finished_run, tmp_path, capsys):
    handlers = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    config = tiny_config(tmp_path)
    trainer = training.Trainer(config)
    run_dir = trainer.run_dir
    _signal_after(trainer, 3, signal.SIGINT)                   # inside the 3rd train step (step 14)
    with pytest.raises(training.Interrupted) as stop:
        trainer.run()
    assert stop.value.exit_code == 130 and trainer.checkpointer.latest_step() == trainer.step == 14
    assert f"continue with python -m experiments.run --resume {run_dir}" in capsys.readouterr().out
    trainer.close()

    trainer = training.Trainer(config, run_dir=run_dir, resume=True)
    evaluate = trainer.evaluate

    def evaluate_with_sigterm():                                   # during the evaluation at 20
        os.kill(os.getpid(), signal.SIGTERM)
        return evaluate()

    trainer.evaluate = evaluate_with_sigterm
    with pytest.raises(training.Interrupted) as stop:
        trainer.run()
    assert stop.value.exit_code == 143 and trainer.checkpointer.all_steps() == [14, 20]
    trainer.close()

    training.Trainer(config, run_dir=run_dir, resume=True).run()
    _assert_same_as_uninterrupted(run_dir, finished_run)
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers


def _newest_checkpoint(run_dir) -> int:
    """The highest step among the run's checkpoint directories, read off the file system."""
    return max(int(p.name) for p in (run_dir / "checkpoints").iterdir() if p.name.isdigit())


def test_sigterm_from_outside_then_resume_through_the_cli(finished_run, tmp_path):
    config_file = tmp_path / "tiny.py"
    config_file.write_text("from tests.tiny import tiny_config\n\n\ndef get_config():\n"
                           f"    return tiny_config({str(tmp_path)!r})\n")
    run_dir = tmp_path / "run"
    process = subprocess.Popen([sys.executable, "-m", "experiments.run", "--config", str(config_file),
                                "--run_dir", str(run_dir)], stdout=subprocess.PIPE,
                               stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 600
    while not (run_dir / "metrics.jsonl").exists() or '"train/' not in (run_dir / "metrics.jsonl").read_text():
        assert process.poll() is None and time.monotonic() < deadline
        time.sleep(0.2)
    time.sleep(random.uniform(0.0, 1.0))                     # some instant of the training loop
    process.send_signal(signal.SIGTERM)
    output, _ = process.communicate(timeout=600)
    assert process.returncode == 143, output
    stopped = _newest_checkpoint(run_dir)
    assert 10 <= stopped < 40
    assert f"SIGTERM at step {stopped}: checkpoint written; continue with python -m experiments.run " \
           f"--resume {run_dir}" in output
    # Two SIGINTs 0.1 s apart: the second exits at once, whatever the main thread is doing. On a
    # fast machine the first may reach its safe point and stop before the second arrives (which
    # then lands in the interpreter's exit): that stop must be a clean one, and the pair is sent
    # again (closer) on the next resume.
    outputs = []
    for gap in (0.1, 0.05, 0.02):
        process = subprocess.Popen([sys.executable, "-m", "experiments.run", "--resume", str(run_dir),
                                    "--config.train.checkpoint_every=10"], stdout=subprocess.PIPE,
                                   stderr=subprocess.STDOUT, text=True)
        while not any(r["step"] > stopped for r in read_metrics(run_dir)):
            assert process.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        process.send_signal(signal.SIGINT)
        time.sleep(gap)
        process.send_signal(signal.SIGINT)
        output, _ = process.communicate(timeout=600)
        outputs.append(output)
        assert process.returncode == 130, output
        last = output.strip().splitlines()[-1]
        if last == "SIGINT again: exiting at once with 130":
            break
        stopped = _newest_checkpoint(run_dir)
        assert f"SIGINT at step {stopped}: checkpoint written; continue with python -m experiments.run " \
               f"--resume {run_dir}\n" in output, output
    assert last == "SIGINT again: exiting at once with 130", outputs
    assert "resume with train.checkpoint_every: 20 -> 10" in outputs[0]
    assert max(r["step"] for r in read_metrics(run_dir)) > stopped   # lines the resume must drop
    result = _run_cli("--resume", str(run_dir))
    assert result.returncode == 0, result.stderr
    _assert_same_as_uninterrupted(run_dir, finished_run)


def test_divergence_stops_before_the_state_acts_or_is_saved(tmp_path):
    config = tiny_config(tmp_path)
    config.latent_sac.model_lr = 1e6
    config.train.checkpoint_every = 1
    trainer = training.Trainer(config)
    with pytest.raises(FloatingPointError, match=r"training diverged at step (\d+) \((train|pre-training) step \d+\): "
                                                 r"non-finite .*model/loss") as error:
        trainer.run()
    step = int(str(error.value).split()[4])
    assert trainer.checkpointer.latest_step() == step - 1      # the step before: finite
    trainer.close()
    latest = training.Trainer(config, run_dir=trainer.run_dir, resume=True)
    assert all(np.all(np.isfinite(leaf)) for leaf in jax.tree.leaves(latest.state)
               if jax.numpy.issubdtype(leaf.dtype, jax.numpy.inexact))
    latest.close()


def _copy(run_dir, tmp_path):
    copy = tmp_path / "copy"
    shutil.copytree(run_dir, copy)
    return copy


def test_resume_refuses_changes_it_cannot_honour(finished_run, tmp_path):
    run_dir = _copy(finished_run.run_dir, tmp_path)
    saved = json.loads((run_dir / "config.json").read_text())
    saved["env"]["num_vehicles"] = 12                     # the recorded episode ran with 8: refused
    (run_dir / "config.json").write_text(json.dumps(saved))
    with pytest.raises(ValueError, match=r"with env.num_vehicles changed \(8 in its checkpoint, 12 now\)"):
        training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    config = training.load_config(finished_run.run_dir)
    config.env.reward.r_collision = 100.0                 # another task than the one trained
    with pytest.raises(ValueError, match=r"with env.reward.r_collision changed \(200.0 in its checkpoint, "
                                         r"100.0 now\)"):
        training.Trainer(config, run_dir=run_dir, resume=True)
    config = training.load_config(finished_run.run_dir)
    config.train.total_steps = 30
    with pytest.raises(ValueError, match="train.total_steps=30 is below the checkpoint's step 40"):
        training.Trainer(config, run_dir=run_dir, resume=True)
    with pytest.raises(ValueError, match="already holds a run with checkpoints: continue it with --resume"):
        training.Trainer(config, run_dir=run_dir)


def test_resume_of_a_finished_run_says_so_and_extends(finished_run, tmp_path, capsys):
    run_dir = _copy(finished_run.run_dir, tmp_path)
    lines = (run_dir / "metrics.jsonl").read_text()
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    assert trainer.run() == finished_run.summary
    assert "already finished at step 40" in capsys.readouterr().out
    assert (run_dir / "metrics.jsonl").read_text() == lines       # no evaluation re-run
    trainer.close()
    config = training.load_config(run_dir)
    config.train.total_steps = 44
    trainer = training.Trainer(config, run_dir=run_dir, resume=True)
    trainer.run()
    assert "resume with train.total_steps: 40 -> 44" in capsys.readouterr().out
    assert trainer.step == 44 and training.load_config(run_dir).train.total_steps == 44
    assert [r["step"] for r in read_metrics(run_dir) if "eval/return" in r] == [20, 40, 44]
    trainer.close()


def test_corrupt_latest_checkpoint_falls_back_and_resumes_exactly(finished_run, tmp_path, capsys):
    finished_dir = finished_run.run_dir
    run_dir = _copy(finished_dir, tmp_path)
    (run_dir / "final_eval.json").unlink()
    manifest_file = run_dir / "checkpoints" / "40" / "manifest" / "metadata"
    manifest = json.loads(manifest_file.read_text())
    manifest["agent"][0]["crc32"] ^= 1                     # stands in for a damaged file
    manifest_file.write_text(json.dumps(manifest))
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and "skipped corrupt checkpoint step 40" in warning[0]
    assert trainer.step == 20
    trainer.run()                                          # lines after step 20 are written anew
    trainer.close()
    _assert_same_as_uninterrupted(run_dir, finished_run)


def test_restart_of_a_run_stopped_before_its_first_checkpoint(tmp_path):
    config = tiny_config(tmp_path)
    trainer = training.Trainer(config)
    trainer.log.write(3, {"return": 1.0}, prefix="train_episode/")   # written before any checkpoint
    trainer.log.close()
    trainer.close()
    assert not training.has_checkpoint(trainer.run_dir)
    restarted = training.Trainer(config, run_dir=trainer.run_dir)   # what --resume does then
    restarted.log.write(2, {"return": 2.0}, prefix="train_episode/")
    restarted.log.close()
    assert [r["step"] for r in read_metrics(trainer.run_dir)] == [2]
    restarted.close()


def test_unknown_agent_is_refused(tmp_path):
    config = tiny_config(tmp_path)
    config.agent = "ppo"
    with pytest.raises(ValueError, match="unknown agent 'ppo'"):
        training.Trainer(config)


@pytest.mark.parametrize("agent", ["latent_sac", "sac_state", "dqn", "ddpg", "td3", "sac"])
def test_acting_and_training_make_no_implicit_device_transfers(tmp_path, agent):
    # train.transfer_guard="disallow" (the default): collect_step and train_iteration would raise
    # on any host<->device copy besides the explicit batch, policy inputs and action.
    config = tiny_config(tmp_path)
    config.agent = agent
    if agent not in ("latent_sac", "sac_state"):
        config[agent].update(dict(batch_size=4, seq_len=4))
    config.train.random_steps = 2          # the policy acts from the third step on
    trainer = training.Trainer(config)
    assert config.train.transfer_guard == "disallow"
    for _ in range(12):
        trainer.collect_step()
    for _ in range(2):
        metrics = jax.device_get(trainer.updater.train_iteration(trainer.replay))
    assert all(np.isfinite(v) for v in metrics.values())
    # The guard is live: an act handed host values (here the observation) is refused.
    act = trainer.algo.act
    trainer.collector.stepper.algo = type("Leaky", (), {"CAPABILITIES": trainer.algo.CAPABILITIES, "act": staticmethod(
        lambda state, fs, obs, prev, first, key, deterministic: act(state, fs, jax.device_get(obs), prev,
                                                                     first, key, deterministic))})
    with pytest.raises(Exception, match="Disallowed host-to-device transfer"):
        trainer.collect_step()


@pytest.mark.parametrize("inputs, reconstruct", [
    (("camera", "lidar"), ("camera", "lidar")),     # sensors only: no mask decoded, no e
    (("birdeye",), ("birdeye",)),                   # mask only
])
def test_evaluation_figures_of_the_papers_variants(tmp_path, inputs, reconstruct):
    config = tiny_config(tmp_path)
    config.latent_sac.update(dict(inputs=inputs, reconstruct=reconstruct))
    config.eval.update(dict(grid_frames=2, video_fps=10))
    trainer = training.Trainer(config)
    summary = trainer.evaluate()
    out = trainer.run_dir / "eval" / f"{trainer.step:08d}"
    for name in ("frames.png", "episode.mp4", "prediction.png", "summary.json"):
        assert (out / name).exists(), name
    grid = iio.imread(out / "frames.png")
    size = config.env.sensors.image_size * max(1, evaluation.FIGURE_PANEL_PX // config.env.sensors.image_size)
    # Two frames side by side, each len(reconstruct) panels wide with 2-pixel gaps, a 6-pixel gap
    # between, each with its row labels (true / decoded) on the left.
    panels = len(reconstruct)
    assert grid.shape[1] == 2 * (panels * size + (panels - 1) * 2 + viz._text_width("decoded") + 6) + 6
    assert ("mask_error_e" in summary) == ("birdeye" in reconstruct)


def test_bad_transfer_guard_level_is_refused(tmp_path):
    config = tiny_config(tmp_path)
    config.train.transfer_guard = "forbid"
    with pytest.raises(ValueError, match="train.transfer_guard must be one of"):
        training.Trainer(config)


def test_model_pretraining_runs_once_before_sac_and_is_logged(finished_run):
    run_dir = finished_run.run_dir
    records = read_metrics(run_dir / "metrics.jsonl")
    pretrain = [r for r in records if "pretrain/model/elbo" in r]
    assert [(r["step"], r["pretrain/updates"]) for r in pretrain] == [(10, 3)]   # at learning_starts
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    assert trainer.updater.pretrain_updates == 3
    config = tiny_config(run_dir.parent / "dqn")
    config.agent = "dqn"
    config.dqn.update(dict(batch_size=4, seq_len=4, model_pretrain_steps=3))
    with pytest.raises(ValueError, match="unknown.*model_pretrain_steps"):
        training.Trainer(config)


def test_state_oracle_trains_through_the_same_loop(tmp_path):
    config = tiny_config(tmp_path, total_steps=20)
    config.agent = "sac_state"
    config.train.updates_per_step = 2
    trainer = training.Trainer(config)
    summary = trainer.run()
    assert training.load_config(trainer.run_dir).env.observe_state      # saved as run
    assert trainer.replay.sample(2)["state"].dtype == np.float32
    # Train iterations are due at steps 10, 12, ..., 20 (learning_starts 10, train_every 2): two each.
    assert int(trainer.state.step) == 2 * ((20 - 10) // 2 + 1)
    assert "q_bias" in summary and "mask_error_e" not in summary


def test_speedometer_measurement_trains_through_the_same_loop(tmp_path):
    config = tiny_config(tmp_path, total_steps=20)
    config.latent_sac.measurements = ("speed",)
    trainer = training.Trainer(config)
    summary = trainer.run()
    assert training.load_config(trainer.run_dir).env.measurements == ("speed",)     # saved as run
    sample = trainer.replay.sample(2)["speed"]
    assert sample.dtype == np.float32 and sample.shape == (2, 4, 1) and sample.max() > 0
    assert "speed" in trainer.evaluator.env.observation_space.spaces and int(trainer.state.step) > 0
    assert np.isfinite(summary["route_progress"])


def test_terminal_oversampling_reaches_the_loops_replay(tmp_path):
    config = tiny_config(tmp_path, total_steps=20)
    config.replay.terminal_fraction = 0.5
    trainer = training.Trainer(config)
    trainer.run()
    replay = trainer.replay
    # the steps whose rewards the tiny config's transitions read: sac_transitions 2 + n_step 2 - 1
    assert (replay.terminal_fraction, replay.terminal_span) == (0.5, 3)
    stored = replay.state_dict()["data"]["is_terminal"]
    if stored[replay.seq_len - 1:].any():  # a terminal that ends a window
        assert replay.sample(8)["is_terminal"][:, -3:].any(axis=1).sum() >= 4


def test_collision_only_oversampling_takes_its_threshold_from_the_collision_cost(tmp_path):
    config = tiny_config(tmp_path)
    config.replay.terminal_fraction = 0.5
    config.replay.terminal_collisions_only = True
    config.env.reward.r_collision = 300.0
    assert collector.terminal_sampling(config)["terminal_reward_below"] == -150.0
    assert collector.terminal_sampling(tiny_config(tmp_path))["terminal_reward_below"] is None
    config.env.reward.r_collision = 0.0
    with pytest.raises(ValueError, match="terminal_collisions_only needs env.reward.r_collision > 0"):
        training.Trainer(config)
    saved_before = tiny_config(tmp_path)  # a run saved before the field still loads
    saved_before.replay = ml_collections.ConfigDict({"capacity": 64, "terminal_fraction": 0.0})
    experiment.validate_config(saved_before)


def _listing(directory):
    return sorted((str(p), p.stat().st_mtime_ns) for p in directory.rglob("*"))


def test_evaluate_entry_point_under_another_protocol(finished_run, tmp_path):
    from experiments import evaluate

    run_dir = finished_run.run_dir
    before = _listing(run_dir)
    out = tmp_path / "repeat1_stochastic"
    summary = evaluate.main(["--run", str(run_dir), "--episodes", "1", "--action_repeat", "1",
                             "--no-deterministic", "--out", str(out)])
    assert json.loads((out / "summary.json").read_text()) == summary
    import imageio
    with imageio.get_reader(out / "episode.mp4") as video:          # one frame per action
        assert video.count_frames() == summary["length_ticks"]       # = one tick per action
    assert training.load_config(run_dir).eval.action_repeat == 4   # the run's config untouched
    assert evaluate.main(["--run", str(run_dir), "--episodes", "1", "--step", "20"])["episodes"] == 1
    assert _listing(run_dir) == before                              # nothing written into the run


def test_plain_orbax_restores_the_runs_agent_with_its_names(finished_run):
    import orbax.checkpoint as ocp

    from jax_interp_drive.checkpoint import leaf_name

    named = ocp.StandardCheckpointer().restore(finished_run.run_dir / "checkpoints" / "40" / "agent")
    leaves = jax.tree_util.tree_flatten_with_path(finished_run.state)[0]
    for path, leaf in leaves:
        node = named
        for part in leaf_name(path).split("/"):
            node = node[part]
        np.testing.assert_array_equal(node, np.asarray(leaf))
    assert {"actor", "critic", "alpha", "model", "target", "step"} == set(named)
    assert set(named["critic"]) == {"params", "opt_state"} and "kernel" in str(named["actor"]["params"])


class _Payload:
    """What an attacker pickles: unpickling it creates ``path`` (or runs anything else)."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return open, (self.path, "w")


def _poisoned_copy(finished_run, tmp_path, format_version, monkeypatch):
    """A copy of the finished run whose only checkpoint keeps a live pickle where format 1 kept
    the pickled environment (host_state['env']) and, for format 2, in place of the environment's
    episode record too (host_state['stepper']['env']), written as format ``format_version``."""
    import pickle

    from jax_interp_drive import checkpoint

    marker = tmp_path / f"marker{format_version}"
    pickle.loads(pickle.dumps(_Payload(tmp_path / "live")))          # the payload is live
    assert (tmp_path / "live").exists()
    payload = np.frombuffer(pickle.dumps(_Payload(marker)), np.uint8)
    run_dir = tmp_path / f"poisoned{format_version}"
    shutil.copytree(finished_run.run_dir, run_dir)
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    host = {**trainer.checkpointer.host_state(trainer.step, trainer.episodes, trainer.latest,
                                                  trainer.run_seconds), "env": payload}
    host["stepper"]["env"] = payload
    trainer.close()
    shutil.rmtree(run_dir / "checkpoints")
    monkeypatch.setattr(checkpoint, "FORMAT_VERSION", format_version)
    with checkpoint.Checkpointer(run_dir / "checkpoints") as writer:
        writer.save(40, trainer.state, host, trainer.checkpointer.info)
    monkeypatch.undo()
    return run_dir, marker


def test_a_poisoned_checkpoint_is_refused_without_running_it(finished_run, tmp_path, monkeypatch):
    from experiments import evaluate

    run_dir, marker = _poisoned_copy(finished_run, tmp_path, 1, monkeypatch)
    line = _error_line(_run_cli("--resume", str(run_dir)))
    assert "checkpoint step 40" in line and "is in checkpoint format 1, this code reads format 2" in line
    result = subprocess.run([sys.executable, "-m", "experiments.evaluate", "--run", str(run_dir),
                             "--episodes", "1"], capture_output=True, text=True, timeout=600)
    assert result.returncode != 0 and "is in checkpoint format 1" in result.stderr.strip().splitlines()[-1]
    assert not marker.exists()
    # The current format with the payload in the environment's place: resume refuses it by name.
    run_dir, marker = _poisoned_copy(finished_run, tmp_path, 2, monkeypatch)
    with pytest.raises(ValueError, match=r"checkpoint step 40 .*: bad environment state: an environment "
                                         r"state is a dict with a JSON 'rng' string"):
        training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    assert evaluate.main(["--run", str(run_dir), "--episodes", "1"])["episodes"] == 1  # reads the agent alone
    assert not marker.exists()


def test_a_checkpoint_whose_counters_disagree_with_its_step_is_refused(finished_run, tmp_path):
    from jax_interp_drive import checkpoint

    run_dir = tmp_path / "mismatched"
    shutil.copytree(finished_run.run_dir, run_dir)
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    host = trainer.checkpointer.host_state(trainer.step - 1, trainer.episodes, trainer.latest,
                                              trainer.run_seconds)
    state, info = trainer.state, trainer.checkpointer.info
    trainer.close()
    shutil.rmtree(run_dir / "checkpoints")
    with checkpoint.Checkpointer(run_dir / "checkpoints") as writer:
        writer.save(40, state, host, info)                    # step 40, counters of step 39
    with pytest.raises(checkpoint.CheckpointError, match="checkpoint step 40 in .*: its counters hold step 39"):
        training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
