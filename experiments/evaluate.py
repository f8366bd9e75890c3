"""Evaluate a run's policy: `python -m experiments.evaluate --run RUN_DIR [--split test] [--out DIR]`.

Loads the policy of the newest valid checkpoint (or `--step`) with `jax_interp_drive.load_policy`
(the agent alone: no trainer, replay or training environment; nothing is written into the run
directory), runs the first `--episodes` scenarios of `--split` (`envs/scenarios.py`: `validation`,
what training evaluates on, or `test`, read by this final evaluation only; by default the split's
size, 25 / 60, five route types in turn; `--first N` starts at scenario N), more until `--frames`
frames have a decoded mask (the paper's metric e over e.g. 10^4 frames), among `--num_vehicles` vehicles (default: the run's; the
paper drives among 100), and prints the summary; `--out DIR` also writes it with one row per
episode (seed, route type, completion, collision, progress, e) as `summary.json`, and the figures
(frames, video, prediction, collisions) into DIR.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="run directory")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest valid)")
    parser.add_argument("--out", default=None, help="directory for summary.json and the figures")
    parser.add_argument("--split", choices=("validation", "test"), default="validation",
                        help="the scenarios (envs/scenarios.py)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="evaluation episodes (at least; default: the split's size)")
    parser.add_argument("--first", type=int, default=0,
                        help="skip the split's first scenarios (a multiple of 5): a block no choice so far "
                             "has seen, e.g. to check a setting chosen after a test read")
    parser.add_argument("--num_vehicles", type=int, default=None,
                        help="vehicles in the town (default: the run's env.num_vehicles)")
    parser.add_argument("--frames", type=int, default=0,
                        help="keep evaluating until e covers this many frames (paper: 10000)")
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=None,
                        help="act with the mean action (default: the config's eval.deterministic)")
    parser.add_argument("--action_repeat", type=int, default=None,
                        help="ticks per action (default: the config's eval.action_repeat)")
    parser.add_argument("--record", type=int, default=None,
                        help="with --out: episodes whose every frame feeds the figures (default: the "
                             "config's eval.record_episodes)")
    args = parser.parse_args(argv)
    if args.record is not None and args.record < 0:
        parser.error(f"--record must be >= 0, got {args.record}")
    if args.first < 0 or args.first % 5:
        parser.error(f"--first must be a non-negative multiple of 5 (the route types), got {args.first}")
    from jax_interp_drive import envs, evaluation, load_policy
    from jax_interp_drive.envs import scenarios

    try:
        policy = load_policy(args.run, args.step)
    except (ValueError, OSError) as error:       # a bad run directory or checkpoint: one line
        sys.exit(f"error: {error}")
    config = policy.config
    cfg = config.eval
    if args.num_vehicles is not None:
        config.env.num_vehicles = args.num_vehicles
        try:
            envs.validate_config(config.env)
        except ValueError as error:
            sys.exit(f"error: {error}")
    if args.action_repeat is not None:
        cfg.action_repeat = args.action_repeat
    if args.deterministic is not None:
        cfg.deterministic = args.deterministic
    key_eval, key_figures = jax.random.split(jax.random.key(config.seed + 17))
    summary, episodes = evaluation.evaluate(
        policy.algo, policy.agent_state, policy.make_env(), key_eval,
        episodes=scenarios.SIZES[args.split] if args.episodes is None else args.episodes, split=args.split,
        deterministic=cfg.deterministic, gamma=config[config.agent].gamma,
        record_episodes=(cfg.record_episodes if args.record is None else args.record) if args.out else 0,
        keep_last=cfg.failure_frames,
        min_mask_frames=args.frames, first=args.first)
    summary = {**summary, "split": args.split, "first_scenario": args.first,
               "num_vehicles": config.env.num_vehicles, "step": policy.step,
               "rows": evaluation.episode_rows(episodes)}
    print(json.dumps({k: v for k, v in summary.items() if k != "rows"}, indent=2))
    if args.out:
        out = Path(args.out)
        evaluation.write_figures(out, policy.algo, policy.agent_state, episodes, cfg, key_figures,
                                 step=policy.step, dt=config.env.dt)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        print(f"step {policy.step}, repeat {cfg.action_repeat}, "
              f"{'deterministic' if cfg.deterministic else 'stochastic'}: figures and summary in {out}")
    return summary


if __name__ == "__main__":
    main()
