"""The results of a grid: run directories -> results CSVs -> the results tables and figures.

    python -m experiments.results --grid runs/grid --out docs/results   # collect, write, draw
    python -m experiments.results --csv docs/results --out docs/results  # re-draw from the CSVs
    python -m experiments.results --csv docs/results --steps 4000 --out docs/results_4000  # at one budget
    python -m experiments.results --csv docs/results --grid runs/more --methods a,b --out docs/results
        # the CSVs' rows with a grid's (of these methods) added; a grid row replaces the CSV's row
        # of the same evaluation (method, seed, split, num_vehicles, env_steps)

Reads every evaluation of a grid of ``experiments.compare``: GRID/<method>/seed<k>/eval/<step>/
(training's evaluations on its ``eval.split``, validation) and GRID/<method>/seed<k>/final/<split>_<N>v/
(``experiments.evaluate --split test --num_vehicles N``), each a ``summary.json`` with the episode
rows (in it as ``rows`` or beside it as ``episodes.json``); a run without ``final_eval.json`` (not
finished) is left out unless ``--unfinished``. The reference policies are the methods under
GRID/reference/ with seed 0. Writes

  PREFIX.csv           one row per (method, seed, split, num_vehicles, env_steps) evaluation (COLUMNS)
  PREFIX_episodes.csv  one row per episode of those evaluations (EPISODE_COLUMNS)
  PREFIX.md            per split (test, then validation) and density: method x completion /
                       collisions / route progress (mean with a 95 % stratified bootstrap CI over
                       seeds and scenarios; progress also as IQM), completion per route type;
                       then e, e per class and the vehicle IoU of the methods with a decoded mask;
                       a test evaluation of a retired draw (its scenarios outside today's
                       ``scenarios.RANGES["test"]``) stays in the CSVs and out of these tables
  PREFIX_curves.png    validation learning curves, mean over seeds with its 95 % CI band
  PREFIX_profile.png   performance profiles of route progress on test, one panel per density
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np

from jax_interp_drive import mask_metrics, stats
from jax_interp_drive.config import finished
from jax_interp_drive.envs.scenarios import RANGES, ROUTE_TYPES
from jax_interp_drive.envs.urban import COLLISION_KINDS
COLUMNS = ("method", "seed", "split", "num_vehicles", "env_steps", "wall_s", "episodes", "route_progress",
           "route_completion", "collision_rate", "mask_error_e", "mask_iou_vehicle",
           *(f"completion_{kind}" for kind in ROUTE_TYPES))
# Columns added later, which older CSVs lack (their rows read as empty): the mask per class
# (mask_metrics.py: IoU of the vehicles within 10 m ahead, e over each class's pixels), and the
# traffic signals (episodes that crossed a red stop line; the share of collisions right after one);
# the collisions counted and the share whose colliding car the decoded mask showed before impact.
LATER_COLUMNS = ("mask_iou_vehicle_ahead", *(f"mask_error_{name}" for name in mask_metrics.CLASSES),
                 "red_light_rate", "collision_after_red_light", *(f"collision_{kind}" for kind in COLLISION_KINDS),
                 "collisions", "collision_vehicle_decoded")
COLUMNS = COLUMNS + LATER_COLUMNS
EPISODE_COLUMNS = ("method", "seed", "split", "num_vehicles", "env_steps", "scenario", "route_type",
                   "route_completed", "collision", "route_progress", "mask_error_e")
# results.csv column -> evaluation.summarize key
SUMMARY_KEYS = {"route_progress": "route_progress", "route_completion": "route_completion_rate",
                "collision_rate": "collision_rate", "mask_error_e": "mask_error_e",
                "mask_iou_vehicle": "mask_iou/vehicle", "mask_iou_vehicle_ahead": "mask_iou/vehicle_ahead",
                **{f"mask_error_{name}": f"mask_error/{name}" for name in mask_metrics.CLASSES},
                **{f"completion_{kind}": f"completion/{kind}" for kind in ROUTE_TYPES},
                "red_light_rate": "red_light_rate", "collision_after_red_light": "collision_after_red_light_share",
                **{f"collision_{kind}": f"collision_kind/{kind}" for kind in COLLISION_KINDS},
                "collisions": "collisions", "collision_vehicle_decoded": "collision_vehicle_decoded_rate"}
REFERENCE = "reference"     # GRID/reference/<policy>/seed0/...: the reference policies
CURVE_METRICS = ("route_progress", "route_completion", "collision_rate")


def _number(value) -> float:
    return math.nan if value is None or value == "" else float(value)


def read_evaluation(directory: Path) -> tuple[dict, list[dict]]:
    """(summary, episode rows) of one evaluation directory; ValueError naming what is missing."""
    path = directory / "summary.json"
    if not path.is_file():
        raise ValueError(f"{directory}: no summary.json")
    summary = json.loads(path.read_text())
    rows = summary.get("rows")
    if rows is None and (directory / "episodes.json").is_file():
        rows = json.loads((directory / "episodes.json").read_text())
    if rows is None:
        raise ValueError(f"{directory}: no episode rows (summary.json 'rows' or episodes.json)")
    return summary, rows


def evaluation_rows(meta: dict, summary: dict, episodes: list[dict]) -> tuple[dict, list[dict]]:
    """The results.csv row and the episode rows of one evaluation; ``meta`` holds method, seed,
    split, num_vehicles, env_steps and wall_s."""
    row = {**{name: meta[name] for name in COLUMNS[:6]}, "episodes": len(episodes),
           **{column: _number(summary.get(key)) for column, key in SUMMARY_KEYS.items()}}
    rows = [{**{name: meta[name] for name in EPISODE_COLUMNS[:5]}, "scenario": int(ep["seed"]),
             "route_type": ep["route_type"], "route_completed": bool(ep["route_completed"]),
             "collision": bool(ep["collision"]), "route_progress": float(ep["route_progress"]),
             "mask_error_e": _number(ep.get("mask_error_e"))} for ep in episodes]
    return row, rows


def collect(grid: Path, unfinished: bool = False) -> tuple[list[dict], list[dict]]:
    """Every evaluation under GRID (see the module docstring): (results rows, episode rows). A
    trained run without ``final_eval.json`` has not finished: left out (and named on stderr)
    unless ``unfinished``, as its latest evaluation is of fewer env steps than its config's."""
    from experiments import plot

    # (method, seed, env steps) -> wall seconds the run had been running at that evaluation
    walls = {(r["method"], r["seed"], r["env_steps"]): r["wall_s"] for r in plot.learning_rows(grid)}
    rows, episodes, left_out = [], [], []
    runs = [p for p in grid.glob("*/seed*") if p.parent.name != REFERENCE] + list(grid.glob(f"{REFERENCE}/*/seed*"))
    for run in sorted(p for p in runs if p.is_dir() and p.name.removeprefix("seed").isdigit()):
        reference = run.parent.parent.name == REFERENCE
        if not (reference or unfinished or finished(run)):
            left_out.append(str(run.relative_to(grid)))
            continue
        seed = int(run.name.removeprefix("seed"))
        config = {} if reference else json.loads((run / "config.json").read_text())
        found = []
        for directory in sorted((run / "eval").glob("[0-9]*")):
            if (directory / "summary.json").is_file():
                found.append((directory, {"split": config["eval"].get("split", "validation"),
                                          "num_vehicles": config["env"]["num_vehicles"],
                                          "env_steps": int(directory.name)}))
        for directory in sorted((run / "final").glob("*_*v")):
            split, vehicles = directory.name.rsplit("_", 1)
            found.append((directory, {"split": split, "num_vehicles": int(vehicles.removesuffix("v"))}))
        for directory, meta in found:
            summary, episode_rows = read_evaluation(directory)
            steps = meta.get("env_steps", int(summary.get("step", 0)))
            meta = {"method": run.parent.name, "seed": seed, **meta, "env_steps": steps,
                    "wall_s": walls.get((run.parent.name, seed, steps), math.nan)}
            row, of_episodes = evaluation_rows(meta, summary, episode_rows)
            rows.append(row)
            episodes.extend(of_episodes)
    if left_out:
        print(f"left out {len(left_out)} unfinished runs (no final_eval.json; --unfinished includes them): "
              + ", ".join(left_out), file=sys.stderr)
    return rows, episodes


