"""Data-parallel learner: on 2 forced host devices the sharded step equals the unsharded one,
for latent SAC over two steps and for every registered agent over one.

Runs in a subprocess with XLA_FLAGS=--xla_force_host_platform_device_count=2 so the rest of the
suite keeps one device. Tolerance: parameters and optimizer states within atol 2e-5 + rtol 1e-4
after two steps (the sharded step sums the batch in another order; Adam's first steps are
sign-like, so near-zero gradients may differ by ~lr · 1e-1 at most in a handful of elements).
"""

import json
import os
import subprocess
import sys
import textwrap

import jax
import pytest

from jax_interp_drive import algorithms, sharding

SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from test_training import tiny_config
    from synthetic import random_batch
    from jax_interp_drive import latent_sac, sharding

    assert len(jax.devices()) == 2, jax.devices()
    config = tiny_config("unused").latent_sac
    config.measurements = ()                                          # images only
    spec = {name: (16, 16, 3) for name in ("camera", "lidar", "birdeye")}
    lead = (config.batch_size, config.seq_len)                        # (4, 4)
    batches = [random_batch(spec, lead, seed) for seed in (0, 1)]
    keys = [jax.random.key(1), jax.random.key(2)]
    initial = jax.device_get(latent_sac.init(jax.random.key(0), config, spec, 2))

    plain = sharding.make_learner(latent_sac.train_step, None)
    state = plain.place_state(jax.device_put(initial))
    for b, k in zip(batches, keys):
        state, plain_metrics = plain.train_step(state, b, k)
    plain_state = jax.device_get(state)

    learner = sharding.make_learner(latent_sac.train_step, {"num_devices": -1})
    state = learner.place_state(initial)
    for b, k in zip(batches, keys):
        state, metrics = learner.train_step(state, b, k)
    replicated = all(leaf.sharding.is_fully_replicated and len(leaf.sharding.device_set) == 2
                     for leaf in jax.tree.leaves(state))
    sharded_batch = learner.shard_batch(batches[0])["camera"]
    shard_rows = sorted(s.data.shape[0] for s in sharded_batch.addressable_shards)
    errors = []
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(plain_state),
                            jax.tree.leaves(jax.device_get(state))):
        a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
        bound = 2e-5 + 1e-4 * np.abs(a)
        errors.append((float(np.max(np.abs(a - b) - bound, initial=-1.0)), jax.tree_util.keystr(path)))
    metric_error = max(abs(float(plain_metrics[k]) - float(metrics[k]))
                       - 1e-3 * abs(float(plain_metrics[k])) for k in plain_metrics)
    try:
        learner.train_step(state, {k: v[:3] for k, v in batches[0].items()}, keys[0])
        odd = "no error"
    except ValueError as error:
        odd = str(error)
    print(json.dumps({"replicated": replicated, "shard_rows": shard_rows, "worst": max(errors),
                      "metric_rel_error": metric_error, "steps": int(state.step), "odd": odd}))
