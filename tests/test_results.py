"""The results pipeline on a synthetic grid: run directories -> CSVs -> tables and figures."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from experiments import results
from jax_interp_drive.logger import MetricsLogger

TYPES = results.ROUTE_TYPES
SCENARIOS = [3_000_000 + i for i in range(10)]        # two of each route type, in turn
RETIRED = [2_500_000 + i for i in range(10)]          # the same kinds in a retired test draw


def _episodes(completed, e=None, scenarios=SCENARIOS):
    return [{"seed": s, "route_type": TYPES[i % 5], "route_completed": bool(c), "collision": not c and i % 2 == 0,
             "route_progress": 1.0 if c else 0.1 * (i + 1), "return": 1.0, "length_ticks": 10,
             "mask_error_e": e} for i, (s, c) in enumerate(zip(scenarios, completed))]


def _summary(episodes, **extra):
    summary = {"route_progress": float(np.mean([ep["route_progress"] for ep in episodes])),
               "route_completion_rate": float(np.mean([ep["route_completed"] for ep in episodes])),
               "collision_rate": float(np.mean([ep["collision"] for ep in episodes])), **extra}
    for kind in TYPES:
        of_kind = [ep["route_completed"] for ep in episodes if ep["route_type"] == kind]
        summary[f"completion/{kind}"] = float(np.mean(of_kind))
    return summary


def _write(directory, episodes, in_summary=False, **extra):
    directory.mkdir(parents=True)
    summary = _summary(episodes, **extra)
    if in_summary:
        summary["rows"] = episodes
    else:
        (directory / "episodes.json").write_text(json.dumps(episodes))
    (directory / "summary.json").write_text(json.dumps(summary))


def _run(grid, method, seed, curve, final, finished=True):
    """A run: validation evaluations at 1000 / 2000 (completion pattern per step) and a final test;
    ``final_eval.json`` when ``finished``."""
    run = grid / method / f"seed{seed}"
    run.mkdir(parents=True)
    if finished:
        (run / "final_eval.json").write_text(json.dumps({"step": curve[-1][0]}))
    (run / "config.json").write_text(json.dumps({"env": {"num_vehicles": 30}, "eval": {"split": "validation"}}))
    with MetricsLogger(run) as logger:
        for step, completed in curve:
            logger.write(step, {"return": 1.0}, prefix="eval/")
            _write(run / "eval" / f"{step:08d}", _episodes(completed, e=0.05), mask_error_e=0.05,
                   **{"mask_error/vehicle": 0.1 * (seed + 1)})
    for vehicles, completed in final.items():
        _write(run / "final" / f"test_{vehicles}v", _episodes(completed), in_summary=True,
               step=curve[-1][0], split="test", num_vehicles=vehicles, **{"mask_iou/vehicle": 0.4})


@pytest.fixture(scope="module")
def grid(tmp_path_factory):
    grid = tmp_path_factory.mktemp("grid")
    ones, zeros = [1] * 10, [0] * 10
    half = [1, 0, 1, 0, 0] * 2                             # completes the straight and right routes
    for seed in range(3):
        _run(grid, "latent_sac", seed, [(1000, half), (2000, ones if seed else half)],
             {30: ones if seed < 2 else half, 100: half})
    _run(grid, "dqn", 0, [(1000, zeros), (2000, zeros)], {30: zeros})
    (grid / "dqn" / "seed0.old").mkdir()                   # not a run directory: left alone
    reference = grid / results.REFERENCE / "straight" / "seed0" / "final" / "test_30v"
    _write(reference, _episodes(half), in_summary=True, step=0)
    return grid


def test_a_retired_test_draw_stays_in_the_csv_and_out_of_the_tables(grid, tmp_path):
    results.main(["--grid", str(grid), "--out", str(tmp_path / "a" / "results"), "--reps", "50"])
    rows = results.read_csv(tmp_path / "a" / "results.csv", results.COLUMNS)
    episodes = results.read_csv(tmp_path / "a" / "results_episodes.csv", results.EPISODE_COLUMNS)
    old = [dict(r, method="old_draw") for r in rows if r["method"] == "dqn"]
    old_episodes = [dict(e, method="old_draw", scenario=RETIRED[e["scenario"] - SCENARIOS[0]])
                    if e["split"] == "test" else dict(e, method="old_draw")
                    for e in episodes if e["method"] == "dqn"]
    results.write_csv(rows + old, results.COLUMNS, tmp_path / "b.csv")
    results.write_csv(episodes + old_episodes, results.EPISODE_COLUMNS, tmp_path / "b_episodes.csv")
    assert results.retired_evaluations(episodes + old_episodes) == {("old_draw", 0, "test", 30, 2000)}
    results.main(["--csv", str(tmp_path / "b"), "--out", str(tmp_path / "c" / "results"), "--reps", "50"])
    text = (tmp_path / "c" / "results.md").read_text()
    test, validation = text.split("## Validation")[0], text.split("## Validation")[1]
    assert "| old_draw |" not in test and "| dqn | 1 | 10 |" in test      # its test rows left out
    assert "| old_draw | 1 | 10 |" in validation                           # its validation rows kept
    assert "1 test evaluations of retired draws stay in the CSVs" in text


def test_collect_rows_by_hand(grid):
    rows, episodes = results.collect(grid)
    keys = sorted((r["method"], r["seed"], r["split"], r["num_vehicles"], r["env_steps"]) for r in rows)
    assert len(keys) == len(set(keys)) == 3 * 4 + 3 + 1
    assert ("straight", 0, "test", 30, 0) in keys and ("dqn", 0, "validation", 30, 2000) in keys
    row = next(r for r in rows if (r["method"], r["seed"], r["split"], r["num_vehicles"]) == ("latent_sac", 2, "test", 30))
    assert row["episodes"] == 10 and row["route_completion"] == 0.4 and row["env_steps"] == 2000
    assert (row["completion_straight"], row["completion_left"], row["completion_right"]) == (1.0, 0.0, 1.0)
    assert row["mask_iou_vehicle"] == 0.4 and math.isnan(row["mask_error_e"])    # no e in that summary
    validation = next(r for r in rows if (r["method"], r["seed"], r["env_steps"]) == ("latent_sac", 0, 1000))
    assert validation["mask_error_e"] == 0.05 and validation["wall_s"] >= 0.0
    reference = next(r for r in rows if r["method"] == "straight")
    assert math.isnan(reference["wall_s"]) and reference["seed"] == 0
    assert len(episodes) == 10 * len(rows)
    assert {ep["scenario"] for ep in episodes} == set(SCENARIOS)


def test_an_unfinished_run_is_left_out_unless_asked_for(tmp_path, capsys):
    grid, half = tmp_path / "grid", [1, 0, 1, 0, 0] * 2
    _run(grid, "td3", 0, [(1000, half), (2000, half)], {30: half})
    _run(grid, "td3", 1, [(1000, [0] * 10)], {}, finished=False)          # stopped after 1000 steps
    rows, _ = results.collect(grid)
    assert {(r["seed"], r["env_steps"]) for r in rows} == {(0, 1000), (0, 2000)}
    err = capsys.readouterr().err
    assert "left out 1 unfinished runs" in err and "td3/seed1" in err
    rows, _ = results.collect(grid, unfinished=True)
    assert {(r["seed"], r["env_steps"]) for r in rows} == {(0, 1000), (0, 2000), (1, 1000)}
    results.main(["--grid", str(grid), "--out", str(tmp_path / "a" / "results"), "--reps", "50"])
    validation = (tmp_path / "a" / "results.md").read_text().split("## Validation, 30 vehicles")[1]
    assert "| td3 | 1 | 10 | 0.40 [" in validation             # seed 0 alone, at 2000 steps


def test_score_matrix_aligns_scenarios_across_seeds():
    rows = [{"seed": 1, "scenario": 7, "x": 1.0}, {"seed": 0, "scenario": 7, "x": 2.0},
            {"seed": 0, "scenario": 5, "x": 3.0}, {"seed": 1, "scenario": 5, "x": 4.0},
            {"seed": 0, "scenario": 9, "x": 5.0}]                       # seed 1 never drove 9
    np.testing.assert_array_equal(results.score_matrix(rows, "x"), [[3.0, 2.0], [4.0, 1.0]])
    with pytest.raises(ValueError, match=r"the seeds \[0, 1\] share no scenario"):
        results.score_matrix([{"seed": 0, "scenario": 1, "x": 0.0}, {"seed": 1, "scenario": 2, "x": 0.0}], "x")


def test_grid_to_csv_tables_and_figures_and_redraw_from_csv(grid, tmp_path):
    written = results.main(["--grid", str(grid), "--out", str(tmp_path / "a" / "results"), "--reps", "200"])
    names = sorted(p.name for p in written)
    assert names == ["results.csv", "results.md", "results_curves.png", "results_episodes.csv", "results_profile.png"]
    text = (tmp_path / "a" / "results.md").read_text()
    assert "## Test, 30 vehicles" in text and "## Test, 100 vehicles" in text
    # validation at the last step (2000): latent_sac seed 0 completes 4 of 10, seeds 1, 2 all: 24/30
    validation = text.split("## Validation, 30 vehicles")[1].split("##")[0].splitlines()
    assert any(l.startswith("| latent_sac | 3 | 10 | 0.80 [") for l in validation)
    assert any(l.startswith("| dqn | 1 | 10 | 0.00 [0.00, 0.00] |") for l in validation)
    assert not any(l.startswith("| straight |") for l in validation)       # reference: test only
    # latent_sac at 30 vehicles: seeds 0, 1 complete all 10 scenarios, seed 2 four: mean 24/30
    line = next(l for l in text.splitlines() if l.startswith("| latent_sac | 3 | 10 | 0.80 ["))
    assert " | 0.050 |" not in line and line.endswith("| – |")              # no e on test episodes
    assert next(l for l in text.splitlines() if l.startswith("| dqn | 1 | 10 | 0.00 [0.00, 0.00] |"))
    assert next(l for l in text.splitlines() if l.startswith("| straight | 1 | 10 | 0.40 ["))
    # per route type: at 100 vehicles every seed completes straight and right routes only; at 30
    # seeds 0 and 1 complete every type, seed 2 straight and right ones (left: 2 of 3 seeds)
    lines = text.splitlines()
    assert "| latent_sac | 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] | 1.00 [1.00, 1.00] | 0.00 [0.00, 0.00] | " \
           "0.00 [0.00, 0.00] |" in lines
    assert any(l.startswith("| latent_sac | 1.00 [1.00, 1.00] | 0.67 [") for l in lines)
    again = results.main(["--csv", str(tmp_path / "a" / "results"), "--out", str(tmp_path / "b" / "results"),
                          "--reps", "200"])
    assert len(again) == 3                                                 # md and the two figures
    strip = lambda p: [l for l in p.read_text().splitlines() if not l.startswith("Drawn by")]
    assert strip(tmp_path / "a" / "results.md") == strip(tmp_path / "b" / "results.md")


def test_a_grid_adds_its_rows_to_earlier_csvs_and_replaces_the_same_evaluation(grid, tmp_path):
    results.main(["--grid", str(grid), "--out", str(tmp_path / "a" / "results"), "--reps", "50"])
    earlier = results.read_csv(tmp_path / "a" / "results.csv", results.COLUMNS)
    other = [dict(r, method="old_method") for r in earlier if r["method"] == "dqn"]
    stale = [dict(r, route_progress=-1.0) for r in earlier if r["method"] == "latent_sac"]
    results.write_csv(other + stale, results.COLUMNS, tmp_path / "b.csv")
    results.write_csv([], results.EPISODE_COLUMNS, tmp_path / "b_episodes.csv")
    results.main(["--csv", str(tmp_path / "b"), "--grid", str(grid), "--methods", "latent_sac",
                  "--out", str(tmp_path / "c" / "results"), "--reps", "50"])
    merged = results.read_csv(tmp_path / "c" / "results.csv", results.COLUMNS)
    latent = [r for r in merged if r["method"] == "latent_sac"]
    assert len(latent) == len(stale) and all(r["route_progress"] >= 0 for r in latent)   # replaced
    assert len([r for r in merged if r["method"] == "old_method"]) == len(other)           # kept
    assert {r["method"] for r in merged} == {"latent_sac", "old_method"}                   # dqn filtered
    with pytest.raises(SystemExit, match="and methods nothing"):
        results.main(["--grid", str(grid), "--methods", "nothing", "--out", str(tmp_path / "d" / "r")])
    results.main(["--grid", str(grid), "--splits", "validation", "--out", str(tmp_path / "e" / "results"),
                  "--reps", "50"])
    validation = results.read_csv(tmp_path / "e" / "results.csv", results.COLUMNS)
    assert validation and {r["split"] for r in validation} == {"validation"}               # test left out
    assert "## Test" not in (tmp_path / "e" / "results.md").read_text()
    with pytest.raises(SystemExit):
        results.main(["--grid", str(grid), "--splits", "train", "--out", str(tmp_path / "f" / "r")])


def test_mask_table_and_an_older_csv_without_the_class_columns(grid, tmp_path):
    rows, _ = results.collect(grid)
    table = results.mask_table(rows, "validation")
    cells = {l.split(" | ")[1]: l.strip("| ").split(" | ") for l in table[2:]}
    # latent_sac: e 0.05 in every seed; e on vehicles 0.1, 0.2, 0.3 -> 0.200; dqn (seed 0): 0.100
    assert cells["latent_sac"][:4] == ["30", "latent_sac", "3", "0.050"] and cells["latent_sac"][7] == "0.200"
    assert cells["dqn"][7] == "0.100" and cells["dqn"][4] == "–"          # no e on road in its summary
    assert results.mask_table(rows, "test") == []                          # no e on test in the grid
    old = [c for c in results.COLUMNS if c not in results.LATER_COLUMNS]
    results.write_csv([{c: r[c] for c in old} for r in rows], tuple(old), tmp_path / "old.csv")
    read = results.read_csv(tmp_path / "old.csv", results.COLUMNS)
    assert len(read) == len(rows) and all(math.isnan(r["mask_error_vehicle"]) for r in read)
    assert all(set(r) == set(results.COLUMNS) for r in read)


def test_signal_table_means_over_seeds_and_the_share_over_seeds_that_collided():
    def row(seed, steps, collisions, red, after):
        return {**dict.fromkeys(results.COLUMNS, math.nan), "method": "latent_sac", "seed": seed,
                "split": "test", "num_vehicles": 30, "env_steps": steps, "collision_rate": collisions,
                "red_light_rate": red, "collision_after_red_light": after}

    rows = [row(0, 4000, 0.2, 0.5, 0.5), row(1, 4000, 0.0, 0.1, math.nan),
            row(0, 2000, 0.9, 0.9, 0.9),                                   # not the latest: ignored
            {**row(2, 4000, 0.3, math.nan, math.nan)}]                     # predates the metric
    lines = results.signal_table(rows, "test")
    assert lines[2] == "| 30 | latent_sac | 2 | 0.100 | 0.300 | 0.500 | – | – | – | – | – |"
    assert results.signal_table(rows, "validation") == []


def test_learning_curves_over_common_steps(grid):
    rows, _ = results.collect(grid)
    curves = results.learning_curves(rows)
    np.testing.assert_array_equal(curves["latent_sac"]["steps"], [1000, 2000])
    np.testing.assert_allclose(curves["latent_sac"]["route_completion"], [[0.4, 0.4], [0.4, 1.0], [0.4, 1.0]])
    assert "straight" not in curves                                        # reference: test only


def test_bad_inputs_are_named(tmp_path):
    (tmp_path / "x.csv").write_text("method,seed\n")
    with pytest.raises(SystemExit, match="columns \\['method', 'seed'\\], expected"):
        results.read_csv(tmp_path / "x.csv", results.COLUMNS)
    (tmp_path / "ev").mkdir()
    (tmp_path / "ev" / "summary.json").write_text("{}")
    with pytest.raises(ValueError, match="no episode rows"):
        results.read_evaluation(tmp_path / "ev")
    with pytest.raises(SystemExit, match="does not exist"):
        results.main(["--grid", str(tmp_path / "none")])


def test_collisions_with_the_car_decoded_pool_over_seeds():
    def row(seed, collisions, decoded):
        return {**dict.fromkeys(results.COLUMNS, math.nan), "method": "latent_sac", "seed": seed, "split": "test",
                "num_vehicles": 30, "env_steps": 4000, "mask_error_e": 0.1, "collisions": collisions,
                "collision_vehicle_decoded": decoded}

    rows = [row(0, 4.0, 0.5), row(1, 2.0, 1.0), row(2, math.nan, math.nan)]    # seed 2: no collision
    assert results.decoded_before_impact(rows) == "4 / 6"
    assert results.decoded_before_impact(rows[2:]) == "–"
    assert results.mask_table(rows)[2].endswith("| 3 | 0.100 | – | – | – | – | – | – | – | – | 4 / 6 |")


def test_tables_at_one_budget(grid, tmp_path):
    results.main(["--grid", str(grid), "--out", str(tmp_path / "a" / "results"), "--reps", "50"])
    results.main(["--csv", str(tmp_path / "a" / "results"), "--steps", "1000", "--out", str(tmp_path / "b" / "r"),
                  "--reps", "50"])
    text = (tmp_path / "b" / "r.md").read_text()
    assert text.startswith("# Results at 1000 environment steps") and "from `results.csv`" in text
    # at 1000 steps every latent_sac seed completes 4 of 10 on validation (2000: 24 of 30); no test
    # evaluation was at 1000 steps, so the test tables hold the reference policy alone
    validation = text.split("## Validation, 30 vehicles")[1].split("##")[0]
    assert "| latent_sac | 3 | 10 | 0.40 [" in validation
    test = text.split("## Test, 30 vehicles")[1].split("##")[0]
    assert "| straight | 1 | 10 |" in test and "| latent_sac |" not in test
    with pytest.raises(SystemExit, match="no evaluations at 7 env steps"):
        results.main(["--csv", str(tmp_path / "a" / "results"), "--steps", "7", "--out", str(tmp_path / "c" / "r")])