def _evaluation_key(row: dict) -> tuple:
    """The evaluation a results or episode row belongs to."""
    return tuple(row[k] for k in ("method", "seed", "split", "num_vehicles", "env_steps"))


def retired_evaluations(episodes: list[dict]) -> set[tuple]:
    """The keys of the test evaluations that drove a scenario outside ``RANGES["test"]``: those of
    a retired test draw, read before a setting was chosen."""
    start, stop = RANGES["test"]
    return {_evaluation_key(ep) for ep in episodes if ep["split"] == "test" and not start <= ep["scenario"] < stop}


def write_csv(rows: list[dict], columns: tuple[str, ...], path: Path) -> None:
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows({k: ("" if isinstance(v, float) and math.isnan(v) else v) for k, v in row.items()}
                         for row in rows)


def read_csv(path: Path, columns: tuple[str, ...]) -> list[dict]:
    """Rows of a CSV written by :func:`write_csv`, typed, every one of ``columns`` present (the
    ``LATER_COLUMNS`` an older CSV lacks as NaN); SystemExit naming a wrong header."""
    if not path.is_file():
        sys.exit(f"{path}: no such file")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        fields = tuple(reader.fieldnames or ())
        absent = [c for c in columns if c not in fields]
        if set(fields) - set(columns) or set(absent) - set(LATER_COLUMNS):
            sys.exit(f"{path}: columns {reader.fieldnames}, expected {list(columns)}")
        text = {"method", "split", "route_type"}
        flags = {"route_completed", "collision"}
        ints = {"seed", "num_vehicles", "env_steps", "episodes", "scenario"}
        return [{**{k: v if k in text else v == "True" if k in flags else int(v) if k in ints else _number(v)
                    for k, v in row.items()}, **dict.fromkeys(absent, math.nan)} for row in reader]


