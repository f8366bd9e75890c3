"""The comparison experiment: a grid of methods x seeds, resumable, then its test evaluations.

    python -m experiments.compare --out runs/grid --preset grid --parallel 2     # the whole grid
    python -m experiments.compare --out runs/sweep --preset baseline_sweep --parallel 2   # validation sweeps
    python -m experiments.compare --out runs/compare --methods latent_sac,dqn,ddpg,td3,sac \
        --seeds 0,1,2 --config urban_cpu.py --parallel 1 [--set train.total_steps=20000 ...] \
        [--densities 30,100]

Each cell runs `experiments.run` in its own process with run directory OUT/<method>/seed<k>. A cell
with `final_eval.json` is done and skipped; one with a checkpoint is resumed; so re-running the same
command continues an interrupted grid. With `--densities`, every finished cell is then evaluated
on the test split at each density by `experiments.evaluate` into OUT/<method>/seed<k>/final/
test_<N>v/, and the reference policies (`experiments.reference_policies`) into
OUT/reference/<policy>/seed0/final/test_<N>v/; an evaluation with its summary.json is skipped.
`python -m experiments.results --grid OUT` writes the CSVs, tables and figures;
`python -m experiments.plot --grid OUT` the return figure.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

from experiments.cli import resolve_config_argv
from jax_interp_drive.config import finished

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
    # The privileged-state oracle: how much of the gap is perception; and trained 3x longer (does
    # perfect perception stop colliding with more experience?).
    "sac_state": ("sac_state", []),
    "sac_state_12000": ("sac_state", ["train.total_steps=12000"]),
    # The CPU preset trained 1.5x longer than the README's 4000 steps.
    "latent_sac_6000": ("latent_sac", ["train.total_steps=6000"]),
    "latent_sac_8000": ("latent_sac", ["train.total_steps=8000"]),    # beside the 8000-step levers
    # A cheaper train step: 6 model windows instead of 8, on oneDNN's convolutions (0.056 s against
    # the XLA preset's 0.083-0.089 s in one interleaved run, benchmarks/README.md), 6000 steps;
    # drives as the preset, decodes the cars ahead worse (docs/results.md).
    "latent_sac_mb6_onednn_6000": ("latent_sac", ["latent_sac.model_batch=6", "latent_sac.conv_backend=onednn",
                                                  "train.total_steps=6000"]),
    # Ablations of the CPU preset's levers (CHANGELOG.md), one switched off each, and all.
    "latent_sac_1transition": ("latent_sac", ["latent_sac.sac_transitions=1"]),
    "latent_sac_1step": ("latent_sac", ["latent_sac.n_step=1"]),
    "latent_sac_3step": ("latent_sac", ["latent_sac.n_step=3"]),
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
    # The preset's networks at the paper's widths with every frame reconstructed (its step ~4x dearer).
    "latent_sac_paper_widths": ("latent_sac", ["latent_sac.encoder_channels=(32,64,128,256)",
                                               "latent_sac.decoder_channels=(256,128,64,32)",
                                               "latent_sac.decode_frames=0"]),
    "latent_sac_updates2": ("latent_sac", ["train.updates_per_step=2"]),   # 2 train iterations per env step
    # The lever that decoded the cars best at 4000 steps, trained as long as the grid's latent SAC.
    "latent_sac_updates2_6000": ("latent_sac", ["train.updates_per_step=2", "train.total_steps=6000"]),
    # Two updates per step among 60 training vehicles (30 rising to 60 over the random phase; the
    # evaluations stay at 30): the lever that decoded the cars best with the one that gave the
    # critic the most collisions.
    "latent_sac_updates2_train60v_6000": ("latent_sac", ["train.updates_per_step=2", "train.curriculum_vehicles=60",
                                                         "train.curriculum_steps=1000", "train.total_steps=6000"]),
    # The same, trained to 8000 steps: it completed fewer routes than the preset at 6000.
    "latent_sac_updates2_train60v_8000": ("latent_sac", ["train.updates_per_step=2", "train.curriculum_vehicles=60",
                                                         "train.curriculum_steps=1000", "train.total_steps=8000"]),
    # The cheapest step measured for the preset: 2 of 8 frames reconstructed, 24 SAC windows.
    "latent_sac_df2b24_6000": ("latent_sac", ["latent_sac.decode_frames=2", "latent_sac.batch_size=24",
                                              "train.total_steps=6000"]),
    # One encoder over camera and lidar stacked along channels instead of one per sensor (summed).
    "latent_sac_fused_inputs_6000": ("latent_sac", ["latent_sac.fuse_inputs=True", "train.total_steps=6000"]),
    # Levers for the other vehicles in the latent: vehicle pixels weighted 1x (every pixel alike, as
    # in the paper) and 10x in the mask likelihood instead of the preset's 30x; DreamerV3's KL
    # balance and free nats; a view reaching 20 m ahead (24 m at 0.75 m/px).
    "latent_sac_vehicle_weight1": ("latent_sac", ["latent_sac.mask_class_weights.vehicle=1.0"]),
    "latent_sac_vehicle_weight10": ("latent_sac", ["latent_sac.mask_class_weights.vehicle=10.0"]),
    "latent_sac_kl_balance": ("latent_sac", ["latent_sac.kl_balance=0.8", "latent_sac.free_nats=1.0"]),
    # The lidar's pixels under a vehicle of the true mask weighted 30x, as the mask's vehicle pixels.
    "latent_sac_lidar_vehicle30": ("latent_sac", ["latent_sac.lidar_vehicle_weight=30.0"]),
    "latent_sac_view20m": ("latent_sac", ["env.sensors.view_m=24.0", "env.sensors.ego_offset_m=4.0"]),
    # The two best of them together: the KL balance's driving with two updates' vehicles.
    "latent_sac_kl_updates2": ("latent_sac", ["latent_sac.kl_balance=0.8", "latent_sac.free_nats=1.0",
                                              "train.updates_per_step=2"]),
    # The paper's view on the preset: 64x64 pixels over 32 m (0.5 m per pixel, 20 m ahead and 12 m
    # behind, 16 m to each side) instead of 32x32 over 16 m (12 m ahead); oneDNN's convolutions
    # (0.18 s per train step against XLA's 0.24 s at 64x64 on the AMD EPYC, benchmarks/README.md).
    "latent_sac_paper_view": ("latent_sac", ["env.sensors.image_size=64", "env.sensors.view_m=32.0",
                                             "env.sensors.ego_offset_m=12.0", "latent_sac.conv_backend=onednn"]),
    # The traffic signals in the reward: crossing a red stop line costs what a collision costs
    # (200), without ending the episode (the paper's reward does not see the signals).
    "latent_sac_red_penalty": ("latent_sac", ["env.reward.r_red=200.0"]),
    # A dense signal before the rear ends: the bumper gap's shortfall below 2 m + 1 s x speed to the
    # nearest vehicle in the ego's path costs up to 10 per tick (env.reward.r_headway), 6000 steps.
    "latent_sac_headway_6000": ("latent_sac", ["env.reward.r_headway=10.0", "train.total_steps=6000"]),
    # Denser training traffic: 30 vehicles rising to the paper's 100 over the first 3000 steps.
    "latent_sac_curriculum100": ("latent_sac", ["train.curriculum_vehicles=100", "train.curriculum_steps=3000"]),
    "latent_sac_no_levers": ("latent_sac", ["latent_sac.sac_transitions=1", "latent_sac.n_step=1",
                                            "latent_sac.model_pretrain_steps=0", "train.train_every=2"]),
    # DQN's reward scale (its validation sweep with `dqn` at 1): rewards of ~10 per step put half of
    # its TD errors beyond Huber's δ = 1, and its greedy action is one action in every state.
    "dqn_reward_scale0.1": ("dqn", ["dqn.reward_scale=0.1"]),
    "dqn_reward_scale0.01": ("dqn", ["dqn.reward_scale=0.01"]),
    # The other baselines' validation sweeps: the acting noise of DDPG (OU, default σ 0.2) and TD3
    # (white, default σ 0.1), which sets what their replay holds; the learning rates of SAC-LSTM
    # (actor, critic and α alike, default 3e-4).
    "ddpg_noise0.1": ("ddpg", ["ddpg.exploration_noise=0.1"]),
    "ddpg_noise0.4": ("ddpg", ["ddpg.exploration_noise=0.4"]),
    "td3_noise0.2": ("td3", ["td3.exploration_noise=0.2"]),
    "td3_noise0.4": ("td3", ["td3.exploration_noise=0.4"]),
    "sac_lr1e-4": ("sac", ["sac.actor_lr=1e-4", "sac.critic_lr=1e-4", "sac.alpha_lr=1e-4"]),
    "sac_lr1e-3": ("sac", ["sac.actor_lr=1e-3", "sac.critic_lr=1e-3", "sac.alpha_lr=1e-3"]),
}
BASELINE_SWEEP = {"dqn": ("dqn", "dqn_reward_scale0.1", "dqn_reward_scale0.01"),
                  "ddpg": ("ddpg_noise0.1", "ddpg", "ddpg_noise0.4"),
                  "td3": ("td3", "td3_noise0.2", "td3_noise0.4"),
                  "sac": ("sac_lr1e-4", "sac", "sac_lr1e-3")}
GRID_BASELINES = ("dqn_reward_scale0.1", "ddpg_noise0.4", "td3_noise0.4", "sac_lr1e-3", "sac_state")

# The grids that `--preset` names: method -> seeds, the overrides of every cell, the test densities.
PRESETS = {
    # The comparison of docs/results.md: latent SAC on 5 seeds; every baseline, at the best setting
    # of its validation sweep (docs/baseline_sweep.md), and the oracle on 3; 6000 steps for all.
    "grid": {"cells": {"latent_sac_6000": range(5), **{m: range(3) for m in GRID_BASELINES}},
             "sets": ["train.total_steps=6000"], "densities": (30, 100)},
    # The levers for the other vehicles in the latent, on validation (no test evaluation): 2 seeds each.
    "vehicle_levers": {"cells": {m: range(2) for m in ("latent_sac_view20m", "latent_sac_curriculum100",
                                                       "latent_sac_kl_balance", "latent_sac_updates2")},
                       "sets": [], "densities": ()},
    # The baselines' tuning sweeps on validation (no test evaluation): 3 settings each, seed 0.
    "baseline_sweep": {"cells": {m: range(1) for settings in BASELINE_SWEEP.values() for m in settings},
                       "sets": [], "densities": ()},
}
TEST_SPLIT = "test"
REFERENCE = "reference"          # OUT/reference/<policy>/seed0: the reference policies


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


def evaluation_command(run_dir: Path, vehicles: int) -> list[str]:
    """The `experiments.evaluate` command of a finished cell's test evaluation among ``vehicles``."""
    return [sys.executable, "-m", "experiments.evaluate", "--run", str(run_dir), "--split", TEST_SPLIT,
            "--num_vehicles", str(vehicles), "--out", str(evaluation_dir(run_dir, vehicles))]


