"""Recurrent baselines: updates on tiny configs, DQN's action table, TD3's delay, acting, learning."""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_interp_drive import algorithms
from jax_interp_drive.baselines import ddpg, dqn, recurrent, sac_lstm, td3
from jax_interp_drive.envs import DiscreteActions
import toy_task
from synthetic import random_batch as synthetic_batch

SIZE, B, T1 = 16, 16, 4
TINY = {"inputs": ("camera",), "image_size": SIZE, "feature_dim": 32, "lstm_size": 16, "output_dim": 32,
        "hidden_dim": 32, "batch_size": B, "seq_len": T1}
SPEC = {"camera": (SIZE, SIZE, 3)}
# DQN's learning check below uses exactly this config, so its update compiles once for the file.
DQN_TINY = {**TINY, "gamma": 0.9, "tau": 0.02}


def random_batch(seed: int, action_sampler=None) -> dict[str, np.ndarray]:
    """A (B, T1) batch with an episode start inside some windows and a terminal at the end of others."""
    batch = synthetic_batch(SPEC, (B, T1), seed)
    batch["is_first"][:, 0] = False
    batch["is_first"][::3, 1] = True
    batch["is_first"][1::4, -1] = True
    batch["is_terminal"][2::5, -1] = True
    if action_sampler:
        batch["action"] = action_sampler(np.random.default_rng(seed), (B, T1)).astype(np.float32)
    batch["action"][batch["is_first"]] = 0.0
    batch["reward"] *= ~batch["is_first"]
    return batch


def discrete_sampler(rng, shape):
    return dqn.ACTIONS[rng.integers(0, dqn.NUM_ACTIONS, shape)]


def jitted_update(module):
    return ddpg._train_step_jit if module is td3 else module._train_step_jit


def host(tree):
    return jax.tree.map(np.array, tree)


CASES = {"dqn": (dqn, DQN_TINY), "ddpg": (ddpg, TINY), "td3": (td3, TINY), "sac": (sac_lstm, TINY)}


def groups(state):
    """Every parameter group (the critic's encoder and heads, the actor, log α) and the targets."""
    networks = dict(state.critic.params)
    if state.actor is not None:
        networks["actor"] = state.actor.params
    if state.alpha is not None:
        networks["log_alpha"] = state.alpha.params
    return host((networks, state.target))


@pytest.fixture(scope="module")
def runs():
    """Per algorithm: parameter snapshots before and after each of 3 updates, metrics, compiles."""
    results = {}
    for name, (module, config) in CASES.items():
        state = module.init(jax.random.key(0), config, SPEC, 2)
        sampler = discrete_sampler if module is dqn else None
        snapshots, metrics = [groups(state)], []
        compiled_before = jitted_update(module)._cache_size()
        for step in range(3):
            state, step_metrics = module.train_step(state, random_batch(step, sampler), jax.random.key(step))
            snapshots.append(groups(state))
            metrics.append(host(step_metrics))
        results[name] = {"state": state, "snapshots": snapshots, "metrics": metrics,
                         "compiles": jitted_update(module)._cache_size() - compiled_before}
    return results


def changed(before, after) -> bool:
    return any(not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))


@pytest.mark.parametrize("name", list(CASES))
def test_update_is_finite_changes_every_network_and_compiles_once(runs, name):
    run = runs[name]
    assert run["compiles"] == 1  # one compilation for 3 calls (the fixture runs before any other update)
    for metrics in run["metrics"]:
        assert metrics and all(np.isfinite(v) and v.shape == () and v.dtype == np.float32 for v in metrics.values())
    (params0, targets0), (params3, targets3) = run["snapshots"][0], run["snapshots"][-1]
    for group in params0:
        assert changed(params0[group], params3[group]), group
    for group in targets0:
        assert changed(targets0[group], targets3[group]), group
    assert int(run["state"].step) == 3


