"""Scale-out with real processes: a data-parallel learner over 2 JAX processes (gloo CPU
collectives, a local coordinator) equals the 1-process learner on the same global batches, and a
2-node Ray cluster (separate ``ray start`` nodes) runs actors on the node that offers their
resource, with replay verified against the actors' own counters and checksums."""

import json
import shutil
import sys
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

import two_process_learner  # noqa: E402


def gloo_unavailable() -> str:
    """Why gloo CPU collectives cannot be used here ("" where they can)."""
    from jax._src.lib import _jax

    return "" if hasattr(_jax, "make_gloo_tcp_collectives") else "this jaxlib has no gloo CPU collectives"


def test_two_process_learner_equals_one_process(tmp_path):
    reason = gloo_unavailable()
    if reason:
        pytest.skip(reason)
    for processes in (1, 2):
        two_process_learner.launch(processes, shards=2, steps=3, size="oracle", out=str(tmp_path),
                                   timeout=300)
    match = two_process_learner.compare(str(tmp_path))
    assert match["leaves"] > 10
    assert match["processes_identical"]                 # replicated state, bit for bit
    assert match["worst_excess"] <= 0.0, match          # |a - b| <= 2e-5 + 1e-4 |a| everywhere
    seconds = json.loads((tmp_path / "seconds_2_1.json").read_text())
    assert len(seconds) == 3


@pytest.mark.slow
def test_ray_cluster_places_actors_on_the_resource_node_and_replay_matches_them(tmp_path):
    ray = pytest.importorskip("ray", reason="the ray extra is not installed: pip install -e '.[ray]'")
    import ray_cluster
    from jax_interp_drive import training
    from test_actors import actor_config

    port = ray_cluster.free_port()
    root = Path(tempfile.mkdtemp(prefix="rt", dir="/tmp"))          # short: Ray's socket paths
    nodes = [ray_cluster.Node(f"{root}/h", port, head=True, cpus=1, resources={}),
             ray_cluster.Node(f"{root}/w", port, head=False, cpus=2, resources={"actor_node": 2})]
    try:
        nodes[0].start()
        ray_cluster.wait_for(lambda: (root / "h" / "ray_current_cluster").exists(), 120, "head start")
        nodes[1].start()
        ray.init(address=f"127.0.0.1:{port}", log_to_driver=False, configure_logging=False)
        ray_cluster.wait_for(lambda: len(ray_cluster.alive_nodes(ray)) == 2, 120, "the worker joining")
        worker = next(n["NodeID"] for n in ray.nodes() if "actor_node" in n["Resources"])
        total = 24
        config = actor_config(tmp_path, "ray", total_steps=total, ray_address=f"127.0.0.1:{port}",
                              ray_actor_resource="actor_node")
        config.train.actors.num_actors = 1                          # one actor start-up, not two
        trainer = training.Trainer(config)
        trainer.run()
        stats = trainer.collector.stats
        assert set(stats["steps_by_node"]) == {worker}              # every step from the worker
        assert sum(stats["steps_by_node"].values()) >= total
        delivered = [row for row in stats["replay"] if row["stored"]]
        assert delivered and all(row["checksum_matches"] and row["stored"] == row["handed_over"]
                                 and row["duplicates"] == row["gaps"] == 0 for row in delivered)
        assert sum(stats["steps"]) == trainer.step == total
        saved = json.loads((trainer.run_dir / "actors.json").read_text())
        assert saved["checksums"] == stats["checksums"]
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for node in reversed(nodes):
            if node.process is not None:
                node.stop()
    assert not any(p.is_running() for node in nodes for p in node.processes())
    shutil.rmtree(root, ignore_errors=True)                         # the nodes' temp dirs and logs


def test_bad_cpu_collectives_is_refused_by_name():
    from jax_interp_drive import sharding

    with pytest.raises(ValueError, match="train.sharding.cpu_collectives='glue'"):
        sharding.make_learner(lambda *a: a, {"num_devices": -1, "coordinator_address": "localhost:1",
                                             "num_processes": 2, "process_id": 0,
                                             "cpu_collectives": "glue"})


def test_pool_drops_duplicates_counts_gaps_and_replay_verifies_against_actor_checksums():
    import ml_collections
    import numpy as np

    from jax_interp_drive import actors, collector
    from jax_interp_drive.replay import ActorReplay

    rng = np.random.default_rng(0)

    def record(t):
        return {"camera": rng.integers(0, 256, (2, 2, 3), dtype=np.uint8),
                "action": np.zeros(2, np.float32) if t == 0 else rng.uniform(-1, 1, 2).astype(np.float32),
                "reward": 0.0 if t == 0 else float(rng.normal()), "is_first": t == 0,
                "is_terminal": False, "is_truncated": False,
                "policy_version": np.int32(0), "actor": np.int16(0)}

    config = ml_collections.ConfigDict({"train": {"random_steps": 0}})
    pool = actors.ActorPool(config, collector.default_config(), None, 0, 0)
    records = [record(t) for t in range(6)]
    # incarnation 0 sends 0, 1, 1 (a duplicate), 3 (record 2 never arrived); incarnation 1 starts at 0
    sent = [(0, 0, records[0]), (0, 1, records[1]), (0, 1, records[1]), (0, 3, records[2]),
            (1, 0, records[3]), (1, 1, records[4])]
    for incarnation, counter, rec in sent:
        pool.messages.put((0, rec, None, {}, (incarnation, counter, actors.record_checksum(rec))))
    replay = ActorReplay(1, 50, 2, {"camera": (2, 2, 3)}, 2, seed=np.random.default_rng(1))
    while (message := pool.get(timeout=0.01)) is not None:
        replay.add(message[0], message[1])
    stats = pool.stats()
    assert stats["records"] == [5] and stats["steps"] == [4]       # the duplicate dropped
    assert stats["duplicates"] == [1] and stats["gaps"] == [1]
    [row] = actors.verify_replay(stats, replay)
    assert row["stored"] == row["handed_over"] == 5 and row["checksum_matches"]
    replay.shards[0].state_dict()["data"]["camera"][2, 0, 0, 0] ^= 1   # a half-written record
    assert actors.verify_replay(stats, replay)[0]["checksum_matches"] is False
    assert actors.record_checksum(records[1]) != actors.record_checksum(records[2])
