"""Prints how long the OpenCV sensors take per tick (camera + lidar + bird-eye together).

Run on one core:  OMP_NUM_THREADS=1 python benchmarks/sensor_speed.py [--ticks 500]

CPU time (``time.thread_time``) is printed next to wall time: on a shared machine the wall time
also counts the waits for a core.

The scene is the project's town (``envs/town.build_town``): the ego on a road lane, ``N`` other
vehicles spread over the lanes within ``--radius`` metres of it (all of them near enough to be
drawn), a 60 m route and the town's stop lines. The ego drives along its lane between ticks so
the vehicle history and the warps change every tick.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

from jax_interp_drive.envs.sensors import SensorRig
from jax_interp_drive.envs.town import build_town


def _scene(town, rng, count, radius):
    """Ego lane, its longitudinal start, and (count, 5) vehicles on lanes near the ego."""
    lanes = [town.network.get_lane(index) for index in town.road_lanes]
    ego_lane = max(lanes, key=lambda lane: lane.length)
    start = 0.2 * ego_lane.length
    centre = ego_lane.position(start, 0.0)
    candidates = []
    for lane in town.network.lanes_list():
        for s in np.arange(0.0, lane.length, 6.0):
            if np.linalg.norm(lane.position(s, 0.0) - centre) < radius:
                candidates.append((*lane.position(s, 0.0), lane.heading_at(s)))
    picked = np.array(candidates)[rng.choice(len(candidates), count, replace=len(candidates) < count)]
    return ego_lane, start, np.c_[picked, np.full(count, 5.0), np.full(count, 2.0)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=500)
    parser.add_argument("--radius", type=float, default=25.0, help="vehicles within this of the ego [m]")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    town = build_town()
    rng = np.random.default_rng(0)

    began = time.perf_counter()
    SensorRig(town.network)
    print(f"world map + rig set-up (first rig of the network): {time.perf_counter() - began:.2f} s")
    began = time.perf_counter()
    rig = SensorRig(town.network)
    print(f"another rig (map cached): {1e3 * (time.perf_counter() - began):.1f} ms")
    states = (np.arange(len(town.stop_lines)) % 3).astype(np.int8)

    for count in (0, 20, 50):
        ego_lane, start, others = _scene(town, rng, count, args.radius)
        rig.reset()
        timings, cpu_timings = [], []
        for tick in range(args.ticks):
            s = start + 0.1 * tick
            ego = np.array([*ego_lane.position(s, 0.0), ego_lane.heading_at(s), 5.0, 2.0])
            route = np.array([ego_lane.position(s + d, 0.0) for d in range(0, 61, 5)])
            others[:, :2] += 0.05 * np.c_[np.cos(others[:, 2]), np.sin(others[:, 2])]
            began, began_cpu = time.perf_counter(), time.thread_time()
            rig.render(ego, others, route, town.stop_lines, states)
            timings.append(time.perf_counter() - began)
            cpu_timings.append(time.thread_time() - began_cpu)
        timings, cpu_timings = 1e3 * np.array(timings[10:]), 1e3 * np.array(cpu_timings[10:])
        print(
            f"{count:3d} vehicles within {args.radius:.0f} m, per tick (camera + lidar + bird-eye, "
            f"{rig.size}x{rig.size}): CPU median {np.median(cpu_timings):.2f} ms; wall median "
            f"{np.median(timings):.2f} ms, p90 {np.percentile(timings, 90):.2f} ms"
        )


if __name__ == "__main__":
    main()
