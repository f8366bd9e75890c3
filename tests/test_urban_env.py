"""UrbanEnv: spaces, reward terms, episode ends, determinism, bad input, rendering."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from jax_interp_drive import envs
from jax_interp_drive.envs import town as town_lib
from jax_interp_drive.envs import traffic as traffic_lib
from jax_interp_drive.envs import urban

SMALL = {"grid": 2, "num_vehicles": 4}
TERMS = ("r_collision", "v_lon", "r_fast", "r_out", "r_steer", "r_lat", "r_red", "r_headway")
INFO_KEYS = (*TERMS, "collision", "out_of_lane", "route_progress", "route_completed", "ran_red_light",
             "speed", "npc_crashes", "route_type", "collision_kind")


def _paper_reward(info):
    return (200 * info["r_collision"] + info["v_lon"] + 10 * info["r_fast"] + info["r_out"]
            + 5 * info["r_steer"] + 0.2 * info["r_lat"] - 0.1)


def _empty_env(**overrides):
    env = envs.UrbanEnv({**SMALL, "num_vehicles": 0, **overrides})
    env.reset(seed=0)
    return env


def test_env_checker_passes():
    check_env(envs.UrbanEnv(SMALL), skip_render_check=True)


def test_registered_id_and_make_env():
    env = gym.make(envs.ENV_ID, config=SMALL)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"camera", "lidar", "birdeye"}
    assert all(o.shape == (64, 64, 3) and o.dtype == np.uint8 for o in obs.values())
    wrapped = envs.make_env(SMALL, action_repeat=4)
    assert isinstance(wrapped, envs.ActionRepeat) and wrapped.repeat == 4


def test_identical_seeds_and_actions_give_identical_episodes():
    def episode(seed):
        env = envs.UrbanEnv({**SMALL, "num_vehicles": 8})
        obs, _ = env.reset(seed=seed)
        frames, rewards = [obs], []
        rng = np.random.default_rng(0)
        for _ in range(25):
            obs, reward, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
            frames.append(obs)
            rewards.append(reward)
            if terminated or truncated:
                break
        return frames, rewards

    (frames_a, rewards_a), (frames_b, rewards_b) = episode(5), episode(5)
    assert rewards_a == rewards_b
    for a, b in zip(frames_a, frames_b, strict=True):
        for name in a:
            np.testing.assert_array_equal(a[name], b[name])
    frames_c, _ = episode(6)
    assert any(not np.array_equal(frames_a[0][k], frames_c[0][k]) for k in frames_a[0])


def test_an_action_repeat_draws_the_images_of_stepping_every_tick():
    """ActionRepeat draws the sensors on its last tick only (UrbanEnv.tick, then observe); the
    bird-eye's fading history of the other vehicles must still hold every tick."""
    config = {"grid": 2, "num_vehicles": 12, "sensors": {"image_size": 32, "view_m": 16.0, "ego_offset_m": 4.0}}
    action = np.array([0.5, 0.0], np.float32)
    every_tick, repeated = envs.UrbanEnv(config), envs.make_env(config, action_repeat=4)
    obs_a, _ = every_tick.reset(seed=5)
    obs_b, _ = repeated.reset(seed=5)
    faded = 0
    for _ in range(15):
        for _ in range(4):
            obs_a, _, terminated, truncated, _ = every_tick.step(action)
        obs_b, _, terminated_b, truncated_b, info = repeated.step(action)
        assert info["ticks"] == 4 and (terminated, truncated) == (terminated_b, truncated_b) == (False, False)
        for name in obs_a:
            np.testing.assert_array_equal(obs_a[name], obs_b[name], err_msg=name)
        green = obs_b["birdeye"][..., 1]   # a past frame's vehicle: (0, g, 0) with 0 < g < 255
        faded += bool(np.any((obs_b["birdeye"][..., 0] == 0) & (obs_b["birdeye"][..., 2] == 0)
                             & (green > 0) & (green < 255)))
        np.testing.assert_array_equal(repeated.unwrapped.observe()["birdeye"], obs_b["birdeye"])  # drawn once
    assert faded >= 3   # the history was in view, so the comparison covered it


