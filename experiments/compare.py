"""The comparison experiment: a grid of methods x seeds, resumable.

    python -m experiments.compare --out runs/compare --methods latent_sac,dqn,ddpg,td3,sac \
        --seeds 0,1,2 --config urban_cpu.py --parallel 1 [--set train.total_steps=20000 ...]

Each cell runs `experiments.run` in its own process with run directory OUT/<method>/seed<k>. A cell
with `final_eval.json` is done and skipped; one with a checkpoint is resumed; so re-running the same
command continues an interrupted grid. `python -m experiments.plot --grid OUT` draws the figure.
"""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import argparse

from experiments.cli import resolve_config_argv

# Method name -> (agent, config overrides). The three latent_sac entries are the paper's variants.
METHODS = {
    "latent_sac": ("latent_sac", []),
    "latent_sac_sensors_only": ("latent_sac", ['latent_sac.reconstruct=("camera","lidar")']),
    "latent_sac_mask_only": ("latent_sac", ['latent_sac.inputs=("birdeye",)',
                                            'latent_sac.reconstruct=("birdeye",)']),
    "dqn": ("dqn", []),
    "ddpg": ("ddpg", []),
    "td3": ("td3", []),
    "sac": ("sac", []),
    # The privileged-state oracle: how much of the gap is perception.
    "sac_state": ("sac_state", []),
    # Ablations of the CPU preset's levers (docs/learning.md), one switched off each, and all.
    "latent_sac_1transition": ("latent_sac", ["latent_sac.sac_transitions=1"]),
    "latent_sac_1step": ("latent_sac", ["latent_sac.n_step=1"]),   # the preset since session 7
    "latent_sac_3step": ("latent_sac", ["latent_sac.n_step=3"]),   # the preset of sessions 4-6
    "latent_sac_2transitions_2step": ("latent_sac", ["latent_sac.sac_transitions=2", "latent_sac.n_step=2"]),
    "latent_sac_no_pretrain": ("latent_sac", ["latent_sac.model_pretrain_steps=0"]),
    "latent_sac_train_every2": ("latent_sac", ["train.train_every=2"]),   # 1 update per 2 env steps
    "latent_sac_no_speedometer": ("latent_sac", ["latent_sac.measurements=()"]),
    "latent_sac_speedometer_std0.1": ("latent_sac", ["latent_sac.measurement_std=0.1"]),
    # Diagnosis: the latent agent handed the oracle's privileged state as a measurement (how far
    # SAC on filtered latents gets with perfect information), and a 4x larger SAC batch.
    "latent_sac_state_measured": ("latent_sac", ['latent_sac.measurements=("state",)',
                                                 "latent_sac.measurement_std=0.1"]),
    "latent_sac_batch128": ("latent_sac", ["latent_sac.batch_size=128", "latent_sac.measurement_std=0.1"]),
    # The diagnosis levers: 32-pixel images over 32 m (1 m per pixel) instead of the preset's 16 m
    # (with SAC on 4 transitions and 3-step returns, as it ran), and SAC on 2 transitions per
    # window with 2-step returns (latents with at least 4 steps of filtering history).
    "latent_sac_1mpx": ("latent_sac", ["env.sensors.view_m=32.0", "env.sensors.ego_offset_m=12.0",
                                       "latent_sac.sac_transitions=4", "latent_sac.n_step=3"]),
    "latent_sac_no_levers": ("latent_sac", ["latent_sac.sac_transitions=1", "latent_sac.n_step=1",
                                            "latent_sac.model_pretrain_steps=0", "train.train_every=2"]),
}



def cell_command(method: str, seed: int, run_dir: Path, config: str, extra: list[str]) -> list[str]:
    """The `experiments.run` command line of one cell (resuming when it has a checkpoint)."""
    agent, overrides = METHODS[method]
    command = [sys.executable, "-m", "experiments.run"]
    if (run_dir / "checkpoints").exists() and any((run_dir / "checkpoints").iterdir()):
        command += ["--resume", str(run_dir)]
    else:
        command += ["--run_dir", str(run_dir)]
    command += resolve_config_argv(["--config", config])
    sets = [f"agent={agent}", f"seed={seed}", f"train.name={method}", *overrides, *extra]
    return command + [f"--config.{item}" for item in sets]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/compare", help="grid directory")
    parser.add_argument("--methods", default=",".join(METHODS), help=f"comma list of {list(METHODS)}")
    parser.add_argument("--seeds", default="0,1,2", help="comma list of seeds")
    parser.add_argument("--config", default="urban_cpu.py", help="experiment config file")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="extra config override for every cell (repeatable)")
    parser.add_argument("--parallel", type=int, default=1, help="cells run at the same time")
    args = parser.parse_args(argv)
    args.methods = [m for m in args.methods.split(",") if m]
    unknown = sorted(set(args.methods) - set(METHODS))
    if unknown:
        parser.error(f"unknown methods {unknown} (known: {list(METHODS)})")
    try:
        args.seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        parser.error(f"--seeds must be integers, got {args.seeds!r}")
    return args


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    out = Path(args.out)
    cells = [(m, s) for m in args.methods for s in args.seeds]
    todo = [(m, s) for m, s in cells if not (out / m / f"seed{s}" / "final_eval.json").exists()]
    print(f"{len(cells)} cells, {len(cells) - len(todo)} done, {len(todo)} to run")
    running: list[tuple[str, int, subprocess.Popen]] = []
    failed = []
    try:
        while todo or running:
            while todo and len(running) < args.parallel:
                method, seed = todo.pop(0)
                run_dir = out / method / f"seed{seed}"
                run_dir.parent.mkdir(parents=True, exist_ok=True)
                command = cell_command(method, seed, run_dir, args.config, args.set)
                log = open(run_dir.parent / f"seed{seed}.log", "a")
                print(f"start {method} seed {seed}: {' '.join(command)}")
                running.append((method, seed, subprocess.Popen(command, stdout=log, stderr=log)))
            for cell in list(running):
                method, seed, process = cell
                if process.poll() is not None:
                    running.remove(cell)
                    status = "done" if process.returncode == 0 else f"FAILED ({process.returncode})"
                    print(f"{status}: {method} seed {seed}")
                    if process.returncode != 0:
                        failed.append((method, seed))
            time.sleep(1.0)
    except KeyboardInterrupt:
        for _, _, process in running:
            process.send_signal(subprocess.signal.SIGINT)   # each run checkpoints on Ctrl-C
        for _, _, process in running:
            process.wait()
        raise
    if failed:
        sys.exit(f"failed cells (see OUT/<method>/seed<k>.log): {failed}")


if __name__ == "__main__":
    main()
