"""Evaluate a run's latest checkpoint: `python -m experiments.evaluate --run RUN_DIR`.

Runs `--episodes` episodes (more until `--frames` frames have a decoded mask, for the paper's
metric e over e.g. 10^4 frames), prints and writes the summary and the figures under
RUN_DIR/evaluate/<step>/.
"""

from __future__ import annotations

import argparse
import json
import sys

import jax


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="run directory")
    parser.add_argument("--episodes", type=int, default=10, help="evaluation episodes (at least)")
    parser.add_argument("--frames", type=int, default=0,
                        help="keep evaluating until e covers this many frames (paper: 10000)")
    parser.add_argument("--deterministic", action=argparse.BooleanOptionalAction, default=None,
                        help="act with the mean action (default: the config's eval.deterministic)")
    parser.add_argument("--action_repeat", type=int, default=None,
                        help="ticks per action (default: the config's eval.action_repeat)")
    parser.add_argument("--seed", type=int, default=None,
                        help="first episode seed (default: the config's eval.seed)")
    args = parser.parse_args(argv)
    from jax_interp_drive import evaluation, training

    config = training.load_config(args.run)
    if args.action_repeat is not None:
        config.eval.action_repeat = args.action_repeat
    if args.deterministic is not None:
        config.eval.deterministic = args.deterministic
    try:
        trainer = training.Trainer(config, run_dir=args.run, resume=True)
    except (ValueError, OSError) as error:       # a bad run directory or checkpoint: one line
        sys.exit(f"error: {error}")
    cfg = config.eval
    key_eval, key_figures = jax.random.split(jax.random.key(config.seed + 17))
    summary, episodes = evaluation.evaluate(
        trainer.algo, trainer.state, trainer.eval_env, key_eval, episodes=args.episodes,
        seed=cfg.seed if args.seed is None else args.seed,
        deterministic=cfg.deterministic, gamma=trainer.agent_config.gamma,
        record_episodes=cfg.record_episodes, keep_last=cfg.failure_frames,
        min_mask_frames=args.frames)
    protocol = f"repeat{cfg.action_repeat}_{'deterministic' if cfg.deterministic else 'stochastic'}"
    out = trainer.run_dir / "evaluate" / f"{trainer.step:08d}_{protocol}"
    evaluation.write_figures(out, trainer.algo, trainer.state, episodes, cfg, key_figures,
                             step=trainer.step, dt=config.env.dt)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    print(f"figures and summary in {out}")
    trainer.close()
    return summary


if __name__ == "__main__":
    main()