def test_info_has_every_term_and_reward_is_the_paper_formula():
    env = _empty_env()
    _, info = env.reset(seed=1)
    assert set(INFO_KEYS) <= set(info)
    for _ in range(10):
        _, reward, _, _, info = env.step(np.array([1.0, 0.3]))
        assert set(INFO_KEYS) <= set(info)
        assert reward == _paper_reward(info)       # the default weights, summed in the same order


def test_speed_along_the_route_and_overspeed():
    env = _empty_env()
    env.ego.speed = 9.0
    _, reward, _, _, info = env.step(np.zeros(2))
    assert info["v_lon"] == pytest.approx(9.0, abs=0.05)
    assert info["r_fast"] == -1.0 and info["r_collision"] == 0.0 and info["r_out"] == 0.0
    assert reward == pytest.approx(_paper_reward(info))
    env.ego.speed = 5.0
    env.ego.heading += np.pi / 2  # across the route: no speed along it
    _, _, _, _, info = env.step(np.zeros(2))
    assert abs(info["v_lon"]) < 0.6 and info["r_fast"] == 0.0


def test_steering_terms():
    env = _empty_env()
    env.ego.speed = 4.0
    _, reward, _, _, info = env.step(np.array([0.0, 0.5]))
    steer = 0.3 * 0.5
    assert info["r_steer"] == pytest.approx(-(steer**2))
    assert info["r_lat"] == pytest.approx(-steer * info["v_lon"] ** 2)
    assert reward == pytest.approx(_paper_reward(info))


@pytest.mark.parametrize("field, weight, change", [
    ("r_fast", 20.0, -10.0),          # 10 more per unit of r_fast = -1 (9 m/s is above 8 m/s)
    ("r_steer", 0.0, 5 * 0.15**2),    # steer = 0.3 rad × 0.5: −5·steer² no longer paid
    ("constant", 0.0, 0.1),
])
def test_a_reward_weight_changes_the_reward_by_its_term(field, weight, change):
    rewards = []
    for reward in ({}, {field: weight}):
        env = _empty_env(reward=reward)
        env.ego.speed = 9.0
        _, r, _, _, info = env.step(np.array([0.0, 0.5]))
        rewards.append(r)
    assert info["r_fast"] == -1.0 and info["r_lat"] < 0.0
    assert rewards[1] - rewards[0] == pytest.approx(change)
    with pytest.raises(ValueError, match=f"env.reward.{field} must be finite"):
        envs.UrbanEnv({**SMALL, "reward": {field: float("inf")}})


def test_out_of_lane_terminates_when_configured():
    for terminate in (True, False):
        env = _empty_env(terminate_out_of_lane=terminate)
        lane = env.town.network.get_lane(env.route.lanes[0])
        s, _ = lane.local_coordinates(env.ego.position)
        env.ego.position = lane.position(s, 3.0)
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert info["out_of_lane"] and info["r_out"] == -1.0
        assert terminated is terminate and not truncated


def test_collision_is_penalised_and_terminates():
    env = _empty_env()
    ego = env.ego
    blocker = traffic_lib.NPCVehicle(env.traffic.road, ego.position + 3.0 * ego.direction, ego.heading, 0.0)
    env.traffic.road.vehicles.append(blocker)
    ego.speed = 5.0
    _, reward, terminated, _, info = env.step(np.zeros(2))
    assert info["collision"] and info["r_collision"] == -1.0 and terminated
    assert reward == pytest.approx(_paper_reward(info)) and reward < -190


def test_truncation_at_max_ticks_is_not_termination():
    env = _empty_env(max_ticks=5)
    for tick in range(1, 6):
        _, _, terminated, truncated, _ = env.step(np.array([0.1, 0.0]))
        assert not terminated
        assert truncated == (tick == 5)


def test_route_completion_terminates():
    env = _empty_env()
    lane = env.town.network.get_lane(env.route.lanes[-1])
    env.ego.position = lane.position(lane.length - 1.0, 0.0)
    env.ego.heading = lane.heading_at(lane.length - 1.0)
    env._segment = len(env.route.seg_len) - 5
    _, _, terminated, _, info = env.step(np.zeros(2))
    assert terminated and info["route_completed"] and info["route_progress"] == 1.0


@pytest.mark.parametrize("other, heading, kind", [
    ((5.0, 0.5), 0.1, "rear_end"), ((-5.0, 0.0), -0.2, "from_behind"),
    ((3.0, 3.0), np.pi / 2, "crossing"), ((3.0, -2.0), -2.0, "crossing"), ((4.0, 0.0), np.pi, "head_on"),
    ((4.0, 0.0), -2.5, "head_on")])
