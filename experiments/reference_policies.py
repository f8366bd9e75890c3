"""What policies that learn nothing score on an experiment's evaluation scenarios.

    python -m experiments.reference_policies [--config urban_cpu.py] [--episodes N]

Each policy drives the same scenarios as every evaluation of a run (episode i reset with seed
``eval.seed + i``, ``eval.action_repeat``), so its figures sit beside the learning curves of
``docs/learning.md``: a uniform random policy, standing still, and driving straight ahead at a
constant throttle (action = (acceleration, steering) in [-1, 1]).
"""

from __future__ import annotations

import argparse

import ml_collections
import numpy as np

from experiments.cli import load_config_file
from jax_interp_drive import envs

# name -> action (acceleration, steering), or None for uniform random actions.
POLICIES = {"random": None, "stand still": (0.0, 0.0), "straight, half throttle": (0.5, 0.0),
            "straight, full throttle": (1.0, 0.0)}


def evaluate(config: ml_collections.ConfigDict, action: tuple[float, float] | None, episodes: int,
             seed: int = 0) -> dict[str, float]:
    """Mean route progress, completion, collision rate, return and length (agent steps) of a
    constant ``action`` (None: uniform random, seeded) over the evaluation scenarios."""
    env = envs.make_env(config.env, action_repeat=config.eval.action_repeat)
    rng = np.random.default_rng(seed)
    rows = []
    for index in range(episodes):
        env.reset(seed=config.eval.seed + index)
        done, total, steps, info = False, 0.0, 0, {}
        while not done:
            chosen = rng.uniform(-1.0, 1.0, env.action_space.shape) if action is None else action
            _, reward, terminated, truncated, info = env.step(np.asarray(chosen, np.float32))
            done, total, steps = terminated or truncated, total + float(reward), steps + 1
        rows.append((info["route_progress"], info.get("route_completed", False), info.get("collision", False),
                     total, steps))
    env.close()
    progress, completed, collision, returns, lengths = (np.mean(np.asarray(c, np.float64)) for c in zip(*rows))
    return dict(route_progress=progress, route_completion=completed, collision_rate=collision,
                ret=returns, length=lengths)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="urban_cpu.py", help="experiment config file")
    parser.add_argument("--episodes", type=int, default=None, help="default: the config's eval.episodes")
    args = parser.parse_args(argv)
    config = load_config_file(args.config)
    episodes = args.episodes or config.eval.episodes
    print(f"{episodes} evaluation scenarios of {args.config} (seeds {config.eval.seed}…), "
          f"action repeat {config.eval.action_repeat}")
    print(f"{'policy':<26} {'route progress':>14} {'completion':>10} {'collisions':>10} {'return':>8} {'steps':>6}")
    for name, action in POLICIES.items():
        r = evaluate(config, action, episodes)
        print(f"{name:<26} {r['route_progress']:14.3f} {r['route_completion']:10.2f} {r['collision_rate']:10.2f} "
              f"{r['ret']:8.1f} {r['length']:6.1f}", flush=True)


if __name__ == "__main__":
    main()