def test_td3_delays_actor_and_target_updates(runs):
    snapshots = runs["td3"]["snapshots"]
    actor = [params["actor"] for params, _ in snapshots]
    critic = [params["critic"] for params, _ in snapshots]
    targets = [targets for _, targets in snapshots]
    assert [m["actor/updated"] for m in runs["td3"]["metrics"]] == [0.0, 1.0, 0.0]
    assert not changed(actor[0], actor[1]) and not changed(targets[0], targets[1])  # off-step
    assert changed(actor[1], actor[2]) and changed(targets[1], targets[2])  # on-step
    assert not changed(actor[2], actor[3]) and not changed(targets[2], targets[3])  # off-step
    assert all(changed(critic[i], critic[i + 1]) for i in range(3))  # the critic learns every step


def test_ddpg_updates_actor_every_step(runs):
    assert [m["actor/updated"] for m in runs["ddpg"]["metrics"]] == [1.0, 1.0, 1.0]


def test_configs_hold_the_papers_settings():
    assert (dqn.default_config().lr, dqn.default_config().epsilon, dqn.default_config().td_loss) == (1e-3, 0.1, "huber")
    d, t = ddpg.default_config(), td3.default_config()
    assert (d.td_loss, d.exploration_noise, d.noise_damping, d.num_critics, d.policy_delay) == ("huber", 0.2, 0.15, 1, 1)
    assert (t.num_critics, t.policy_delay, t.target_noise, t.target_noise_clip, t.exploration_noise,
            t.noise_damping) == (2, 2, 0.2, 0.5, 0.1, 1.0)
    for module in (dqn, ddpg, td3, sac_lstm):
        c = module.default_config()
        assert (c.batch_size, c.seq_len, c.gamma, c.tau, c.lstm_size, c.output_dim) == (256, 11, 0.99, 0.005, 40, 100)
    assert algorithms.get("sac") is sac_lstm
    with pytest.raises(ValueError, match="unknown agent 'ppo'"):
        algorithms.get("ppo")


class _BoxEnv(gym.Env):
    """The bare minimum DiscreteActions wraps (no config: the default 3 m/s², 0.3 rad)."""

    action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)


def test_dqn_action_table_round_trip_and_unknown_action():
    wrapper = DiscreteActions(_BoxEnv())
    for index in range(dqn.NUM_ACTIONS):
        np.testing.assert_array_equal(dqn.ACTIONS[index], wrapper.action_to_continuous(index))
    expected = np.array([[a / 3.0, s / 0.3] for a in (-3.0, 0.0, 3.0) for s in (-0.2, 0.0, 0.2)], np.float32)
    assert sorted(map(tuple, dqn.ACTIONS.tolist())) == sorted(map(tuple, expected.tolist()))
    indices = np.arange(dqn.NUM_ACTIONS)
    np.testing.assert_array_equal(dqn.action_to_index(np.asarray(dqn.index_to_action(indices))), indices)
    np.testing.assert_array_equal(dqn.action_to_index(dqn.ACTIONS[[3, 3]] + 1e-5), [3, 3])  # within tolerance
    with pytest.raises(ValueError, match=r"action \[0.5, 0.0\] is not one of DQN's 9"):
        dqn.action_to_index(np.array([[1.0, 0.0], [0.5, 0.0]]))