def test_collision_kind_from_the_other_vehicles_heading_and_place(other, heading, kind):
    # The ego at (10, 20) heading +y (π/2): rotate the ego-frame cases (x forward) into the world.
    ego_xy, ego_heading = np.array([10.0, 20.0]), np.pi / 2
    forward, left = np.array([0.0, 1.0]), np.array([-1.0, 0.0])
    world = ego_xy + other[0] * forward + other[1] * left
    assert urban.collision_kind(ego_xy, ego_heading, world, ego_heading + heading) == kind


def test_a_collision_reports_its_kind():
    env = _empty_env(terminate_out_of_lane=False)
    lane = env.town.network.get_lane(env.town.stop_lanes[0])
    env.ego.position, env.ego.heading, env.ego.speed = lane.position(5.0, 0.0), lane.heading_at(5.0), 8.0
    npc = env.traffic.npc_cls(env.traffic.road, lane.position(9.0, 0.0), lane.heading_at(9.0), speed=0.0,
                              target_lane_index=env.town.stop_lanes[0], route=[env.town.stop_lanes[0]])
    env.traffic.road.vehicles.append(npc)
    info = {"collision": False}
    for _ in range(10):
        _, _, terminated, _, info = env.step(np.zeros(2))
        if terminated:
            break
    assert info["collision"] and info["collision_kind"] == "rear_end"


@pytest.mark.parametrize("r_red", [0.0, 50.0])
def test_running_a_red_light_is_reported_and_costs_its_weight(r_red):
    env = _empty_env(terminate_out_of_lane=False, reward={"r_red": r_red})   # the ego off its route
    k = 0
    plan = env.traffic.signals
    plan.offsets[:] = 0.0
    env.traffic.time = town_lib.GREEN_S + town_lib.YELLOW_S + 1.0 + env.town.stop_groups[k] * town_lib.CYCLE_S / 2
    env.traffic._update_signals()
    assert env.traffic.stop_states[k] == town_lib.RED
    lane = env.town.network.get_lane(env.town.stop_lanes[k])
    env.ego.position = lane.position(lane.length - 0.5, 0.0)
    env.ego.heading, env.ego.speed = lane.heading_at(lane.length), 8.0
    _, reward, _, _, info = env.step(np.zeros(2))
    assert info["ran_red_light"] and info["r_red"] == -1.0
    others = sum(env.config.reward[name] * info[name] for name in TERMS if name != "r_red")
    np.testing.assert_allclose(reward, others + env.config.reward.constant - r_red)
    _, _, _, _, info = env.step(np.zeros(2))  # already past the line
    assert not info["ran_red_light"] and info["r_red"] == 0.0


@pytest.mark.parametrize("r_headway", [0.0, 10.0])
def test_a_vehicle_within_the_headway_distance_costs_its_shortfall(r_headway):
    env = _empty_env(terminate_out_of_lane=False, reward={"r_headway": r_headway})
    lane = env.town.network.get_lane(env.town.stop_lanes[0])   # straight
    env.ego.position, env.ego.heading, env.ego.speed = lane.position(5.0, 0.0), lane.heading_at(5.0), 8.0
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["r_headway"] == 0.0                              # nobody ahead
    env.ego.position, env.ego.speed = lane.position(5.0, 0.0), 8.0
    npc = env.traffic.npc_cls(env.traffic.road, lane.position(18.8, 0.0), lane.heading_at(18.8), speed=0.0,
                              target_lane_index=env.town.stop_lanes[0], route=[env.town.stop_lanes[0]])
    npc.stuck_time = 0.0                                         # as Traffic's own spawns have
    env.traffic.road.vehicles.append(npc)
    _, reward, _, _, info = env.step(np.zeros(2))
    # After the tick the ego is 0.8 m on (8 m/s × 0.1 s): centres 13 m apart, bumpers 13 − 5 = 8 m,
    # headway distance 2 m + 1 s × 8 m/s = 10 m: shortfall 1 − 8 / 10 = 0.2.
    assert info["r_headway"] == pytest.approx(-0.2, abs=1e-6)
    others = sum(env.config.reward[name] * info[name] for name in TERMS if name != "r_headway")
    np.testing.assert_allclose(reward, others + env.config.reward.constant - 0.2 * r_headway)
    env.ego.position = lane.position(5.0, 3.0)                   # one lane over: not in the path
    _, _, _, _, info = env.step(np.zeros(2))
    assert info["r_headway"] == 0.0
    with pytest.raises(ValueError, match="env.headway_s must be >= 0"):
        envs.UrbanEnv({**SMALL, "headway_s": -1.0})