def score_matrix(episodes: list[dict], metric: str) -> np.ndarray:
    """(seeds, scenarios) of ``metric`` over the scenarios every seed drove (episode rows of one
    method and evaluation setting); ValueError if the seeds share no scenario."""
    by_seed: dict[int, dict[int, float]] = defaultdict(dict)
    for ep in episodes:
        by_seed[ep["seed"]][ep["scenario"]] = float(ep[metric])
    shared = sorted(set.intersection(*(set(s) for s in by_seed.values())))
    if not shared:
        raise ValueError(f"the seeds {sorted(by_seed)} share no scenario")
    return np.array([[by_seed[seed][s] for s in shared] for seed in sorted(by_seed)])


def final_episodes(episodes: list[dict], split: str = "test") -> dict[int, dict[str, list[dict]]]:
    """num_vehicles -> method -> the episode rows of its seeds' latest ``split`` evaluation."""
    latest: dict[tuple, int] = {}
    for ep in episodes:
        if ep["split"] == split:
            key = (ep["num_vehicles"], ep["method"], ep["seed"])
            latest[key] = max(latest.get(key, -1), ep["env_steps"])
    result: dict[int, dict[str, list[dict]]] = defaultdict(lambda: defaultdict(list))
    for ep in episodes:
        if ep["split"] == split and latest[(ep["num_vehicles"], ep["method"], ep["seed"])] == ep["env_steps"]:
            result[ep["num_vehicles"]][ep["method"]].append(ep)
    return result


def _ci(interval: stats.Interval, digits: int = 2) -> str:
    return f"{float(interval.point):.{digits}f} [{float(interval.low):.{digits}f}, {float(interval.high):.{digits}f}]"


