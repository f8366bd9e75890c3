"""load_policy: a finished run's policy drives an episode, acting exactly as the trainer does."""

import shutil

import jax
import numpy as np
import pytest

import jax_interp_drive as jid
from jax_interp_drive import evaluation, training


def _listing(directory):
    return sorted((str(p), p.stat().st_mtime_ns) for p in directory.rglob("*"))


def test_load_policy_drives_an_episode_and_writes_nothing(finished_run):
    before = _listing(finished_run.run_dir)
    policy = jid.load_policy(finished_run.run_dir)
    assert (policy.step, policy.agent, policy.inputs) == (40, "latent_sac", ("camera", "lidar", "speed"))
    jax.tree.map(np.testing.assert_array_equal, policy.agent_state, finished_run.state)
    env = policy.make_env()
    obs, info = env.reset(seed=0)
    state, done, steps = None, False, 0
    while not done:
        action, state = policy.predict(obs, state, deterministic=True)
        assert action.shape == (2,) and action.dtype == np.float32 and np.all(np.abs(action) <= 1)
        obs, reward, terminated, truncated, info = env.step(action)
        done, steps = terminated or truncated, steps + 1
    assert steps >= 1 and 0.0 <= info["route_progress"] <= 1.0
    images = policy.decode(state)
    assert {name: image.shape for name, image in images.items()} == {
        name: (16, 16, 3) for name in ("camera", "lidar", "birdeye")}
    future = policy.predict_future(state, np.zeros((3, 2), np.float32))
    assert future["birdeye"].shape == (3, 16, 16, 3) and 0.0 <= future["birdeye"].min() <= future["birdeye"].max() <= 1.0
    assert jid.load_policy(finished_run.run_dir, step=20).step == 20
    assert _listing(finished_run.run_dir) == before


def _resumed(finished_run, tmp_path):
    run_dir = tmp_path / "run"
    shutil.copytree(finished_run.run_dir, run_dir)
    return training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True), jid.load_policy(run_dir)


def test_predict_equals_the_trainers_collection_step(finished_run, tmp_path):
    trainer, policy = _resumed(finished_run, tmp_path)
    stepper = trainer.collector.stepper
    stepper.filter_state = trainer.algo.initial_filter_state(trainer.state)
    trainer.replay.add({**stepper.reset(), "policy_version": trainer.updates})   # as collect_step starts one
    state, actions = policy.initial_state()._replace(key=trainer.updater.key), 0
    while stepper.obs is not None and actions < 6:         # step 40 > random_steps: the policy acts
        obs, is_first = dict(stepper.obs), stepper.is_first
        trainer.collect_step()
        action, state = policy.predict(obs, state, episode_start=is_first)
        np.testing.assert_array_equal(action, stepper.prev_action)
        jax.tree.map(np.testing.assert_array_equal, state.filter, stepper.filter_state)
        actions += 1
    trainer.close()
    assert actions >= 2


def test_deterministic_predict_equals_the_trainers_evaluation_episode(finished_run, tmp_path):
    trainer, policy = _resumed(finished_run, tmp_path)
    key = jax.random.key(7)
    episode = evaluation.run_episode(trainer.algo, trainer.state, trainer.evaluator.env, key, seed=3,
                                     deterministic=True, record=True)
    trainer.close()
    env, state, actions = policy.make_env(), policy.initial_state()._replace(key=key), []
    obs, _ = env.reset(seed=3)
    done = False
    while not done:
        action, state = policy.predict(obs, state, episode_start=not actions, deterministic=True)
        actions.append(action)
        obs, _, terminated, truncated, _ = env.step(action)
        done = terminated or truncated
    assert len(actions) == episode.length >= 1
    np.testing.assert_array_equal(np.stack(actions), np.stack(episode.actions))
