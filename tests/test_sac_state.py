"""The privileged-state oracle: the env's state vector, and SAC on it (sac_state)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_interp_drive import envs, sac_state
from jax_interp_drive.envs import urban

TINY = dict(hidden_dim=32, batch_size=16, seq_len=2)


def make_env(**overrides):
    return urban.UrbanEnv({"num_vehicles": 20, "observe_state": True,
                           "sensors": {"image_size": 16}, **overrides})


def test_state_is_observed_only_on_request():
    assert "state" not in urban.UrbanEnv({"num_vehicles": 0, "sensors": {"image_size": 16}}).observation_space.spaces
    env = make_env()
    obs, _ = env.reset(seed=0)
    assert env.observation_space["state"].shape == (urban.STATE_DIM,) == obs["state"].shape
    assert obs["state"].dtype == np.float32 and env.observation_space.contains(obs)
    assert urban.STATE_DIM == 3 + 2 * 6 + 5 * 6 + 2


def _fields(state):
    out, start = {}, 0
    for name, size in urban.STATE_FIELDS:
        out[name] = state[start:start + size]
        start += size
    return out


def test_state_vector_against_the_simulation():
    env = make_env()
    obs, info = env.reset(seed=3)
    for _ in range(15):          # drive straight at moderate speed for a while
        obs, _, terminated, truncated, info = env.step(np.array([0.6, 0.0], np.float32))
        assert not (terminated or truncated)
    fields, ego = _fields(obs["state"]), env.ego
    np.testing.assert_allclose(fields["speed"], ego.speed / 8.0, rtol=1e-5)
    np.testing.assert_allclose(fields["lateral_offset"], info["lateral_offset"] / 2.0, atol=1e-5)
    assert abs(fields["heading_error"][0]) < 0.3
    # Route points ahead: 5 m apart along the route, so at most 5·k m away, roughly forward.
    points = fields["route_points"].reshape(6, 2) * 20.0
    distances = np.hypot(*points.T)
    assert np.all(distances <= 5.0 * np.arange(1, 7) + 1e-3) and np.all(np.diff(distances) > 0)
    assert points[0, 0] > 3.0
    # Vehicles: the nearest ones, in the ego frame (x forward, y left), recomputed here.
    others = [v for v in env.traffic.road.vehicles if v is not ego]
    rel = np.array([v.position for v in others]) - ego.position
    near = np.argsort(np.hypot(*rel.T))
    near = near[np.hypot(*rel[near].T) < 40.0][:6]
    cos, sin = np.cos(ego.heading), np.sin(ego.heading)
    expected = np.stack([rel[near] @ [cos, sin], rel[near] @ [-sin, cos]], -1) / 20.0
    vehicles = fields["vehicles"].reshape(6, 5)
    np.testing.assert_allclose(vehicles[:len(near), :2], expected, atol=1e-5)
    np.testing.assert_array_equal(vehicles[:, 4], np.arange(6) < len(near))
    distance, signal = fields["signal"]
    assert 0.0 < distance <= 1.0 and signal in (0.0, 0.5, 1.0)


def spec(dim=2):
    return {"state": (dim,)}


def test_init_refuses_what_it_cannot_read():
    with pytest.raises(ValueError, match="needs a 'state' observation"):
        sac_state.init(jax.random.key(0), TINY, {"camera": (16, 16, 3)}, 2)
    with pytest.raises(ValueError, match="sac_transitions \\+ n_step <= seq_len"):
        sac_state.init(jax.random.key(0), dict(TINY, n_step=2), spec(), 2)
    with pytest.raises(ValueError, match="unknown"):
        sac_state.init(jax.random.key(0), dict(TINY, bogus=1), spec(), 2)


def test_train_step_compiles_once_is_deterministic_and_validates():
    rng = np.random.default_rng(0)

    def batch():
        return {"state": rng.normal(size=(16, 2, 2)).astype(np.float32),
                "action": rng.uniform(-1, 1, (16, 2, 2)).astype(np.float32),
                "reward": rng.normal(size=(16, 2)).astype(np.float32),
                "is_first": np.zeros((16, 2), bool), "is_terminal": np.zeros((16, 2), bool)}

    batches = [batch() for _ in range(3)]
    before = sac_state._train_step_jit._cache_size()
    results = []
    for _ in range(2):
        state = sac_state.init(jax.random.key(0), TINY, spec(), 2)
        for i, b in enumerate(batches):
            state, metrics = sac_state.train_step(state, b, jax.random.key(i))
        results.append((state, metrics))
    assert sac_state._train_step_jit._cache_size() - before <= 1
    assert int(results[0][0].step) == 3 and float(results[0][1]["loss/finite"]) == 1.0
    jax.tree.map(np.testing.assert_array_equal, results[0][0].actor.params, results[1][0].actor.params)
    bad = dict(batches[0], state=batches[0]["state"].astype(np.float64))
    with pytest.raises(ValueError, match=r"batch\['state'\] must be float32"):
        sac_state.train_step(results[0][0], bad, jax.random.key(0))


class PointMass:
    """Reach the origin: state = position in [−1, 1]², reward −‖p‖, 20 steps an episode."""

    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)

    def reset(self):
        self.position, self.t = self.rng.uniform(-1, 1, 2), 0
        return {"state": self.position.astype(np.float32)}

    def step(self, action):
        self.position = np.clip(self.position + 0.15 * np.clip(action, -1, 1), -1, 1)
        self.t += 1
        return {"state": self.position.astype(np.float32)}, -float(np.linalg.norm(self.position)), self.t >= 20


def episode_return(env, act, episodes=10):
    total = 0.0
    for _ in range(episodes):
        obs, done = env.reset(), False
        while not done:
            obs, reward, done = env.step(act(obs))
            total += reward
    return total / episodes


def test_oracle_beats_random_on_a_state_task():
    config = dict(TINY, batch_size=64, actor_lr=1e-3, critic_lr=1e-3)
    env, rng, key = PointMass(0), np.random.default_rng(0), jax.random.key(0)
    state = sac_state.init(key, config, spec(), 2)
    # Transitions as two-step windows (o_t, a_{t+1}, r_{t+1}, o_{t+1}) of the step convention.
    windows = []
    obs = env.reset()
    for step in range(1500):
        key, act_key, train_key = jax.random.split(key, 3)
        if step < 300:
            action = rng.uniform(-1, 1, 2).astype(np.float32)
        else:
            action = np.asarray(sac_state.act(state, sac_state.initial_filter_state(state), obs,
                                              np.zeros(2, np.float32), False, act_key)[0])
        next_obs, reward, done = env.step(action)
        windows.append((obs["state"], next_obs["state"], action, reward))
        obs = env.reset() if done else next_obs
        if step >= 300:
            pick = [windows[i] for i in rng.integers(0, len(windows), 64)]
            batch = {"state": np.stack([np.stack([w[0], w[1]]) for w in pick]),
                     "action": np.stack([np.stack([np.zeros(2, np.float32), w[2]]) for w in pick]),
                     "reward": np.array([[0.0, w[3]] for w in pick], np.float32),
                     "is_first": np.zeros((64, 2), bool), "is_terminal": np.zeros((64, 2), bool)}
            state, _ = sac_state.train_step(state, batch, train_key)
    policy = lambda o: np.asarray(sac_state.act(state, sac_state.initial_filter_state(state), o,
                                                np.zeros(2, np.float32), False, jax.random.key(1),
                                                deterministic=True)[0])
    trained = episode_return(PointMass(7), policy)
    random = episode_return(PointMass(7), lambda o: rng.uniform(-1, 1, 2))
    assert trained > random + 5.0, (trained, random)
    q = sac_state.q_value(state, sac_state.initial_filter_state(state).replace(
        state_vector=jnp.zeros(2)), jnp.zeros(2))
    assert q.shape == () and np.isfinite(float(q))