def density_tables(methods: dict[str, list[dict]], reps: int = 2000) -> list[str]:
    """Markdown lines: the method table and the route-type completion table of one density."""
    lines = ["| method | seeds | scenarios | completion | collisions | route progress | progress IQM | e |",
             "|---|---|---|---|---|---|---|---|"]
    types = ["| method | " + " | ".join(ROUTE_TYPES) + " |", "|---|" + "---|" * len(ROUTE_TYPES)]
    for method, episodes in sorted(methods.items()):
        matrices = {m: score_matrix(episodes, m) for m in ("route_completed", "collision", "route_progress")}
        mean = {m: stats.intervals({m: x}, reps=reps)[m] for m, x in matrices.items()}
        iqm = stats.intervals({"p": matrices["route_progress"]}, "iqm", reps=reps)["p"]
        errors = [ep["mask_error_e"] for ep in episodes if not math.isnan(ep["mask_error_e"])]
        e = f"{np.mean(errors):.3f}" if errors else "–"
        seeds, scenarios = matrices["route_progress"].shape
        lines.append(f"| {method} | {seeds} | {scenarios} | {_ci(mean['route_completed'])} | "
                     f"{_ci(mean['collision'])} | {_ci(mean['route_progress'])} | {_ci(iqm)} | {e} |")
        cells = []
        for kind in ROUTE_TYPES:
            of_kind = [ep for ep in episodes if ep["route_type"] == kind]
            cells.append(_ci(stats.intervals({kind: score_matrix(of_kind, "route_completed")}, reps=reps)[kind])
                         if of_kind else "–")
        types.append(f"| {method} | " + " | ".join(cells) + " |")
    return lines + ["", "Completion per route type (mean [95 % CI]):", ""] + types


def latest_rows(rows: list[dict], split: str, present: str) -> dict[tuple, list[dict]]:
    """(vehicles, method) -> each seed's latest ``split`` evaluation with a value in column ``present``."""
    latest: dict[tuple, dict] = {}
    for row in rows:
        key = (row["num_vehicles"], row["method"], row["seed"])
        if row["split"] == split and not math.isnan(row[present]) and (
                key not in latest or row["env_steps"] > latest[key]["env_steps"]):
            latest[key] = row
    groups: dict[tuple, list[dict]] = defaultdict(list)
    for (vehicles, method, _), row in sorted(latest.items()):
        groups[(vehicles, method)].append(row)
    return groups


def decoded_before_impact(of_seeds: list[dict]) -> str:
    """"decoded / collisions" over the seeds' evaluations that count both; "–" if none does."""
    counted = [r for r in of_seeds if not (math.isnan(r["collisions"]) or math.isnan(r["collision_vehicle_decoded"]))]
    if not counted:
        return "–"
    decoded = sum(round(r["collision_vehicle_decoded"] * r["collisions"]) for r in counted)
    return f"{decoded} / {sum(round(r['collisions']) for r in counted)}"


def latest_means(rows: list[dict], split: str, columns: tuple[str, ...], present: str,
                 partial: tuple[str, ...] = ()) -> list[tuple]:
    """(vehicles, method, seeds, cells) per density and method: each seed's latest ``split``
    evaluation with a value in column ``present``, and the mean over those seeds of each column
    ("–" where a seed lacks it; for the ``partial`` columns, over the seeds that have it)."""
    table = []
    for (vehicles, method), of_seeds in latest_rows(rows, split, present).items():
        cells = []
        for column in columns:
            values = [r[column] for r in of_seeds if not math.isnan(r[column])]
            enough = len(values) == len(of_seeds) or (column in partial and values)
            cells.append(f"{np.mean(values):.3f}" if enough else "–")
        table.append((vehicles, method, len(of_seeds), cells))
    return table


