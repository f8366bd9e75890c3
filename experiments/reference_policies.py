"""What policies that learn nothing score on an experiment's evaluation scenarios.

    python -m experiments.reference_policies [--config urban_cpu.py] [--episodes N]
    python -m experiments.reference_policies --split test [--num_vehicles 100]

Each policy drives the scenarios of a split (``envs/scenarios.py``; ``validation``, the default,
is what every evaluation during training drives, at ``eval.action_repeat``), so its figures sit
beside the learning curves of ``docs/results.md`` and, on ``test``, beside the final evaluations
of ``experiments.evaluate``: a uniform random policy, standing still, and driving straight ahead at a
constant throttle (action = (acceleration, steering) in [-1, 1]).
"""

from __future__ import annotations

import argparse
import json
import types
from pathlib import Path

import jax
import jax.numpy as jnp
import ml_collections

from experiments.cli import load_config_file
from jax_interp_drive import envs, evaluation
from jax_interp_drive.envs import scenarios

# name -> action (acceleration, steering), or None for uniform random actions.
POLICIES = {"random": None, "stand still": (0.0, 0.0), "straight, half throttle": (0.5, 0.0),
            "straight, full throttle": (1.0, 0.0)}


class FixedPolicy:
    """The agent protocol's acting part for a policy that reads nothing: a constant ``action``, or
    uniform random actions from the step's key (None). It has no filter state and no capabilities."""

    CAPABILITIES: frozenset[str] = frozenset()

    def __init__(self, action: tuple[float, float] | None):
        self.action = action

    def initial_filter_state(self, state, batch_shape=()):
        return ()

    def act(self, state, filter_state, observation, prev_action, is_first, key, deterministic=False):
        if self.action is None:
            return jax.random.uniform(key, prev_action.shape, jnp.float32, -1.0, 1.0), filter_state
        return jnp.asarray(self.action, jnp.float32), filter_state


def evaluate(config: ml_collections.ConfigDict, action: tuple[float, float] | None, episodes: int,
             seed: int = 0, split: str = "validation") -> tuple[dict[str, float], list[dict]]:
    """Mean route progress, completion, collision rate, return, length (agent steps) and completion
    per route type (``completion/<type>``) of a constant ``action`` (None: uniform random, seeded)
    over the first ``episodes`` scenarios of ``split``, and the rows of its episodes
    (``evaluation.episode_rows``), run by :func:`jax_interp_drive.evaluation.evaluate` as every
    run's evaluation is."""
    env = envs.make_env(config.env, action_repeat=config.eval.action_repeat)
    state = types.SimpleNamespace(config=ml_collections.ConfigDict({"inputs": ()}))   # reads no observation
    summary, runs = evaluation.evaluate(FixedPolicy(action), state, env, jax.random.key(seed), episodes=episodes,
                                        split=split)
    env.close()
    figures = dict(route_progress=summary["route_progress"], route_completion=summary["route_completion_rate"],
                   collision_rate=summary["collision_rate"], ret=summary["return"],
                   length=float(sum(run.length for run in runs) / len(runs)))
    figures.update({key: value for key, value in summary.items() if key.startswith("completion/")})
    return figures, evaluation.episode_rows(runs)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--config", default="urban_cpu.py", help="experiment config file")
    parser.add_argument("--split", choices=tuple(scenarios.SIZES), default="validation",
                        help="the scenarios driven (envs/scenarios.py)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="default: the config's eval.episodes on validation, the split's size on test")
    parser.add_argument("--num_vehicles", type=int, default=None, help="traffic (default: the config's)")
    parser.add_argument("--out", default=None, help="JSON file for each policy's figures and episode rows")
    args = parser.parse_args(argv)
    config = load_config_file(args.config)
    if args.num_vehicles is not None:
        config.env.num_vehicles = args.num_vehicles
    try:
        envs.validate_config(config.env)
    except ValueError as error:
        raise SystemExit(f"error: {error}") from None
    episodes = args.episodes or (config.eval.episodes if args.split == "validation" else scenarios.SIZES[args.split])
    print(f"the first {episodes} {args.split} scenarios of {args.config}, {config.env.num_vehicles} vehicles, "
          f"action repeat {config.eval.action_repeat}")
    print(f"{'policy':<26} {'route progress':>14} {'completion':>10} {'collisions':>10} {'return':>8} {'steps':>6}"
          f"  completion by route type")
    results = {}
    for name, action in POLICIES.items():
        r, rows = evaluate(config, action, episodes, split=args.split)
        by_type = " ".join(f"{key.split('/')[1]} {value:.2f}" for key, value in r.items() if key.startswith("completion/"))
        print(f"{name:<26} {r['route_progress']:14.3f} {r['route_completion']:10.2f} {r['collision_rate']:10.2f} "
              f"{r['ret']:8.1f} {r['length']:6.1f}  {by_type}", flush=True)
        results[name] = {**r, "rows": rows}
    if args.out:
        Path(args.out).write_text(json.dumps({"split": args.split, "num_vehicles": config.env.num_vehicles,
                                              "policies": results}, indent=2))


if __name__ == "__main__":
    main()