def evaluation_dir(run_dir: Path, vehicles: int) -> Path:
    return run_dir / "final" / f"{TEST_SPLIT}_{vehicles}v"


def reference_dir(out: Path, policy: str) -> Path:
    """OUT/reference/<policy name as a path>/seed0."""
    return out / REFERENCE / policy.replace(", ", "_").replace(" ", "_") / "seed0"


def reference_command(policy: str, vehicles: int, out: Path, config: str) -> list[str]:
    """This module's command that evaluates one reference policy on the test split."""
    return [sys.executable, "-m", "experiments.compare", "--reference", policy, "--num_vehicles", str(vehicles),
            "--config", config, "--out", str(out)]


def evaluate_reference(policy: str, vehicles: int, out: Path, config_file: str) -> Path:
    """Drives reference policy ``policy`` (``experiments.reference_policies``) over the test
    scenarios among ``vehicles`` vehicles; writes its summary with the episode rows, in the keys
    of `experiments.evaluate`'s, to summary.json."""
    from experiments import reference_policies
    from experiments.cli import load_config_file
    from jax_interp_drive import envs
    from jax_interp_drive.envs import scenarios

    config = load_config_file(config_file)
    config.env.num_vehicles = vehicles
    envs.validate_config(config.env)
    figures, rows = reference_policies.evaluate(config, reference_policies.POLICIES[policy],
                                                scenarios.SIZES[TEST_SPLIT], split=TEST_SPLIT)
    summary = {"route_progress": figures["route_progress"], "route_completion_rate": figures["route_completion"],
               "collision_rate": figures["collision_rate"], "return": figures["ret"],
               **{key: value for key, value in figures.items() if key.startswith("completion/")},
               "split": TEST_SPLIT, "num_vehicles": vehicles, "step": 0, "rows": rows}
    directory = evaluation_dir(reference_dir(out, policy), vehicles)
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "summary.json").write_text(json.dumps(summary, indent=2))
    return directory