def mask_table(rows: list[dict], split: str = "test") -> list[str]:
    """Markdown lines: per density and method with a decoded mask, its seeds' latest ``split``
    evaluation, mean over seeds of e, e per class and the vehicle IoU (all and within 10 m ahead),
    and over all their collisions, how many had the colliding car decoded in the last frames."""
    classes = ("road", "marking", "route", "vehicle", "ego", "stop_line")
    columns = ("mask_error_e", *(f"mask_error_{name}" for name in classes), "mask_iou_vehicle",
               "mask_iou_vehicle_ahead")
    table = latest_means(rows, split, columns, present="mask_error_e")
    groups = latest_rows(rows, split, present="mask_error_e")
    lines = ["| vehicles | method | seeds | e | " + " | ".join(f"e {name}" for name in classes)
             + " | vehicle IoU | IoU 10 m ahead | car decoded before impact |", "|---" * (len(columns) + 4) + "|"]
    lines += [f"| {vehicles} | {method} | {seeds} | " + " | ".join(cells)
              + f" | {decoded_before_impact(groups[(vehicles, method)])} |"
              for vehicles, method, seeds, cells in table]
    return lines if table else []


def signal_table(rows: list[dict], split: str = "test") -> list[str]:
    """Markdown lines: per density and method, its seeds' latest ``split`` evaluation, mean over
    seeds of the collision rate, the share of episodes that crossed a red stop line, the share
    of collisions within ``evaluation.RED_LIGHT_WINDOW_S`` after such a crossing and the share of
    each collision kind (``envs.urban.COLLISION_KINDS``; these over the seeds that collided)."""
    columns = ("collision_rate", "red_light_rate", "collision_after_red_light",
               *(f"collision_{kind}" for kind in COLLISION_KINDS))
    table = latest_means(rows, split, columns, present="red_light_rate", partial=columns[2:])
    lines = ["| vehicles | method | seeds | collisions | ran a red light | collisions after a red light | "
             + " | ".join(kind.replace("_", " ") for kind in COLLISION_KINDS) + " |",
             "|---" * (len(columns) + 3) + "|"]
    lines += [f"| {vehicles} | {method} | {seeds} | " + " | ".join(cells) + " |"
              for vehicles, method, seeds, cells in table]
    return lines if table else []


def learning_curves(rows: list[dict], split: str = "validation") -> dict[str, dict]:
    """method -> {"steps": (S,), metric: (seeds, S)} of its ``split`` evaluations at the density
    it trained at, over the steps every seed reached."""
    by_method: dict[str, dict[int, dict[int, dict]]] = defaultdict(lambda: defaultdict(dict))
    for row in rows:
        if row["split"] == split:
            by_method[row["method"]][row["seed"]][row["env_steps"]] = row
    curves = {}
    for method, seeds in sorted(by_method.items()):
        steps = sorted(set.intersection(*(set(s) for s in seeds.values())))
        if steps:
            curves[method] = {"steps": np.array(steps), **{
                m: np.array([[seeds[s][t][m] for t in steps] for s in sorted(seeds)]) for m in CURVE_METRICS}}
    return curves


