"""Scripted drive through the town: a PNG strip of the three sensors and an MP4.

    python experiments/demo_env.py --out runs/demo [--seed 0] [--ticks 1000] [--vehicles 100]

A pure-pursuit controller follows the ego's planned route (``env.route``) at up to
6 m/s, brakes for vehicles in a corridor ahead and for red or yellow stop lines. The first seed
(from ``--seed`` on) whose route passes a signalised junction and the roundabout is used.
Writes ``sensors.png`` (camera | lidar | bird-eye at the start, inside a junction, on the
roundabout, and at the end) and ``drive.mp4`` (every tick, 10 fps) into ``--out``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from jax_interp_drive import viz
from jax_interp_drive.envs import town as town_lib
from jax_interp_drive.envs.urban import UrbanEnv

CRUISE_SPEED = 6.0  # [m/s] (the reward penalises speeds above 8 m/s)
WHEELBASE = 5.0  # [m] highway-env's kinematic model steers about the vehicle's length
SEED_TRIES = 50


def _junction_lanes(env: UrbanEnv) -> tuple[set, set]:
    """Indices into the route's lanes that lie inside a signalised junction / on the ring."""
    kinds = {j.name: j.roundabout for j in env.town.junctions}
    inside, ring = set(), set()
    for k, (start, end, _) in enumerate(env.route.lanes):
        junction = start.split(":")[0]
        if junction != end.split(":")[0] or junction not in kinds:
            continue
        if kinds[junction]:
            ring.add(k)
        elif ":in" in start and ":out" in end:
            inside.add(k)
    return inside, ring


def _pure_pursuit(env: UrbanEnv, segment: int, arc: float) -> np.ndarray:
    """[acceleration, steering] in [-1, 1] to follow the route and keep clear of what is ahead."""
    ego, c = env.ego, env.config
    lookahead = max(5.0, 0.8 * ego.speed + 3.0)
    target = env.route.ahead(segment, arc, lookahead)
    cumulative = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(target, axis=0), axis=1))])
    point = target[min(np.searchsorted(cumulative, lookahead), len(target) - 1)]
    forward = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    right = np.array([-forward[1], forward[0]])
    offset = point - ego.position
    alpha = np.arctan2(offset @ right, offset @ forward)  # + = target on the driver's right
    steering = np.arctan2(2 * WHEELBASE * np.sin(alpha), max(np.linalg.norm(offset), 1e-3))

    def in_corridor(points, length, half_width):  # (N, 2) world -> (N,) bool
        relative = points - ego.position
        u, v = relative @ forward, relative @ right
        return (u > 0) & (u < length) & (np.abs(v) < half_width)

    others = np.array([v.position for v in env.traffic.road.vehicles if v is not ego]).reshape(-1, 2)
    blocked = np.any(in_corridor(others, 6.0 + 1.5 * ego.speed, 2.2))
    states = env.traffic.stop_states
    if states is not None:
        stopping = states != town_lib.GREEN
        lines = env.town.stop_lines[stopping].mean(axis=1)
        blocked |= bool(np.any(in_corridor(lines, 3.0 + 1.2 * ego.speed, 2.5)))
    speed = 0.0 if blocked else CRUISE_SPEED
    acceleration = np.clip(0.8 * (speed - ego.speed), -c.max_acc, c.max_acc)
    return np.array([acceleration / c.max_acc, np.clip(steering / c.max_steer, -1, 1)], np.float32)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="output directory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--ticks", type=int, default=1000)
    parser.add_argument("--vehicles", type=int, default=100)
    args = parser.parse_args()

    env = UrbanEnv(
        {"num_vehicles": args.vehicles, "max_ticks": args.ticks, "min_route_m": 250.0,
         "max_route_m": 450.0, "terminate_out_of_lane": False},
        render_mode="rgb_array",
    )
    for seed in range(args.seed, args.seed + SEED_TRIES):
        env.reset(seed=seed)
        inside, ring = _junction_lanes(env)
        if inside and ring:
            break
    else:
        raise RuntimeError(f"no route through a junction and the roundabout in {SEED_TRIES} seeds")
    lane_ends = np.cumsum([np.sum(np.linalg.norm(np.diff(env.town.polylines[i], axis=0), axis=1))
                           for i in env.route.lanes])
    print(f"seed {seed}: route of {env.route.length:.0f} m over {len(env.route.lanes)} lanes")

    frames, moments = [env.render()], {"start": 0}
    info, segment = {}, 0
    for tick in range(1, args.ticks + 1):
        segment, arc, _, _ = env.route.project(env.ego.position, segment)
        _, _, terminated, truncated, info = env.step(_pure_pursuit(env, segment, arc))
        frames.append(env.render())
        lane = int(np.searchsorted(lane_ends, arc))
        if lane in inside:
            moments.setdefault("junction", tick)
        if lane in ring:
            moments.setdefault("roundabout", tick + 15)  # well onto the ring
        if terminated or truncated:
            break
    moments["end"] = len(frames) - 1
    print(f"{len(frames) - 1} ticks, progress {info.get('route_progress', 0):.2f}, "
          f"collision {info.get('collision')}, completed {info.get('route_completed')}, "
          f"moments {moments}")

    strip = np.concatenate([frames[min(t, len(frames) - 1)] for t in sorted(moments.values())], axis=0)
    print("wrote", viz.save_png(args.out / "sensors.png", strip))
    print("wrote", viz.write_mp4(args.out / "drive.mp4", np.stack(frames), fps=10))


if __name__ == "__main__":
    main()
