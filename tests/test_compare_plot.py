"""The comparison grid's command lines, and the figure and table from synthetic logs."""

from pathlib import Path

import numpy as np
import pytest

from experiments import compare, plot
from jax_interp_drive.logger import MetricsLogger


def _write_run(run_dir, evals):
    with MetricsLogger(run_dir) as logger:
        for step, ret, collision, e in evals:
            logger.write(step, {"loss": 1.0}, prefix="train/")
            logger.write(step, {"return": ret, "collision_rate": collision,
                                "route_completion_rate": 1 - collision, "mask_error_e": e},
                         prefix="eval/")


def test_plot_table_numbers_on_partial_grid(tmp_path):
    grid = tmp_path / "grid"
    _write_run(grid / "latent_sac" / "seed0", [(100, 1.0, 1.0, 0.2), (200, 3.0, 0.0, 0.1)])
    _write_run(grid / "latent_sac" / "seed1", [(100, 2.0, 1.0, 0.3), (200, 5.0, 1.0, 0.05),
                                               (300, 9.0, 0.0, 0.01)])  # ahead: cut to step 200
    _write_run(grid / "dqn" / "seed0", [(100, -4.0, 1.0, float("nan"))])
    (grid / "td3").mkdir(parents=True)                                  # started, nothing logged
    results = plot.collect(grid)
    assert sorted(results) == ["dqn", "latent_sac"]
    np.testing.assert_array_equal(results["latent_sac"]["steps"], [100, 200])
    np.testing.assert_array_equal(results["latent_sac"]["return"], [[1.0, 3.0], [2.0, 5.0]])
    rows = {r["method"]: r for r in plot.table_rows(results)}
    assert rows["latent_sac"]["return"] == 4.0 and rows["latent_sac"]["return_std"] == 1.0
    assert rows["latent_sac"]["collision_rate"] == 0.5
    np.testing.assert_allclose(rows["latent_sac"]["e"], 0.075)
    assert rows["dqn"]["steps"] == 100 and np.isnan(rows["dqn"]["e"])
    csv_path, md_path = plot.write_tables(list(rows.values()), tmp_path / "table")
    assert "| latent_sac | 2 | 200 | 4 ± 1 |" in md_path.read_text()
    assert csv_path.read_text().splitlines()[0].startswith("method,seeds,steps,return")


def test_plot_resumed_run_repeats_steps(tmp_path):
    run = tmp_path / "grid" / "td3" / "seed0"
    _write_run(run, [(100, 1.0, 0.0, 0.0), (200, 2.0, 0.0, 0.0)])
    _write_run(run, [(200, 7.0, 0.0, 0.0)])                             # re-logged after resume
    results = plot.collect(tmp_path / "grid")
    np.testing.assert_array_equal(results["td3"]["return"], [[1.0, 7.0]])


def test_plot_main_writes_figure_and_tables(tmp_path):
    grid = tmp_path / "grid"
    _write_run(grid / "sac" / "seed0", [(100, 1.0, 0.0, 0.0), (200, 2.0, 0.0, 0.0)])
    plot.main([f"--grid={grid}"])
    for suffix in (".png", ".svg", ".csv", ".md"):
        assert (grid / ("comparison" + suffix)).stat().st_size > 0


def test_learning_curves_csv_and_include_of_an_earlier_csv(tmp_path):
    first, second = tmp_path / "first", tmp_path / "second"
    for grid, method, returns in ((first, "sac_state", (1.0, 2.0)), (second, "latent_sac", (3.0, 4.0))):
        run = grid / method / "seed0"
        run.mkdir(parents=True)
        (run / "config.json").write_text("{}")
        _write_run(run, [(1000, returns[0], 0.5, 0.1), (2000, returns[1], 0.0, float("nan"))])
    plot.main([f"--grid={first}", "--learning", f"--out={tmp_path / 'a'}"])
    plot.main([f"--grid={second}", "--learning", f"--out={tmp_path / 'b'}", f"--include={tmp_path / 'a.csv'}"])
    rows = plot.read_learning_csv(tmp_path / "b.csv")
    assert [(r["method"], r["env_steps"], r["return"]) for r in rows] == [
        ("sac_state", 1000, 1.0), ("sac_state", 2000, 2.0), ("latent_sac", 1000, 3.0), ("latent_sac", 2000, 4.0)]
    assert rows[0]["collision_rate"] == 0.5 and np.isnan(rows[1]["mask_error_e"]) and rows[0]["wall_s"] >= 0
    assert (tmp_path / "b.png").stat().st_size > 0 and (tmp_path / "b.svg").stat().st_size > 0
    (tmp_path / "bad.csv").write_text("method,seed\nx,0\n")
    with pytest.raises(SystemExit, match="columns"):
        plot.main([f"--grid={second}", "--learning", f"--include={tmp_path / 'bad.csv'}"])


