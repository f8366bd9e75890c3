"""Prints the environment's ticks per second, and the NPC crashes per 500-tick episode.

Run on one core:  python benchmarks/env_speed.py [--quick] [--json PATH] [--baseline DIR]

Rows: stock highway-env ``intersection-v1`` with continuous actions at 10 Hz (policy and
simulation), the town built from stock highway-env classes (``fast=False``), and ours
(``fast=True``), at 20, 50 and 100 NPCs, with and without the three images; then ours as the
CPU preset trains it (``experiments/urban_cpu.py``: 32x32 images, action repeat 4, so the
images are drawn on every fourth tick) at 30 and 100 NPCs. Each row runs in a
fresh process pinned to one core with ``OMP_NUM_THREADS=1`` (and the other BLAS thread limits);
the figure is the median over runs of ticks per second of CPU time (``time.thread_time``), with
the wall-clock figure beside it (on a shared machine the wall time also counts waits for a core).
The ego drives a fixed throttle-and-steer pattern; an episode that ends is reset (not timed).

NPC crashes: ``Traffic`` alone (no ego) ticked for 500 ticks at 100 NPCs with signals, several
seeds: NPCs removed because they crashed, removed because stuck, and the mean NPC speed.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")


def _actions(n):
    import numpy as np

    t = np.arange(n)
    return np.stack([0.6 * np.sin(0.05 * t) + 0.2, 0.3 * np.sin(0.13 * t)], -1).astype(np.float32)


def _time_env(env, ticks, runs, seed):
    """Median ticks/s (CPU, wall) over ``runs`` runs of ``ticks`` steps."""
    import numpy as np

    actions = _actions(ticks)
    cpu_rates, wall_rates = [], []
    for run in range(runs):
        env.reset(seed=seed + run)
        cpu = wall = 0.0
        run_ticks = 0
        for action in actions:
            c0, w0 = time.thread_time(), time.perf_counter()
            _, _, terminated, truncated, info = env.step(action)
            cpu += time.thread_time() - c0
            wall += time.perf_counter() - w0
            run_ticks += info.get("ticks", 1)    # an action repeat steps several ticks
            if terminated or truncated:
                env.reset()
        cpu_rates.append(run_ticks / cpu)
        wall_rates.append(run_ticks / wall)
    return float(np.median(cpu_rates)), float(np.median(wall_rates))


def _worker(spec):
    import numpy as np

    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})
    kind = spec["kind"]
    if kind == "intersection":
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the ids)

        env = gym.make("intersection-v1", config={
            "action": {"type": "ContinuousAction"}, "simulation_frequency": 10, "policy_frequency": 10,
            "duration": 1000})
        env.reset(seed=0)
        cpu, wall = _time_env(env, spec["ticks"], spec["runs"], 0)
        return {"ticks_per_s": cpu, "wall_ticks_per_s": wall,
                "vehicles": len(env.unwrapped.road.vehicles)}
    if kind == "crashes":
        from jax_interp_drive.envs import town as town_lib
        from jax_interp_drive.envs import traffic as traffic_lib
        from jax_interp_drive.envs.road_network import FastRoadNetwork

        town = town_lib.build_town(3, 150.0, True, FastRoadNetwork)
        crashes, stuck, speeds = [], [], []
        for seed in range(spec["episodes"]):
            traffic = traffic_lib.Traffic(town, spec["vehicles"])
            traffic.reset(np.random.default_rng(seed))
            traffic.populate(tries=100)
            episode_speeds = []
            for _ in range(spec["ticks"]):
                traffic.tick()
                episode_speeds.append(np.mean([v.speed for v in traffic.road.vehicles]))
            crashes.append(traffic.removed["crashed"])
            stuck.append(traffic.removed["stuck"])
            speeds.append(float(np.mean(episode_speeds)))
        return {"npc_crashes": crashes, "stuck_removed": stuck, "mean_speed": speeds}
    from jax_interp_drive import envs

    if kind == "preset":
        from experiments import urban_cpu

        preset = urban_cpu.get_config()
        env = envs.make_env({**preset.env.to_dict(), "num_vehicles": spec["vehicles"]},
                            action_repeat=preset.train.action_repeat)
        cpu, wall = _time_env(env, spec["ticks"], spec["runs"], 0)
        return {"ticks_per_s": cpu, "wall_ticks_per_s": wall, "action_repeat": env.repeat}
    env = envs.UrbanEnv({"num_vehicles": spec["vehicles"], "images": spec["images"], "fast": kind == "ours",
                         "traffic_lights": kind == "ours"})
    cpu, wall = _time_env(env, spec["ticks"], spec["runs"], 0)
    return {"ticks_per_s": cpu, "wall_ticks_per_s": wall}


def _run(spec, source=None):
    """Runs one row in a fresh process; with ``source`` (a checkout of another commit) the
    worker imports that checkout's package instead of this one."""
    env = {**os.environ, **dict.fromkeys(THREAD_VARS, "1")}
    if source:
        env["PYTHONPATH"] = os.path.abspath(source)
    out = subprocess.run([sys.executable, os.path.abspath(__file__), "--worker", json.dumps(spec)], env=env,
                         capture_output=True, text=True, cwd=source)
    if out.returncode:
        raise RuntimeError(f"benchmark worker {spec} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="short runs (a smoke test, not a measurement)")
    parser.add_argument("--json", help="also write the figures to this JSON file")
    parser.add_argument("--baseline", metavar="DIR",
                        help="a checkout of another commit (git worktree add DIR COMMIT): the CPU preset's "
                             "rows alternate between it and this tree, run by run, and print the ratio")
    parser.add_argument("--worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        print(json.dumps(_worker(json.loads(args.worker))))
        return
    runs = 1 if args.quick else 3
    rows = [("intersection-v1 (stock)", {"kind": "intersection", "ticks": 20 if args.quick else 200, "runs": runs})]
    for kind, label in (("stock", "town, stock classes"), ("ours", "town, ours")):
        for vehicles in (20, 50, 100):
            for images in (False, True):
                if kind == "stock":  # ~1 tick/s at 100 vehicles: short runs
                    ticks = 5 if args.quick else max(10, 2000 // vehicles)
                else:
                    ticks = 20 if args.quick else 300
                rows.append((label, {"kind": kind, "vehicles": vehicles, "images": images, "ticks": ticks, "runs": runs}))
    for vehicles in (30, 100):
        rows.append(("town, ours, CPU preset", {"kind": "preset", "vehicles": vehicles, "images": True,
                                                "ticks": 20 if args.quick else 150, "runs": runs}))
    results = []
    print(f"{'environment':26s} {'NPCs':>5s} {'images':>6s} {'ticks/s (CPU)':>14s} {'ticks/s (wall)':>15s}")
    for label, spec in rows:
        result = _run(spec)
        vehicles = spec.get("vehicles", result.get("vehicles"))
        images = {True: "yes", False: "no"}.get(spec.get("images"), "-")
        print(f"{label:26s} {vehicles:>5} {images:>6s} {result['ticks_per_s']:14.1f} {result['wall_ticks_per_s']:15.1f}",
              flush=True)
        results.append({"environment": label, **spec, **result})
    if args.baseline:
        import numpy as np

        print(f"\nCPU preset rows, this tree against {args.baseline}, {runs} alternating runs each "
              f"(CPU ticks/s, median):")
        for label, spec in rows:
            if spec["kind"] != "preset":
                continue
            single = {**spec, "runs": 1}
            pairs = [(_run(single, args.baseline)["ticks_per_s"], _run(single)["ticks_per_s"]) for _ in range(runs)]
            before, after = (float(np.median([pair[k] for pair in pairs])) for k in (0, 1))
            print(f"{spec['vehicles']:>5} NPCs: baseline {before:.1f}, this tree {after:.1f}, ratio {after / before:.2f}",
                  flush=True)
            results.append({"environment": label + ", baseline", **spec, "baseline": args.baseline,
                            "ticks_per_s": before, "this_tree_ticks_per_s": after, "pairs": pairs})
    crash_spec = {"kind": "crashes", "vehicles": 100, "ticks": 500, "episodes": 1 if args.quick else 4}
    if args.quick:
        crash_spec["ticks"] = 50
    crashes = _run(crash_spec)
    n = len(crashes["npc_crashes"])
    print(f"\nNPC crashes per {crash_spec['ticks']}-tick episode (100 NPCs, signals on, {n} seeds): "
          f"{crashes['npc_crashes']} (mean {sum(crashes['npc_crashes']) / n:.1f}); "
          f"stuck NPCs removed: {crashes['stuck_removed']}; mean NPC speed "
          f"{sum(crashes['mean_speed']) / n:.2f} m/s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"speed": results, "npc_crashes": {**crash_spec, **crashes}}, f, indent=2)


if __name__ == "__main__":
    main()