def test_dqn_update_rejects_a_batch_of_continuous_actions():
    state = dqn.init(jax.random.key(0), DQN_TINY, SPEC, 2)
    with pytest.raises(ValueError, match="is not one of DQN's 9 discrete actions"):
        dqn.train_step(state, random_batch(0), jax.random.key(0))


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="input 'lidar' is not in the observation spec"):
        td3.init(jax.random.key(0), {**TINY, "inputs": ("camera", "lidar")}, SPEC, 2)
    with pytest.raises(ValueError, match="observation 'camera' has shape"):
        sac_lstm.init(jax.random.key(0), TINY, {"camera": (32, 32, 3)}, 2)
    with pytest.raises(ValueError, match="unknown config key 'config.lstm'"):
        ddpg.init(jax.random.key(0), {"lstm": 3}, SPEC, 2)
    with pytest.raises(ValueError, match=r"input 'speed' is not in the observation spec .*env.measurements"):
        dqn.init(jax.random.key(0), {**DQN_TINY, "measurements": ("speed",)}, SPEC, 2)
    with pytest.raises(ValueError, match="measurement 'speed' must be a vector"):
        sac_lstm.init(jax.random.key(0), {**TINY, "measurements": ("speed",)}, {**SPEC, "speed": (1, 1)}, 2)
    with pytest.raises(ValueError, match="config.measurements must be observation names not in config.inputs"):
        ddpg.init(jax.random.key(0), {**TINY, "measurements": ("camera",)}, SPEC, 2)
    with pytest.raises(ValueError, match="td_loss"):
        ddpg.init(jax.random.key(0), {**TINY, "td_loss": "l1"}, SPEC, 2)
    batch = random_batch(0)
    del batch["is_terminal"]
    with pytest.raises(ValueError, match=r"batch is missing \['is_terminal'\]"):
        ddpg.train_step(ddpg.init(jax.random.key(0), TINY, SPEC, 2), batch, jax.random.key(0))


def test_window_features_reset_where_is_first():
    """Features after an episode start do not depend on the steps before it."""
    config = recurrent.make_config(ddpg.default_config(), TINY)
    params = recurrent.init_encoder(jax.random.key(1), config, recurrent.input_spec(config, SPEC), 2)
    features_of = jax.jit(lambda batch: recurrent.window_features(params, config, batch))
    batch = random_batch(3)
    batch["is_first"][:] = False
    batch["is_first"][:, 2] = True
    features = features_of(batch)  # (B, T1, H)
    tail = features_of({k: v[:, 2:] for k, v in batch.items()})
    np.testing.assert_allclose(features[:, 2:], tail, atol=1e-5)
    other = {**batch, "camera": batch["camera"][::-1].copy()}
    other["camera"][:, 2:] = batch["camera"][:, 2:]
    np.testing.assert_allclose(jax.jit(lambda b: recurrent.features_at(params, config, b, 1))(batch),
                               features[:, -2], atol=1e-5)  # h[T-1] without encoding step T
    other_features = features_of(other)
    np.testing.assert_allclose(other_features[:, 2:], tail, atol=1e-5)
    assert not np.allclose(features[:, 1], other_features[:, 1])


def test_last_transition_and_td_loss_by_hand():
    batch = {"action": np.arange(12, dtype=np.float32).reshape(2, 3, 2), "reward": np.array([[0, 1, 2], [0, 3, 4.0]]),
             "is_first": np.array([[1, 0, 0], [1, 0, 1]], bool), "is_terminal": np.array([[0, 0, 1], [0, 0, 0]], bool)}
    last = recurrent.last_transition(batch, 0.9)
    np.testing.assert_allclose(last.action, [[4, 5], [10, 11]])
    np.testing.assert_allclose(last.reward, [2, 4])
    np.testing.assert_allclose(last.discount, [0.0, 0.9])
    np.testing.assert_allclose(last.weight, [1.0, 0.0])
    prediction, target = jnp.array([[0.5, 2.0, 3.0], [1.0, 1.0, 1.0]]), jnp.array([0.0, 0.0, 0.0])
    weight = jnp.array([1.0, 1.0, 0.0])
    # Huber δ=1: 0.125 and 1.5 (mean 0.8125) for critic 1; 0.5, 0.5 for critic 2.
    np.testing.assert_allclose(recurrent.td_loss(prediction, target, weight, "huber"), 0.8125 + 0.5, rtol=1e-6)
    np.testing.assert_allclose(recurrent.td_loss(prediction, target, weight, "squared"), (0.125 + 2.0) / 2 + 0.5,
                               rtol=1e-6)