def test_learning_wall_time_skips_the_gap_between_a_stop_and_its_resume(tmp_path):
    import json
    import os
    run = tmp_path / "grid" / "latent_sac" / "seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    for stamp in (1000, 90000):                        # the first start and a resume a day later
        (run / f"events.out.tfevents.{stamp}.host").write_bytes(b"")
    evals = [(1000, 1300.0), (2000, 1600.0), (3000, 90100.0), (4000, 90400.0)]   # (step, wall_time)
    with open(run / "metrics.jsonl", "w") as f:
        for step, wall in evals:
            f.write(json.dumps({"step": step, "wall_time": wall, "eval/return": 1.0}) + "\n")
    rows = plot.learning_rows(tmp_path / "grid")
    # 600 s in the first process (1000 -> its last record at 1600), then 100 s and 400 s after resume
    assert [(r["env_steps"], r["wall_s"]) for r in rows] == [(1000, 300.0), (2000, 600.0), (3000, 700.0),
                                                               (4000, 1000.0)]
    os.utime(run / "config.json", (89880.0, 89880.0))  # the resume wrote it 120 s before its log opened
    rows = plot.learning_rows(tmp_path / "grid")
    assert [r["wall_s"] for r in rows] == [300.0, 600.0, 820.0, 1120.0]
    with open(run / "metrics.jsonl", "w") as f:        # the run's own count wins where it logged one
        for (step, wall), seconds in zip(evals, (310.0, 620.0, 650.0, 950.0)):
            f.write(json.dumps({"step": step, "wall_time": wall, "eval/return": 1.0,
                                "eval/run_seconds": seconds}) + "\n")
    assert [r["wall_s"] for r in plot.learning_rows(tmp_path / "grid")] == [310.0, 620.0, 650.0, 950.0]


def test_compare_cell_command_new_and_resumed(tmp_path):
    run_dir = tmp_path / "td3" / "seed1"
    command = compare.cell_command("latent_sac_mask_only", 1, run_dir, "urban_cpu.py", ["x=1"])
    assert command[command.index("--run_dir") + 1] == str(run_dir)
    assert "--config.agent=latent_sac" in command and "--config.seed=1" in command
    assert '--config.latent_sac.inputs=("birdeye",)' in command and "--config.x=1" in command
    assert command[command.index("--config") + 1].endswith("experiments/urban_cpu.py")
    (run_dir / "checkpoints" / "5").mkdir(parents=True)
    command = compare.cell_command("td3", 1, run_dir, "urban_cpu.py", [])
    assert command[command.index("--resume") + 1] == str(run_dir) and "--run_dir" not in command


def test_compare_rejects_unknown_method():
    with pytest.raises(SystemExit):
        compare.parse_args(["--methods", "latent_sac,ppo"])


