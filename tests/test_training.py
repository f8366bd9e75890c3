"""End-to-end: a tiny training run produces every output; resume equals an uninterrupted run."""

import json
import subprocess
import sys

import imageio.v3 as iio
import jax
import numpy as np
import pytest

from experiments import urban_cpu
from jax_interp_drive import evaluation, training
from jax_interp_drive.logger import read_metrics


def tiny_config(log_dir, total_steps=40):
    config = urban_cpu.get_config()
    config.env.num_vehicles = 8
    config.env.max_ticks = 30
    config.env.sensors.image_size = 16
    config.latent_sac.update(dict(sac_batch=4, model_batch=2, seq_len=4, z1_dim=4,
                                  z2_dim=8, feature_dim=16, hidden_dim=16, sac_transitions=2,
                                  n_step=2, model_pretrain_steps=3))
    config.sac_state.update(dict(sac_batch=4, hidden_dim=16))
    config.replay.capacity = 500
    config.train.update(dict(total_steps=total_steps, random_steps=10, learning_starts=10,
                             train_every=2, log_every=10, checkpoint_every=20,
                             log_dir=str(log_dir)))
    config.eval.update(dict(every=20, episodes=1, failure_frames=3, prediction_horizon=4,
                            grid_frames=4))
    return config


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    config = tiny_config(tmp_path_factory.mktemp("runs"))
    trainer = training.Trainer(config)
    summary = trainer.run()
    return trainer.run_dir, summary


def test_run_directory_has_every_output(finished_run):
    run_dir, summary = finished_run
    saved = training.load_config(run_dir)
    assert saved.train.total_steps == 40 and saved.latent_sac.inputs == ("camera", "lidar")
    records = read_metrics(run_dir / "metrics.jsonl")
    train = [r for r in records if "train/steps_per_second" in r]
    assert train, "no train metrics logged"
    # Train iterations from step 10 every 2 steps (the first at 10 is logged from step 12 on).
    assert [r["train/updates"] for r in train][-1] == (40 - 10) // 2 + 1
    assert train[-1]["train/pretrain_updates"] == 3
    for record in train:
        values = [v for k, v in record.items() if k.startswith("train/")]
        assert all(np.isfinite(values))
    assert any("train_episode/return" in r for r in records)
    evals = [r for r in records if "eval/return" in r]
    assert [r["step"] for r in evals] == [20, 40]
    assert 0.0 <= summary["mask_error_e"] <= 1.0
    assert summary["episodes"] == 1 and 1 <= summary["episode_length"] <= 30
    assert json.loads((run_dir / "final_eval.json").read_text()) == summary
    assert list(run_dir.glob("events.out.tfevents*"))
    assert (run_dir / "checkpoints" / "40").is_dir()

    figures = run_dir / "eval" / "00000040"
    length = int(summary["episode_length"])
    grid = iio.imread(figures / "frames.png")
    assert grid.dtype == np.uint8 and grid.ndim == 3 and grid.shape[2] == 3
    assert grid.shape[0] >= 2 * 128 and grid.shape[1] >= 3 * 128     # panels enlarged to 128 px
    import imageio
    with imageio.get_reader(figures / "episode.mp4") as video:
        assert video.count_frames() == length
    assert iio.imread(figures / "prediction.png").shape[1] >= 4 * 128
    assert json.loads((figures / "summary.json").read_text())["return"] == pytest.approx(
        summary["return"])


def test_resume_gives_the_same_parameters_as_an_uninterrupted_run(tmp_path):
    first = training.Trainer(tiny_config(tmp_path / "a", total_steps=20))
    first.run()
    resumed = training.Trainer(tiny_config(tmp_path / "a", total_steps=40), run_dir=first.run_dir,
                               resume=True)
    assert resumed.step == 20 and len(resumed.replay) == len(first.replay)
    resumed.run()
    straight = training.Trainer(tiny_config(tmp_path / "b", total_steps=40))
    straight.run()
    assert int(straight.state.step) > int(first.state.step) > 0
    jax.tree.map(np.testing.assert_array_equal, resumed.state, straight.state)
    np.testing.assert_array_equal(resumed.replay.sample(4)["reward"],
                                  straight.replay.sample(4)["reward"])


