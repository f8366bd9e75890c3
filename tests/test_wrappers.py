"""ActionRepeat, DiscreteActions and EpisodeRecord."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from jax_interp_drive import envs


class _Counter(gym.Env):
    """Reward = tick number; ends at ``end_tick`` (terminated or truncated); flags on given ticks."""

    observation_space = spaces.Box(0, 1, (1,), np.float32)
    action_space = spaces.Box(-1, 1, (2,), np.float32)

    def __init__(self, end_tick=100, truncate=False, collision_tick=None, red_tick=None):
        self.end_tick, self.truncate = end_tick, truncate
        self.collision_tick, self.red_tick = collision_tick, red_tick
        self.actions = []

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.tick = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.tick += 1
        self.actions.append(np.array(action))
        done = self.tick >= self.end_tick
        info = {"collision": self.tick == self.collision_tick, "ran_red_light": self.tick == self.red_tick,
                "out_of_lane": False, "tick": self.tick, "v_lon": 0.5 * self.tick, "r_steer": -1.0}
        return np.zeros(1, np.float32), float(self.tick), done and not self.truncate, done and self.truncate, info


def test_action_repeat_sums_rewards_and_repeats_the_action():
    env = envs.ActionRepeat(_Counter(), 4)
    env.reset()
    _, reward, terminated, truncated, info = env.step(np.array([0.5, -0.5]))
    assert reward == 1 + 2 + 3 + 4 and info["ticks"] == 4 and not (terminated or truncated)
    assert all(np.array_equal(a, [0.5, -0.5]) for a in env.unwrapped.actions)


@pytest.mark.parametrize("truncate", [False, True])
def test_action_repeat_stops_early_at_the_end(truncate):
    env = envs.ActionRepeat(_Counter(end_tick=3, truncate=truncate), 4)
    env.reset()
    _, reward, terminated, truncated, info = env.step(np.zeros(2))
    assert reward == 1 + 2 + 3 and info["ticks"] == 3 and info["tick"] == 3
    assert (terminated, truncated) == (not truncate, truncate)


def test_action_repeat_ors_the_event_flags():
    env = envs.ActionRepeat(_Counter(collision_tick=2, red_tick=1), 4)
    env.reset()
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["collision"] and info["ran_red_light"] and not info["out_of_lane"] and info["tick"] == 4


@pytest.mark.parametrize("repeat", [0, -1, 2.0, True])
def test_action_repeat_refuses_bad_repeat(repeat):
    with pytest.raises(ValueError, match="repeat"):
        envs.ActionRepeat(_Counter(), repeat)


def test_discrete_actions_map_to_the_nine_paper_actions():
    env = envs.DiscreteActions(_Counter())
    assert env.action_space == spaces.Discrete(9)
    expected = {(acc, steer) for acc in (-3.0, 0.0, 3.0) for steer in (-0.2, 0.0, 0.2)}
    got = {tuple(np.round(env.action_to_continuous(i) * [3.0, 0.3], 6)) for i in range(9)}
    assert got == expected
    np.testing.assert_allclose(env.action_to_continuous(2), [-1.0, 0.2 / 0.3])
    np.testing.assert_allclose(env.action_to_continuous(4), [0.0, 0.0])
    env.reset()
    env.step(np.int64(8))
    np.testing.assert_allclose(env.unwrapped.actions[-1], [1.0, 0.2 / 0.3], rtol=1e-6)


@pytest.mark.parametrize("index", [-1, 9, 1.5, "a"])
def test_discrete_actions_refuse_bad_indices(index):
    with pytest.raises(ValueError, match="discrete action"):
        envs.DiscreteActions(_Counter()).action_to_continuous(index)


def test_discrete_actions_use_the_env_action_scale():
    env = envs.DiscreteActions(envs.UrbanEnv({"grid": 2, "num_vehicles": 0, "max_acc": 6.0}))
    np.testing.assert_allclose(env.action_to_continuous(8), [0.5, 0.2 / 0.3], rtol=1e-6)


def test_action_repeat_sums_the_reward_terms():
    env = envs.ActionRepeat(_Counter(end_tick=6), 4)
    env.reset()
    _, _, _, _, info = env.step(np.zeros(2, np.float32))
    assert info["v_lon"] == 0.5 * (1 + 2 + 3 + 4) and info["r_steer"] == -4.0 and info["tick"] == 4
    _, _, _, _, info = env.step(np.zeros(2, np.float32))        # stops early at tick 6
    assert info["v_lon"] == 0.5 * (5 + 6) and info["r_steer"] == -2.0 and info["ticks"] == 2
    assert "r_lat" not in info                                 # only the terms the env reports


def _drive(env, rng, steps):
    """Steps ``env`` with random actions, resetting (unseeded) when an episode ends."""
    for _ in range(steps):
        obs, reward, terminated, truncated, info = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if terminated or truncated:
            obs, info = env.reset()
    return obs


def test_episode_record_replays_the_episode_bit_exactly_in_a_fresh_env():
    config = {"num_vehicles": 8, "max_ticks": 30, "sensors": {"image_size": 16}}
    recorded, rng = envs.EpisodeRecord(envs.make_env(config, 4)), np.random.default_rng(0)
    assert recorded.load_state_dict(recorded.state_dict()) is None       # before any reset
    recorded.reset(seed=3)
    obs = _drive(recorded, rng, 20)       # several episodes: the last reset draws from np_random
    state = recorded.state_dict()
    assert isinstance(state["rng"], str) and state["actions"].dtype == np.float64
    fresh = envs.EpisodeRecord(envs.make_env(config, 4))
    replayed = fresh.load_state_dict(state)
    for name in obs:
        np.testing.assert_array_equal(replayed[name], obs[name])
    assert fresh.unwrapped.ticks == recorded.unwrapped.ticks
    later = _drive(recorded, np.random.default_rng(1), 12)            # the two go on alike,
    replayed_later = _drive(fresh, np.random.default_rng(1), 12)      # through new episodes
    for name in later:
        np.testing.assert_array_equal(replayed_later[name], later[name])
    np.testing.assert_array_equal(recorded.state_dict()["actions"], fresh.state_dict()["actions"])
    assert recorded.state_dict()["rng"] == fresh.state_dict()["rng"]


def test_episode_record_refuses_a_replay_that_reaches_other_traffic():
    config = {"num_vehicles": 8, "max_ticks": 30, "sensors": {"image_size": 16}}
    recorded = envs.EpisodeRecord(envs.make_env(config, 4))
    recorded.reset(seed=3)
    _drive(recorded, np.random.default_rng(0), 3)
    state = recorded.state_dict()
    assert state["digest"] == recorded.unwrapped.state_digest() and len(state["digest"]) == 64
    fresh = envs.EpisodeRecord(envs.make_env(config, 4))
    fresh.load_state_dict(state)                                    # the same traffic: accepted
    assert fresh.unwrapped.state_digest() == state["digest"]
    denser = envs.EpisodeRecord(envs.make_env(dict(config, num_vehicles=20), 4))
    with pytest.raises(ValueError, match="reached another world state"):
        denser.load_state_dict(state)                               # cars out of view count too
    older = {k: v for k, v in state.items() if k != "digest"}       # a state written before the digest
    assert envs.EpisodeRecord(envs.make_env(dict(config, num_vehicles=20), 4)).load_state_dict(older) is not None


def test_episode_record_refuses_what_is_not_its_plain_data():
    env = envs.EpisodeRecord(envs.make_env({"num_vehicles": 0, "sensors": {"image_size": 16}}))
    with pytest.raises(ValueError, match="an environment state is a dict with a JSON 'rng' string"):
        env.load_state_dict(np.frombuffer(b"\x80\x04pickled", np.uint8))
    with pytest.raises(ValueError, match=r"actions must be float64 \(N, 2\)"):
        env.load_state_dict({"rng": "", "seed": -1, "actions": np.zeros((3, 5), np.uint8)})