def _ints(parser: argparse.ArgumentParser, flag: str, text: str) -> list[int]:
    try:
        return [int(item) for item in text.split(",") if item]
    except ValueError:
        parser.error(f"{flag} must be comma-separated integers, got {text!r}")


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", default="runs/compare", help="grid directory")
    parser.add_argument("--preset", choices=sorted(PRESETS), default=None,
                        help="a named grid: its methods and seeds, overrides and densities")
    parser.add_argument("--methods", default=None, help=f"comma list of {list(METHODS)} (default: all)")
    parser.add_argument("--seeds", default="0,1,2", help="comma list of seeds")
    parser.add_argument("--config", default="urban_cpu.py", help="experiment config file")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="extra config override for every cell (repeatable)")
    parser.add_argument("--densities", default=None,
                        help="comma list of vehicle counts for the final test evaluations (default: none, "
                             "or the preset's)")
    parser.add_argument("--parallel", type=int, default=1, help="processes run at the same time")
    parser.add_argument("--reference", choices=sorted(reference_policies_names()), default=None,
                        help="(used by the grid) evaluate this reference policy on test, then exit")
    parser.add_argument("--num_vehicles", type=int, default=None, help="with --reference: the density")
    args = parser.parse_args(argv)
    if args.reference is not None:
        if args.num_vehicles is None:
            parser.error("--reference needs --num_vehicles")
        return args
    if args.preset and args.methods:
        parser.error("--preset fixes the methods and seeds; give either --preset or --methods")
    if args.parallel < 1:
        parser.error(f"--parallel must be >= 1, got {args.parallel}")
    preset = PRESETS.get(args.preset, {})
    if preset:
        args.cells = [(m, int(s)) for m, seeds in preset["cells"].items() for s in seeds]
        args.set = list(preset["sets"]) + args.set
    else:
        methods = [m for m in (args.methods or ",".join(METHODS)).split(",") if m]
        unknown = sorted(set(methods) - set(METHODS))
        if unknown:
            parser.error(f"unknown methods {unknown} (known: {list(METHODS)})")
        args.cells = [(m, s) for m in methods for s in _ints(parser, "--seeds", args.seeds)]
    args.densities = (_ints(parser, "--densities", args.densities) if args.densities is not None
                      else list(preset.get("densities", ())))
    if any(n < 0 for n in args.densities):
        parser.error(f"--densities must be vehicle counts >= 0, got {args.densities}")
    return args