""")


# One train step of every registered agent, plain and under the data-parallel learner, on tiny
# configs and a batch of 4 windows (2 per device); prints name -> (steps, the largest metric
# difference beyond 1e-3 relative, the metric names).
AGENTS_SCRIPT = textwrap.dedent("""
    import json, sys
    import jax, numpy as np
    sys.path.insert(0, sys.argv[1])
    from synthetic import random_batch
    from jax_interp_drive import algorithms, sharding
    from jax_interp_drive.baselines import dqn

    assert len(jax.devices()) == 2, jax.devices()
    lead = (4, 4)
    images = {"camera": (16, 16, 3), "lidar": (16, 16, 3), "birdeye": (16, 16, 3)}
    recurrent = {"inputs": ("camera",), "image_size": 16, "feature_dim": 16, "lstm_size": 8,
                 "output_dim": 16, "hidden_dim": 16, "batch_size": 4, "seq_len": 4}
    configs = {"latent_sac": dict(image_size=16, z1_dim=4, z2_dim=8, feature_dim=16, hidden_dim=16,
                                  batch_size=4, model_batch=2, seq_len=4),
               "sac_state": dict(hidden_dim=16, batch_size=4, seq_len=4)}
    results = {}
    for name, module in algorithms.ALGORITHMS.items():
        batch = random_batch(images, lead, 0)
        spec = dict(images)
        if name == "sac_state":
            spec = {"state": (5,)}
            batch["state"] = np.random.default_rng(0).normal(size=lead + (5,)).astype(np.float32)
        if name == "dqn":
            batch["action"] = dqn.ACTIONS[np.random.default_rng(0).integers(0, dqn.NUM_ACTIONS, lead)]
        initial = jax.device_get(module.init(jax.random.key(0), configs.get(name, recurrent), spec, 2))
        plain = sharding.make_learner(module.train_step, None)
        _, plain_metrics = plain.train_step(plain.place_state(jax.device_put(initial)), batch, jax.random.key(1))
        learner = sharding.make_learner(module.train_step, {"num_devices": -1})
        state, metrics = learner.train_step(learner.place_state(initial), batch, jax.random.key(1))
        plain_metrics, metrics = jax.device_get((plain_metrics, metrics))
        excess = max(abs(float(plain_metrics[k]) - float(metrics[k])) - 1e-3 * abs(float(plain_metrics[k]))
                     for k in plain_metrics)
        results[name] = [int(state.step), excess, sorted(metrics)]
    print(json.dumps(results))
""")


def run_on_two_devices(script: str) -> dict:
    """Runs ``script`` in a subprocess that sees 2 forced host devices; its last stdout line as JSON."""
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"  # and conftest's
    environment = dict(os.environ, XLA_FLAGS=flags.strip(), JAX_PLATFORMS="cpu")
    tests_dir = os.path.dirname(__file__)
    result = subprocess.run([sys.executable, "-c", script, tests_dir], capture_output=True,
                            text=True, timeout=600, env=environment, cwd=os.path.dirname(tests_dir))
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads(result.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_device_result():
    return run_on_two_devices(SCRIPT)


@pytest.fixture(scope="module")
def every_agent_result():
    return run_on_two_devices(AGENTS_SCRIPT)


def test_sharded_step_equals_unsharded(two_device_result):
    worst_excess, path = two_device_result["worst"]
    assert worst_excess <= 0.0, f"{path} differs by {worst_excess} beyond the tolerance"
    assert two_device_result["metric_rel_error"] < 1e-4        # |a − b| − 1e-3 |a|
    assert two_device_result["steps"] == 2


def test_sharded_state_stays_replicated_and_batch_is_split(two_device_result):
    assert two_device_result["replicated"]
    assert two_device_result["shard_rows"] == [2, 2]          # 4 windows over 2 devices


def test_indivisible_batch_is_refused(two_device_result):
    assert "batch size 3 is not divisible by the 2 devices" in two_device_result["odd"]


@pytest.mark.parametrize("name", list(algorithms.ALGORITHMS))
def test_every_agent_steps_under_the_data_parallel_learner(every_agent_result, name):
    steps, excess, metric_names = every_agent_result[name]
    assert steps == 1
    assert excess <= 1e-4, f"{name}: sharded metrics differ from unsharded by {excess} beyond 1e-3 relative"
    assert "loss/finite" in metric_names and "critic/loss" in metric_names


def test_single_device_config_errors():
    assert isinstance(sharding.make_learner(lambda *a: a, None), sharding.Learner)
    with pytest.raises(ValueError, match="num_devices=5"):
        sharding.make_learner(lambda *a: a, {"num_devices": 5})
    with pytest.raises(ValueError, match="unknown config key 'train.sharding.devices'"):
        sharding.make_learner(lambda *a: a, {"devices": 2})
    with pytest.raises(ValueError, match="process_id=2"):
        sharding.make_learner(lambda *a: a, {"num_devices": -1, "coordinator_address": "h:1",
                                             "num_processes": 2, "process_id": 2})
    assert len(jax.devices()) == 1                             # the suite itself keeps one device