def test_resume_with_another_model_config_is_refused(finished_run):
    run_dir, _ = finished_run
    config = training.load_config(run_dir)
    config.latent_sac.z2_dim = 12          # other shapes: the checkpoint names the leaf
    with pytest.raises(ValueError, match=r"kernel.*in the checkpoint but.*in the template"):
        training.Trainer(config, run_dir=run_dir, resume=True)
    config = training.load_config(run_dir)
    config.latent_sac.model_lr = 1e-3      # same shapes, other hyperparameters
    with pytest.raises(ValueError, match="another agent config"):
        training.Trainer(config, run_dir=run_dir, resume=True)


def test_non_finite_loss_stops_the_run(finished_run):
    run_dir, _ = finished_run
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    with pytest.raises(FloatingPointError, match="model_loss"):
        trainer._check_and_log({"model_loss": np.float32("nan"), "q": 1.0}, 0.0, 0)


def _run_cli(*args):
    return subprocess.run([sys.executable, "-m", "experiments.run", *args],
                          capture_output=True, text=True, timeout=300)


def test_cli_refuses_unknown_field_and_bad_value():
    result = _run_cli("--config", "urban_cpu.py", "--config.train.no_such_field=3")
    assert result.returncode != 0 and "no_such_field" in result.stderr
    result = _run_cli("--config", "urban_cpu.py", "--config.train.total_steps=many")
    assert result.returncode != 0 and "total_steps" in result.stderr
    result = _run_cli("--config", "no_such_config.py")
    assert result.returncode != 0 and "urban_cpu.py" in result.stderr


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
        metrics = jax.device_get(trainer.train_iteration())
    assert all(np.isfinite(v) for v in metrics.values())
    # The guard is live: an act handed host values (here the observation) is refused.
    act = trainer.algo.act
    trainer.algo = type("Leaky", (), {"act": staticmethod(
        lambda state, fs, obs, prev, first, key: act(state, fs, jax.device_get(obs), prev, first, key))})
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
    # Two frames side by side, each len(reconstruct) panels wide with 2-pixel gaps, a 6-pixel gap between.
    panels = len(reconstruct)
    assert grid.shape[1] == 2 * (panels * size + (panels - 1) * 2) + 6
    assert ("mask_error_e" in summary) == ("birdeye" in reconstruct)


def test_bad_transfer_guard_level_is_refused(tmp_path):
    config = tiny_config(tmp_path)
    config.train.transfer_guard = "forbid"
    with pytest.raises(ValueError, match="train.transfer_guard must be one of"):
        training.Trainer(config)


def test_model_pretraining_runs_once_before_sac_and_is_logged(finished_run):
    run_dir, _ = finished_run
    records = read_metrics(run_dir / "metrics.jsonl")
    pretrain = [r for r in records if "pretrain/model/elbo" in r]
    assert [(r["step"], r["pretrain/updates"]) for r in pretrain] == [(10, 3)]   # at learning_starts
    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    assert trainer.pretrain_updates == 3
    config = tiny_config(run_dir.parent / "dqn")
    config.agent = "dqn"
    config.dqn.update(dict(batch_size=4, seq_len=4, model_pretrain_steps=3))
    with pytest.raises(ValueError, match="unknown.*model_pretrain_steps"):
        training.Trainer(config)


def test_state_oracle_trains_through_the_same_loop(tmp_path):
    config = tiny_config(tmp_path, total_steps=20)
    config.agent = "sac_state"
    trainer = training.Trainer(config)
    summary = trainer.run()
    assert training.load_config(trainer.run_dir).env.observe_state      # saved as run
    assert trainer.replay.sample(2)["state"].dtype == np.float32
    assert int(trainer.state.step) > 0 and "q_bias" in summary and "mask_error_e" not in summary


def test_evaluate_entry_point_under_another_protocol(finished_run):
    from experiments import evaluate

    run_dir, _ = finished_run
    summary = evaluate.main(["--run", str(run_dir), "--episodes", "1", "--action_repeat", "1",
                             "--no-deterministic"])
    out = run_dir / "evaluate" / "00000040_repeat1_stochastic"
    assert json.loads((out / "summary.json").read_text()) == summary
    assert summary["length_ticks"] == summary["episode_length"]    # one tick per action
    assert training.load_config(run_dir).eval.action_repeat == 4   # the run's config untouched
