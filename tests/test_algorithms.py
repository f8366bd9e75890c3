"""The agent protocol: every registered algorithm through init, train_step, act and
initial_filter_state on tiny inputs, with the same signatures, metric names and capabilities."""

import re

import jax
import ml_collections
import numpy as np
import pytest

from jax_interp_drive import algorithms
from jax_interp_drive.baselines import dqn
from synthetic import random_batch

B, T, SIZE, A, STATE_DIM = 4, 4, 16, 2, 5
IMAGES = {"camera": (SIZE, SIZE, 3)}
RECURRENT = dict(inputs=("camera",), image_size=SIZE, feature_dim=16, lstm_size=8, output_dim=16,
                 hidden_dim=16, batch_size=B, seq_len=T)
CONFIGS = {
    "latent_sac": dict(inputs=("camera",), reconstruct=("camera",), image_size=SIZE, z1_dim=4, z2_dim=8,
                       feature_dim=16, hidden_dim=16, batch_size=B, model_batch=2, seq_len=T),
    "sac_state": dict(hidden_dim=16, batch_size=B, seq_len=T),
    **{name: RECURRENT for name in ("dqn", "ddpg", "td3", "sac")},
}
METRIC = re.compile(r"^(critic|actor|alpha|model|batch)/\w+(/\w+)?$|^loss/finite$")


def spec_of(name):
    return {"state": (STATE_DIM,)} if name == "sac_state" else IMAGES


def batch_of(name, seed=0):
    rng = np.random.default_rng(seed)
    if name == "sac_state":
        batch = random_batch({}, (B, T), seed, A)
        batch["state"] = rng.normal(size=(B, T, STATE_DIM)).astype(np.float32)
    else:
        batch = random_batch(IMAGES, (B, T), seed, A)
    if name == "dqn":                                  # DQN trains on rows of its action table
        batch["action"] = dqn.ACTIONS[rng.integers(0, dqn.NUM_ACTIONS, (B, T))]
    return batch


def observation_of(name, lead=()):
    rng = np.random.default_rng(1)
    if name == "sac_state":
        return {"state": rng.normal(size=lead + (STATE_DIM,)).astype(np.float32)}
    return {"camera": rng.integers(0, 256, lead + IMAGES["camera"], dtype=np.uint8)}


def test_the_registry_holds_every_agent_once():
    assert list(algorithms.ALGORITHMS) == ["latent_sac", "sac_state", "dqn", "ddpg", "td3", "sac"]
    with pytest.raises(ValueError, match=r"unknown agent 'ppo' \(known: latent_sac, sac_state, dqn"):
        algorithms.get("ppo")


@pytest.mark.parametrize("name", list(algorithms.ALGORITHMS))
def test_every_agent_implements_the_protocol(name):
    module = algorithms.get(name)
    assert isinstance(module, algorithms.Agent)
    assert module.CAPABILITIES <= set(algorithms.OPTIONAL)
    for optional in algorithms.OPTIONAL:              # declared exactly when implemented
        assert callable(getattr(module, optional, None)) == (optional in module.CAPABILITIES), optional
    defaults = module.default_config()
    assert isinstance(defaults, ml_collections.ConfigDict)
    assert {"batch_size", "seq_len", "inputs", "gamma"} <= set(defaults) and "sac_batch" not in defaults

    state = module.init(jax.random.key(0), CONFIGS[name], spec_of(name), A)
    state, metrics = module.train_step(state, batch_of(name), jax.random.key(1))
    metrics = jax.device_get(metrics)
    assert "critic/loss" in metrics and float(metrics["loss/finite"]) == 1.0
    for metric, value in metrics.items():
        assert METRIC.match(metric), metric
        assert value.shape == () and value.dtype == np.float32 and np.isfinite(value), metric
    assert int(state.step) == 1
    bad = {k: v for k, v in batch_of(name).items() if k != "reward"}
    with pytest.raises(ValueError, match=r"batch is missing \['reward'\]"):
        module.train_step(state, bad, jax.random.key(2))

    for lead in ((), (3,)):                          # one environment, and three at once
        filter_state = module.initial_filter_state(state, lead)
        prev_action = np.zeros(lead + (A,), np.float32)
        is_first = np.ones(lead, bool)
        actions = {}
        for deterministic in (False, True):
            action, next_filter = module.act(state, filter_state, observation_of(name, lead), prev_action,
                                             is_first, jax.random.key(3), deterministic=deterministic)
            assert action.shape == lead + (A,) and np.all(np.abs(np.asarray(action)) <= 1.0)
            assert jax.tree.structure(next_filter) == jax.tree.structure(filter_state)
            assert all(a.shape == b.shape for a, b in zip(jax.tree.leaves(next_filter), jax.tree.leaves(filter_state)))
            actions[deterministic] = np.asarray(action)
        if lead and name != "latent_sac":   # a batch row acts as one environment with its input alone
            # (not the latent agent: its filter samples the posterior, so rows differ by their noise)
            row = {key: value[1] for key, value in observation_of(name, lead).items()}
            single, _ = module.act(state, module.initial_filter_state(state), row, prev_action[1], True,
                                   jax.random.key(3), deterministic=True)
            np.testing.assert_allclose(actions[True][1], single, atol=1e-5)
