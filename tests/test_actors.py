"""Collection backends: exact step counts, per-actor shards, policy versions, restarts, shutdown."""

import os
import signal
import threading
import time

import jax
import numpy as np
import psutil
import pytest

from jax_interp_drive import actors, collector, latent_sac, training
from tiny import tiny_config

def actor_config(log_dir, backend, total_steps=40, **actor_fields):
    config = tiny_config(log_dir, total_steps=total_steps)
    config.train.actors.update(dict(backend=backend, num_actors=2, param_sync_every=1,
                                    max_pending_steps=2, **actor_fields))
    config.eval.every = 10_000            # only the final evaluation
    config.train.checkpoint_every = 10_000
    return config


def stored_records(trainer):
    """Per actor shard: (policy_version, is_first, actor) in insertion order."""
    out = []
    for shard in trainer.replay.shards:
        data = shard.state_dict()["data"]
        out.append((data["policy_version"], data["is_first"], data["actor"]))
    return out


def check_run(trainer, total_steps, every_actor_delivers=True):
    """Exactly total_steps environment steps stored, each in its actor's shard, versions rising."""
    assert trainer.step == total_steps
    records = stored_records(trainer)
    assert sum(int((~first).sum()) for _, first, _ in records) == total_steps
    for index, (versions, first, actor) in enumerate(records):
        if not len(first):
            assert not every_actor_delivers, f"actor {index} delivered no step"
            continue
        assert (actor == index).all()
        assert first[0]
        assert (np.diff(versions) >= 0).all(), versions      # one policy stream per shard
    assert max(int(v.max()) for v, _, _ in records if len(v)) > 0     # steps acted by pushed policies
    assert trainer.updates > 0 and int(trainer.state.step) == trainer.updates


def actor_processes():
    """Live descendant processes of this test process, other than multiprocessing's tracker."""
    return [p for p in psutil.Process().children(recursive=True)
            if p.is_running() and p.status() != psutil.STATUS_ZOMBIE
            and "resource_tracker" not in " ".join(p.cmdline())]


def test_config_errors_name_the_field():
    config = collector.default_config()
    config.backend = "mpi"
    with pytest.raises(ValueError, match="train.actors.backend"):
        collector.validate_config(config)
    config = collector.default_config()
    config.num_actors = 0
    with pytest.raises(ValueError, match="num_actors"):
        collector.validate_config(config)
    with pytest.raises(ValueError, match="inline"):
        collector.make_pool(None, collector.default_config(), None, 0, 0)


def test_policy_snapshot_is_a_host_copy_without_optimizer_state():
    config = tiny_config("unused").latent_sac
    config.measurements = ()                                          # images only
    state = latent_sac.init(jax.random.key(0), config, {"camera": (16, 16, 3), "lidar": (16, 16, 3),
                                                   "birdeye": (16, 16, 3)}, 2)
    snapshot = actors.policy_snapshot(state)
    leaves = jax.tree_util.tree_leaves_with_path(snapshot)
    assert all(isinstance(leaf, np.ndarray) for _, leaf in leaves)
    assert all(leaf.shape == () for path, leaf in leaves if "opt_state" in jax.tree_util.keystr(path))
    np.testing.assert_array_equal(jax.tree.leaves(snapshot.actor.params)[0],
                                  np.asarray(jax.tree.leaves(state.actor.params)[0]))


def test_thread_backend_collects_exactly_and_trains(tmp_path):
    trainer = training.Trainer(actor_config(tmp_path, "thread"))
    trainer.run()
    check_run(trainer, 40)
    assert trainer.timings["train"] > 0 and trainer.timings["actor_env"] > 0
    assert not trainer.collector.events


def test_actor_run_resumes_from_its_checkpoint(tmp_path):
    first = training.Trainer(actor_config(tmp_path, "thread", total_steps=20))
    first.run()
    resumed = training.Trainer(actor_config(tmp_path, "thread", total_steps=30),
                               run_dir=first.run_dir, resume=True)
    assert resumed.step == 20 and resumed.updates == first.updates
    for old, new in zip(first.replay.shards, resumed.replay.shards):
        np.testing.assert_array_equal(old.state_dict()["data"]["camera"],
                                      new.state_dict()["data"]["camera"])
    resumed.run()
    assert resumed.step == 30 and resumed.updates > first.updates
    inline = tiny_config(tmp_path, total_steps=30)
    inline.train.actors.num_actors = 2      # the same shard count: only the backend differs
    with pytest.raises(ValueError, match="backend='thread'"):
        training.Trainer(inline, run_dir=first.run_dir, resume=True)