def test_learning_figure_gains_the_per_class_iou_row_and_csv_columns(tmp_path):
    run = tmp_path / "grid" / "latent_sac" / "seed0"
    run.mkdir(parents=True)
    (run / "config.json").write_text("{}")
    _write_run(run, [(1000, 1.0, 0.0, 0.1)])
    with MetricsLogger(run) as logger:   # a later evaluation that has the per-class metrics
        logger.write(2000, {"return": 2.0, "mask_iou/vehicle": 0.25, "mask_iou/road": 0.75}, prefix="eval/")
    plot.main([f"--grid={tmp_path / 'grid'}", "--learning", f"--out={tmp_path / 'a'}"])
    header = (tmp_path / "a.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["mask_iou_road", "mask_iou_vehicle"]
    rows = plot.read_learning_csv(tmp_path / "a.csv")
    assert np.isnan(rows[0]["mask_iou_vehicle"]) and rows[1]["mask_iou_vehicle"] == 0.25
    import matplotlib.image
    assert matplotlib.image.imread(tmp_path / "a.png").shape[0] > 5.5 * 2.6 * 90     # 6 panel rows


def test_compare_grid_preset_cells_overrides_and_densities():
    args = compare.parse_args(["--preset", "grid"])
    seeds = {}
    for method, seed in args.cells:
        seeds.setdefault(method, []).append(seed)
    assert seeds == {"latent_sac_6000": [0, 1, 2, 3, 4],
                     **{m: [0, 1, 2] for m in ("dqn_reward_scale0.1", "ddpg_noise0.4", "td3_noise0.4", "sac_lr1e-3",
                                                "sac_state")}}
    assert args.set == ["train.total_steps=6000"] and args.densities == [30, 100]
    agents = {compare.METHODS[m][0] for m in seeds}
    assert agents == {"latent_sac", "dqn", "ddpg", "td3", "sac", "sac_state"}          # every baseline
    assert compare.parse_args(["--preset", "grid", "--densities", "100"]).densities == [100]
    sweep = compare.parse_args(["--preset", "baseline_sweep", "--set", "train.total_steps=6000"])
    agents = sorted(compare.METHODS[method][0] for method, _ in sweep.cells)
    assert sweep.densities == [] and agents == sorted(["dqn", "ddpg", "td3", "sac"] * 3)
    assert compare.cell_command("dqn_reward_scale0.01", 1, Path("r"), "urban_cpu.py", sweep.set)[-3:] == [
        "--config.train.name=dqn_reward_scale0.01", "--config.dqn.reward_scale=0.01", "--config.train.total_steps=6000"]
    plain = compare.parse_args(["--methods", "dqn", "--seeds", "3,4"])
    assert plain.cells == [("dqn", 3), ("dqn", 4)] and plain.densities == []
    with pytest.raises(SystemExit):
        compare.parse_args(["--preset", "grid", "--methods", "dqn"])
    with pytest.raises(SystemExit):
        compare.parse_args(["--densities", "30,many"])


def test_compare_plans_the_test_evaluations_still_to_run(tmp_path):
    done, unfinished, evaluated = (tmp_path / "dqn" / "seed0", tmp_path / "dqn" / "seed1", tmp_path / "td3" / "seed0")
    for run in (done, unfinished, evaluated):
        run.mkdir(parents=True)
    (done / "final_eval.json").write_text("{}")
    (evaluated / "final_eval.json").write_text("{}")
    (evaluated / "final" / "test_30v").mkdir(parents=True)
    (evaluated / "final" / "test_30v" / "summary.json").write_text("{}")
    straight = compare.reference_dir(tmp_path, "straight, full throttle")
    assert straight == tmp_path / "reference" / "straight_full_throttle" / "seed0"
    (straight / "final" / "test_100v").mkdir(parents=True)
    (straight / "final" / "test_100v" / "summary.json").write_text("{}")
    jobs = compare.plan_evaluations(tmp_path, [("dqn", 0), ("dqn", 1), ("td3", 0)], [30, 100], "urban_cpu.py")
    labels = [label for label, _, _ in jobs]
    references = compare.reference_policies_names()
    assert labels == (["test dqn seed 0 30v"] + [f"test {p} 30v" for p in references]
                      + ["test dqn seed 0 100v", "test td3 seed 0 100v"]
                      + [f"test {p} 100v" for p in references if p != "straight, full throttle"])
    command = jobs[0][1]
    assert command[1:3] == ["-m", "experiments.evaluate"] and command[command.index("--run") + 1] == str(done)
    assert command[command.index("--split") + 1] == "test" and command[command.index("--num_vehicles") + 1] == "30"
    assert command[command.index("--out") + 1] == str(done / "final" / "test_30v")
    reference = jobs[1][1]
    assert reference[reference.index("--reference") + 1] == references[0] and "--num_vehicles" in reference