def test_routes_are_long_enough_and_starts_are_clear():
    env = envs.UrbanEnv({**SMALL, "num_vehicles": 30})
    for seed in range(6):
        env.reset(seed=seed)
        assert env.route.length - env._start_arc >= env.config.min_route_m
        others = np.array([v.position for v in env.traffic.road.vehicles if v is not env.ego])
        assert np.min(np.linalg.norm(others - env.ego.position, axis=1)) >= env.config.spawn_clearance_m
        assert env.traffic.npc_count == 30


@pytest.mark.parametrize(
    ("action", "match"),
    [(np.array([np.nan, 0.0]), "NaN"), (np.zeros(3), "shape"), (np.zeros((1, 2)), "shape"),
     (np.array([np.inf, 0.0]), "finite")],
)
def test_bad_actions_are_refused(action, match):
    env = _empty_env()
    with pytest.raises(ValueError, match=match):
        env.step(action)


def test_unknown_config_key_is_named():
    with pytest.raises(ValueError, match="env.no_such_key"):
        envs.UrbanEnv({"no_such_key": 1})
    with pytest.raises(ValueError, match="env.sensors.bogus"):
        envs.UrbanEnv({"sensors": {"bogus": 1}})


def test_rgb_array_render_is_a_larger_non_black_composite():
    env = envs.UrbanEnv(SMALL, render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 4 * 64 and frame.shape[1] > 3 * 4 * 64
    assert frame.mean() > 10 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 5


def test_image_size_comes_from_the_sensor_config():
    env = envs.UrbanEnv({**SMALL, "sensors": {"image_size": 32}})
    obs, _ = env.reset(seed=0)
    assert env.observation_space["camera"].shape == (32, 32, 3)
    assert all(o.shape == (32, 32, 3) for o in obs.values())


def test_step_after_the_episode_ended_needs_a_reset():
    env = _empty_env(max_ticks=2)
    assert env.ticks == 0
    env.step(np.zeros(2))
    *_, truncated, _ = env.step(np.zeros(2))
    assert truncated and env.ticks == 2
    with pytest.raises(RuntimeError, match="episode ended at tick 2 .*call reset"):
        env.step(np.zeros(2))
    env.reset(seed=1)
    env.step(np.zeros(2))
    assert env.ticks == 1


def test_more_vehicles_than_the_town_holds_are_refused():
    most = urban.max_vehicles(2, 150.0, True)
    assert 0 < most < 200
    envs.UrbanEnv({**SMALL, "num_vehicles": most, "images": False})       # the maximum is accepted
    with pytest.raises(ValueError, match=rf"env.num_vehicles={most + 1} is more than the town holds: "
                                         rf"at most {most} NPCs"):
        envs.validate_config({**SMALL, "num_vehicles": most + 1})
    with pytest.raises(ValueError, match="env.bogus"):
        envs.validate_config({"bogus": 1})


def test_registered_time_limit_matches_max_ticks():
    spec = gym.spec(envs.ENV_ID)
    assert spec.max_episode_steps == envs.default_config().max_ticks == 500
    env = gym.make(envs.ENV_ID, config={**SMALL, "images": False})
    assert env.spec.max_episode_steps == env.unwrapped.config.max_ticks


def test_speedometer_measurement_on_request():
    assert "speed" not in _empty_env().observation_space.spaces
    env = _empty_env(measurements=("speed",))
    env.ego.speed = 6.0
    obs, _, _, _, info = env.step(np.zeros(2))
    assert obs["speed"].dtype == np.float32 and obs["speed"].shape == (1,) and env.observation_space.contains(obs)
    assert obs["speed"][0] == pytest.approx(info["speed"] / 8.0, rel=1e-6)      # desired_speed = 8 m/s
    with pytest.raises(ValueError, match="radar"):
        envs.UrbanEnv({**SMALL, "measurements": ("radar",)})