def reference_policies_names() -> list[str]:
    from experiments import reference_policies
    return list(reference_policies.POLICIES)


def plan_evaluations(out: Path, cells: list[tuple[str, int]], densities: list[int], config: str
                     ) -> list[tuple[str, list[str], Path]]:
    """(label, command, log) of every test evaluation still to run: each finished cell (with
    final_eval.json) and each reference policy at each density, unless its summary.json exists."""
    jobs = []
    for vehicles in densities:
        for method, seed in cells:
            run_dir = out / method / f"seed{seed}"
            if finished(run_dir) and not (evaluation_dir(run_dir, vehicles) / "summary.json").exists():
                jobs.append((f"test {method} seed {seed} {vehicles}v", evaluation_command(run_dir, vehicles),
                             run_dir.parent / f"seed{seed}.test_{vehicles}v.log"))
        for policy in reference_policies_names():
            directory = reference_dir(out, policy)
            if not (evaluation_dir(directory, vehicles) / "summary.json").exists():
                jobs.append((f"test {policy} {vehicles}v", reference_command(policy, vehicles, out, config),
                             directory.parent / f"test_{vehicles}v.log"))
    return jobs


def run_jobs(jobs: list[tuple[str, list[str], Path]], parallel: int) -> list[str]:
    """Runs the commands, ``parallel`` at a time, each logging to its file; returns the labels of
    those that failed. Ctrl-C passes SIGINT on (a training run checkpoints on it) and re-raises."""
    todo, running, failed = list(jobs), [], []
    try:
        while todo or running:
            while todo and len(running) < parallel:
                label, command, log_path = todo.pop(0)
                log_path.parent.mkdir(parents=True, exist_ok=True)
                print(f"start {label}: {' '.join(command)}", flush=True)
                with open(log_path, "a") as log:
                    running.append((label, subprocess.Popen(command, stdout=log, stderr=log)))
            for job in list(running):
                label, process = job
                if process.poll() is not None:
                    running.remove(job)
                    print(f"{'done' if process.returncode == 0 else f'FAILED ({process.returncode})'}: {label}",
                          flush=True)
                    if process.returncode != 0:
                        failed.append(label)
            time.sleep(1.0)
    except KeyboardInterrupt:
        for _, process in running:
            process.send_signal(subprocess.signal.SIGINT)
        for _, process in running:
            process.wait()
        raise
    return failed


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    out = Path(args.out)
    if args.reference is not None:
        print(evaluate_reference(args.reference, args.num_vehicles, out, args.config))
        return
    todo = [(m, s) for m, s in args.cells if not finished(out / m / f"seed{s}")]
    print(f"{len(args.cells)} cells, {len(args.cells) - len(todo)} done, {len(todo)} to run")
    failed = run_jobs([(f"{m} seed {s}", cell_command(m, s, out / m / f"seed{s}", args.config, args.set),
                        out / m / f"seed{s}.log") for m, s in todo], args.parallel)
    evaluations = plan_evaluations(out, args.cells, args.densities, args.config)
    if evaluations:
        print(f"{len(evaluations)} test evaluations to run")
        failed += run_jobs(evaluations, args.parallel)
    if failed:
        sys.exit(f"failed (see the .log beside each run directory): {failed}")


if __name__ == "__main__":
    main()