def _kill_and_stop(trainer, events):
    """Kills actor 0 at step 12 and freezes actor 1 (SIGSTOP: a hang) at step 30."""
    def wait_for(step):
        while trainer.step < step:
            time.sleep(0.02)
    wait_for(12)
    events["received_before_kill"] = trainer.collector.pool.received[0]
    os.kill(trainer.collector.pool.processes[0].pid, signal.SIGKILL)
    wait_for(30)
    os.kill(trainer.collector.pool.processes[1].pid, signal.SIGSTOP)
    events["pool"] = trainer.collector.pool


def test_process_backend_restarts_dead_and_hung_actors_without_losing_steps(tmp_path):
    # Long enough that actor 0 alone cannot finish the run before actor 1's hang is detected:
    # after step 30 it must send 370 steps, > 8 s even at 45 steps/s (the tiny config's rate on an
    # idle 2-core machine with the tests' unoptimised XLA build), against the 4 s timeout. Actor 0
    # alone keeps the pool's queue full (back-pressure) most of that time: the hang must be
    # detected all the same (it was not, while back-pressure refreshed every actor's clock).
    total = 400
    config = actor_config(tmp_path, "process", total_steps=total, actor_timeout_s=4.0)
    config.replay.capacity = 4 * total        # every step is kept, even if one actor sent nearly all
    trainer = training.Trainer(config)
    events = {}
    faults = threading.Thread(target=_kill_and_stop, args=(trainer, events), daemon=True)
    faults.start()
    trainer.run()
    faults.join(timeout=5)
    check_run(trainer, total)
    joined = "\n".join(trainer.collector.events)
    assert "process actor 0 (incarnation 0) exited" in joined
    assert "process actor 1 (incarnation 0) sent nothing" in joined
    versions0, first0, _ = stored_records(trainer)[0]
    # Every step actor 0 sent before it died is stored, then its new incarnation's episode.
    assert int((~first0).sum()) >= events["received_before_kill"]
    assert first0[1:].sum() >= 1
    pids = events["pool"].pids
    assert len(pids) == 4                               # 2 actors + 2 restarts
    assert not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                   for pid in pids)
    assert actor_processes() == []


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM])
def test_ctrl_c_or_sigterm_checkpoints_and_stops_every_actor_process(tmp_path, signum):
    trainer = training.Trainer(actor_config(tmp_path, "process", total_steps=100_000))
    seen = {}

    def press_ctrl_c():
        while trainer.step < 3:
            time.sleep(0.02)
        seen["pids"] = list(trainer.collector.pool.pids)
        os.kill(os.getpid(), signum)            # what Ctrl-C in the terminal / a scheduler delivers

    threading.Thread(target=press_ctrl_c, daemon=True).start()
    with pytest.raises(training.Interrupted) as stop:
        trainer.run()
    assert stop.value.exit_code == 128 + signum
    assert len(seen["pids"]) == 2 and trainer.collector.pool is None
    assert trainer.checkpointer.latest_step() == trainer.step >= 3
    assert not any(psutil.pid_exists(pid) and psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
                   for pid in seen["pids"])
    assert actor_processes() == []


def test_ray_backend_collects_exactly_and_restarts_a_killed_actor(tmp_path):
    ray = pytest.importorskip("ray")
    total = 40
    trainer = training.Trainer(actor_config(tmp_path, "ray", total_steps=total))

    def kill_first_actor():
        while trainer.step < 12:
            time.sleep(0.02)
        ray.kill(trainer.collector.pool.handles[0], no_restart=True)

    killer = threading.Thread(target=kill_first_actor, daemon=True)
    killer.start()
    trainer.run()
    killer.join(timeout=5)
    # Under load a Ray actor's start-up (process, imports, compiling act) can outlast this tiny
    # run, so only the steps' bookkeeping is required of every actor that delivered.
    check_run(trainer, total, every_actor_delivers=False)
    assert any("ray actor 0 (incarnation 0) failed" in event for event in trainer.collector.events)
    assert not ray.is_initialized()                 # the local instance it started is shut down