def plot_curves(curves: dict[str, dict], path: Path, reps: int = 2000) -> None:
    """Each CURVE_METRICS panel: mean over seeds against env steps with its 95 % bootstrap CI band."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(CURVE_METRICS), figsize=(4.2 * len(CURVE_METRICS), 3.4), squeeze=False)
    for i, metric in enumerate(CURVE_METRICS):
        ax = axes[0, i]
        for method, curve in curves.items():
            values = curve[metric][:, None, :]                           # (seeds, 1 task, S)
            band = stats.intervals({method: values}, over_tasks=False, reps=reps)[method]
            (line,) = ax.plot(curve["steps"], band.point, marker="o", ms=3,
                              label=f"{method} (n={values.shape[0]})")
            ax.fill_between(curve["steps"], band.low, band.high, color=line.get_color(), alpha=0.2, linewidth=0)
        ax.set_xlabel("environment steps")
        ax.set_ylabel(metric.replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("validation: mean over seeds, 95 % bootstrap CI")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def plot_profiles(test: dict[int, dict[str, list[dict]]], path: Path, reps: int = 2000) -> None:
    """Performance profiles of test route progress (fraction of episodes above τ), per density."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    taus = np.linspace(0.0, 1.0, 41)
    densities = sorted(test)
    fig, axes = plt.subplots(1, len(densities), figsize=(5.5 * len(densities), 4.0), squeeze=False)
    for ax, vehicles in zip(axes[0], densities):
        scores = {m: score_matrix(eps, "route_progress") for m, eps in sorted(test[vehicles].items())}
        stats.plot_performance_profile(stats.performance_profile(scores, taus, reps=reps), taus, ax,
                                       xlabel="route progress τ")
        ax.set_title(f"test, {vehicles} vehicles")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def write_markdown(rows: list[dict], episodes: list[dict], prefix: Path, command: str, reps: int = 2000,
                   source: Path | None = None, steps: int | None = None) -> Path:
    """PREFIX.md and its figures from the rows of the CSVs at ``source`` (default: ``prefix``);
    ``steps``: the rows are those of one budget (the title says so)."""
    source = prefix if source is None else source
    retired = retired_evaluations(episodes)
    rows = [r for r in rows if _evaluation_key(r) not in retired]
    episodes = [e for e in episodes if _evaluation_key(e) not in retired]
    test, validation = final_episodes(episodes), final_episodes(episodes, "validation")
    start, stop = RANGES["test"]
    title = "# Results" if steps is None else f"# Results at {steps} environment steps"
    lines = [title, "", f"Drawn by `{command}` from `{source.name}.csv` (one row per evaluation) and "
             f"`{source.name}_episodes.csv` (one row per episode). Intervals: 95 % stratified bootstrap "
             "over seeds and scenarios (`jax_interp_drive/stats.py`, rliable); IQM: the interquartile "
             "mean of route progress over all episodes. Each method's latest test evaluation, and its "
             "latest validation evaluation (the last one during training: what tuning reads). Test: "
             f"the scenarios of today's test draw (episode seeds {start:_} to {stop:_})"
             + (f"; {len(retired)} test evaluations of retired draws stay in the CSVs and out of these tables."
                if retired else "."), ""]
    for vehicles in sorted(test):
        lines += [f"## Test, {vehicles} vehicles", ""] + density_tables(test[vehicles], reps) + [""]
    for vehicles in sorted(validation):
        lines += [f"## Validation, {vehicles} vehicles", ""] + density_tables(validation[vehicles], reps) + [""]
    for split in ("test", "validation"):
        table = mask_table(rows, split)
        if table:
            lines += [f"## The decoded mask per class ({split})", "",
                      "Mean over seeds of each seed's latest evaluation: e (the paper's figure, 0.032 in its "
                      "CARLA town) over every pixel and over the pixels of each class in the true mask, and "
                      "the vehicle IoU over the frames showing a vehicle (all, and within 10 m ahead); the "
                      "collisions whose colliding car the decoded mask showed in one of the last 4 frames, "
                      "over all seeds' collisions. "
                      "'–': a seed's evaluation predates the metric.", ""] + table + [""]
        table = signal_table(rows, split)
        if table:
            lines += [f"## Traffic signals and collisions ({split})", "",
                      "Mean over seeds of each seed's latest evaluation: the episodes whose ego crossed a red "
                      "stop line into a junction, the collisions that came within 4 s of such a crossing, "
                      "and the collisions by kind (the other vehicle ahead in the same direction: rear end; "
                      "behind; crossing at 45–135°; head on), each as a share of all collisions (mean over "
                      "the seeds that collided).", ""] + table + [""]
    curves = learning_curves(rows)
    if curves:
        plot_curves(curves, prefix.with_name(prefix.name + "_curves.png"), reps)
        lines += ["## Learning curves (validation)", "", f"![learning curves]({prefix.name}_curves.png)", ""]
    if test:
        plot_profiles(test, prefix.with_name(prefix.name + "_profile.png"), reps)
        lines += ["## Performance profile (test)", "", f"![performance profile]({prefix.name}_profile.png)", ""]
    path = prefix.with_suffix(".md")
    path.write_text("\n".join(lines))
    return path


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", help="grid directory of experiments.compare (collects and writes the CSVs)")
    parser.add_argument("--csv", help="prefix of earlier CSVs (PREFIX.csv, PREFIX_episodes.csv) to re-draw "
                                      "from, or, with --grid, to add the grid's rows to")
    parser.add_argument("--methods", default=None, help="with --grid: only these of its methods (comma list)")
    parser.add_argument("--splits", default="validation,test",
                        help="with --grid: only its evaluations of these splits (comma list)")
    parser.add_argument("--out", default="docs/results", help="output prefix")
    parser.add_argument("--reps", type=int, default=2000, help="bootstrap resamples per interval")
    parser.add_argument("--steps", type=int, default=None,
                        help="tables of the evaluations at this many env steps (and the reference policies) "
                             "instead of each seed's latest: the methods at one budget")
    parser.add_argument("--unfinished", action="store_true",
                        help="with --grid: include the runs that have not finished (no final_eval.json)")
    args = parser.parse_args(argv)
    if not (args.grid or args.csv):
        parser.error("give --grid, --csv or both")
    if args.methods is not None and not args.grid:
        parser.error("--methods selects methods of --grid")
    prefix = Path(args.out)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    rows, episodes = [], []
    if args.csv:
        source_prefix = Path(args.csv)
        rows = read_csv(source_prefix.with_suffix(".csv"), COLUMNS)
        episodes = read_csv(source_prefix.with_name(source_prefix.name + "_episodes.csv"), EPISODE_COLUMNS)
    if args.grid:
        if not Path(args.grid).is_dir():
            sys.exit(f"grid directory {args.grid} does not exist")
        grid_rows, grid_episodes = collect(Path(args.grid), args.unfinished)
        splits = set(args.splits.split(","))
        if splits - {"validation", "test"}:
            parser.error(f"--splits must name validation and/or test, got {args.splits!r}")
        wanted = set(args.methods.split(",")) if args.methods is not None else {r["method"] for r in grid_rows}
        grid_rows = [r for r in grid_rows if r["method"] in wanted and r["split"] in splits]
        grid_episodes = [e for e in grid_episodes if e["method"] in wanted and e["split"] in splits]
        if not grid_rows:
            sys.exit(f"no evaluations found under {args.grid}/<method>/seed*/ of splits {args.splits}"
                     + ("" if args.methods is None else f" and methods {args.methods}"))
        replaced = {_evaluation_key(r) for r in grid_rows}
        rows = [r for r in rows if _evaluation_key(r) not in replaced] + grid_rows
        episodes = [e for e in episodes if _evaluation_key(e) not in replaced] + grid_episodes
        write_csv(rows, COLUMNS, prefix.with_suffix(".csv"))
        write_csv(episodes, EPISODE_COLUMNS, prefix.with_name(prefix.name + "_episodes.csv"))
    command = "python -m experiments.results " + " ".join(argv if argv is not None else sys.argv[1:])
    if args.steps is not None:
        budget = {args.steps, 0}                                       # 0: the reference policies
        if not any(r["env_steps"] == args.steps for r in rows):
            sys.exit(f"no evaluations at {args.steps} env steps")
        rows = [r for r in rows if r["env_steps"] in budget]
        episodes = [e for e in episodes if e["env_steps"] in budget]
    source = prefix if args.grid else Path(args.csv)
    written = [write_markdown(rows, episodes, prefix, command, args.reps, source, args.steps)]
    written += sorted(p for p in prefix.parent.glob(prefix.name + "*") if p not in written)
    print("\n".join(str(p) for p in written))
    return written


if __name__ == "__main__":
    main()