@pytest.mark.parametrize("name", list(CASES))
def test_act_range_and_is_first_resets_the_carry(runs, name):
    module, state = CASES[name][0], runs[name]["state"]
    observations = random_batch(7)["camera"][0]  # (T1, S, S, 3)
    fresh = module.initial_filter_state(state)
    previous = np.array([0.3, -0.6], np.float32)

    def step(filter_state, t, is_first):  # the same key for the same t: exploration is reproducible
        return module.act(state, filter_state, {"camera": observations[t]}, previous, is_first, jax.random.key(t))

    filter_state = fresh
    for t in range(T1 - 1):
        action, filter_state = step(filter_state, t, t == 0)
        assert action.shape == (2,) and action.dtype == jnp.float32 and np.all(np.abs(action) <= 1.0)
        if module is dqn:
            dqn.action_to_index(np.asarray(action))  # a row of the table
    assert np.abs(np.asarray(filter_state.carry[1])).sum() > 0
    reset_action, reset_filter = step(filter_state, T1 - 1, True)
    fresh_action, fresh_filter = step(fresh, T1 - 1, True)
    np.testing.assert_allclose(reset_action, fresh_action, atol=1e-6)
    for reset, zero in zip(jax.tree.leaves(reset_filter), jax.tree.leaves(fresh_filter)):
        np.testing.assert_allclose(reset, zero, atol=1e-6)
    _, continued = step(filter_state, T1 - 1, False)
    assert not np.allclose(continued.carry[0], fresh_filter.carry[0])


def test_ddpg_ou_noise_follows_its_recursion_and_resets(runs):
    state = runs["ddpg"]["state"]
    observation = {"camera": random_batch(8)["camera"][0, 0]}
    previous = np.zeros(2, np.float32)
    sigma, damping = 0.2, 0.15
    filter_state = ddpg.initial_filter_state(state)
    _, filter_state = ddpg.act(state, filter_state, observation, previous, True, jax.random.key(1))
    first = np.asarray(jax.random.normal(jax.random.key(1), (2,)))
    np.testing.assert_allclose(filter_state.noise, sigma * first, rtol=1e-5)
    _, filter_state = ddpg.act(state, filter_state, observation, previous, False, jax.random.key(2))
    second = np.asarray(jax.random.normal(jax.random.key(2), (2,)))
    np.testing.assert_allclose(filter_state.noise, (1 - damping) * sigma * first + sigma * second, rtol=1e-5)
    _, filter_state = ddpg.act(state, filter_state, observation, previous, True, jax.random.key(1))
    np.testing.assert_allclose(filter_state.noise, sigma * first, rtol=1e-5)  # reset at the episode start


def test_dqn_learns_the_toy_task():
    """DQN on the point-mass task beats uniformly random discrete actions by a wide margin."""
    env, rng = toy_task.PointMassEnv(SIZE, seed=0), np.random.default_rng(0)
    key, init_key = jax.random.split(jax.random.key(0))
    state = dqn.init(init_key, DQN_TINY, SPEC, 2)
    store, filter_state = toy_task.StepStore(), dqn.initial_filter_state(state)
    observation, prev_action, is_first, reward = env.reset(), np.zeros(2, np.float32), True, 0.0
    env_steps, random_steps = 800, 200
    for step in range(env_steps):
        store.add(observation, prev_action, reward, is_first)
        key, act_key, train_key = jax.random.split(key, 3)
        action, filter_state = dqn.act(state, filter_state, observation, prev_action, is_first, act_key)
        if step < random_steps:
            action = discrete_sampler(rng, ())
        observation, reward, truncated = env.step(np.asarray(action))
        prev_action, is_first = np.asarray(action, np.float32), False
        if truncated:
            store.add(observation, prev_action, reward, False)
            observation, prev_action, is_first, reward = env.reset(), np.zeros(2, np.float32), True, 0.0
        if step >= random_steps:
            state, _ = dqn.train_step(state, store.sample(rng, B, T1), train_key)
    eval_env = toy_task.PointMassEnv(SIZE, seed=123)
    learned = toy_task.evaluate(eval_env, toy_task.policy(dqn, state, jax.random.key(5)), episodes=20)
    random_return = toy_task.evaluate(eval_env, lambda *_: discrete_sampler(rng, ()), episodes=20)
    assert learned > random_return + 6.0, (learned, random_return)


MEASURED_SPEC = {**SPEC, "speed": (1,)}


@pytest.mark.parametrize("name", list(CASES))
def test_speedometer_is_read_acted_on_and_trained(name):
    """With ``measurements=("speed",)`` (the latent agent's third input) a baseline inits, trains a
    step on batches that carry the speed, and its features and action change with the speed."""
    module, tiny = CASES[name]
    config = {**tiny, "measurements": ("speed",)}
    state = module.init(jax.random.key(0), config, MEASURED_SPEC, 2)
    assert state.observations["speed"] == ((1,), jnp.float32)
    assert "measurement_speed" in state.critic.params["encoder"]["params"]
    batch = random_batch(0, discrete_sampler if module is dqn else None)
    batch["speed"] = np.random.default_rng(0).uniform(0, 1, (B, T1, 1)).astype(np.float32)
    with pytest.raises(ValueError, match=r"batch is missing \['speed'\]"):
        module.train_step(state, {k: v for k, v in batch.items() if k != "speed"}, jax.random.key(0))
    state, metrics = module.train_step(state, batch, jax.random.key(0))
    assert all(np.isfinite(v) for v in host(metrics).values()) and int(state.step) == 1
    frozen = recurrent.make_config(module.default_config(), config)
    encoder = state.critic.params["encoder"]
    camera = random_batch(9)["camera"][0, 0]
    previous = np.zeros(2, np.float32)

    def features(speed):
        return recurrent.filter_step(encoder, frozen, recurrent.zero_carry(frozen),
                                     {"camera": camera, "speed": np.array([speed], np.float32)}, previous, True)[0]

    assert not np.allclose(features(0.0), features(1.0))
    actions = [np.asarray(module.act(state, module.initial_filter_state(state),
                                     {"camera": camera, "speed": np.array([speed], np.float32)},
                                     previous, True, jax.random.key(1), deterministic=True)[0])
               for speed in np.linspace(0.0, 3.0, 7)]
    assert all(a.shape == (2,) and np.all(np.abs(a) <= 1.0) for a in actions)
    if module is dqn:   # a discrete greedy choice may stay on one row: its Q-values must move
        q = [np.asarray(dqn.Q_HEAD.apply(state.critic.params["q"], features(v))) for v in (0.0, 3.0)]
        assert not np.allclose(*q)
    else:
        assert any(not np.allclose(actions[0], a) for a in actions[1:])


def test_dqn_reward_scale_scales_the_reward_in_the_td_target():
    batch = random_batch(4, discrete_sampler)
    targets = {}
    for scale in (1.0, 0.1):
        state = dqn.init(jax.random.key(0), {**DQN_TINY, "reward_scale": scale}, SPEC, 2)
        _, metrics = dqn.train_step(state, batch, jax.random.key(0))
        targets[scale] = float(metrics["critic/target_q"])
    weight = 1.0 - batch["is_first"][:, -1]
    mean_reward = float((batch["reward"][:, -1] * weight).sum() / weight.sum())
    # y = scale · r + discount · max Q̄: the same state, so only the reward term differs
    np.testing.assert_allclose(targets[1.0] - targets[0.1], 0.9 * mean_reward, rtol=1e-4, atol=1e-6)
    with pytest.raises(ValueError, match="config.reward_scale must be > 0"):
        dqn.init(jax.random.key(0), {**DQN_TINY, "reward_scale": 0.0}, SPEC, 2)
