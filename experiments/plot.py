"""The paper's comparison figure and table from a (possibly unfinished) grid.

    python -m experiments.plot --grid runs/compare [--out runs/compare/comparison]
    python -m experiments.plot --grid runs/learning --learning [--include docs/history/learning_2026-12-18.csv]

Reads OUT/<method>/seed<k>/metrics.jsonl, draws average evaluation return against environment
steps (mean over seeds, shaded standard deviation, one line per method) as PNG and SVG, and writes
a markdown and a CSV table of the final return, collision rate, route completion and e per method.
Seeds that have evaluated fewer times than others are cut to the steps all of them reached.
"""

from __future__ import annotations

import csv
from pathlib import Path

import argparse
import sys

import numpy as np

TABLE_KEYS = {"return": "eval/return", "collision_rate": "eval/collision_rate",
              "route_completion_rate": "eval/route_completion_rate", "e": "eval/mask_error_e"}


def eval_curve(metrics: list[dict]) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Steps (S,) of a run's evaluations and each table metric at those steps (NaN if absent)."""
    by_step = {row["step"]: row for row in metrics if TABLE_KEYS["return"] in row}
    rows = [by_step[step] for step in sorted(by_step)]   # a resumed run may repeat steps: last wins
    steps = np.array([row["step"] for row in rows], dtype=np.int64)
    values = {name: np.array([_number(row.get(key)) for row in rows], dtype=np.float64)
              for name, key in TABLE_KEYS.items()}
    return steps, values


def _number(value) -> float:
    return float("nan") if value is None else float(value)


def collect(grid: Path) -> dict[str, dict]:
    """method -> {"steps": (S,), name: (seeds, S)} over the steps every seed has reached."""
    from jax_interp_drive.logger import read_metrics

    results = {}
    for method_dir in sorted(p for p in grid.iterdir() if p.is_dir()):
        curves = [eval_curve(read_metrics(run / "metrics.jsonl"))
                  for run in sorted(method_dir.glob("seed*")) if (run / "metrics.jsonl").exists()]
        curves = [c for c in curves if len(c[0])]
        if not curves:
            continue
        length = min(len(steps) for steps, _ in curves)
        steps = curves[0][0][:length]
        if any(not np.array_equal(s[:length], steps) for s, _ in curves):
            raise ValueError(f"{method_dir}: seeds evaluated at different steps")
        results[method_dir.name] = {"steps": steps, **{
            name: np.stack([values[name][:length] for _, values in curves])
            for name in TABLE_KEYS}}
    return results


def table_rows(results: dict[str, dict]) -> list[dict]:
    """One row per method: final-evaluation mean ± std over seeds of each table metric."""
    rows = []
    for method, r in results.items():
        row = {"method": method, "seeds": r["return"].shape[0], "steps": int(r["steps"][-1])}
        for name in TABLE_KEYS:
            final = r[name][:, -1]
            finite = final[np.isfinite(final)]
            row[name] = float(finite.mean()) if finite.size else float("nan")
            row[name + "_std"] = float(finite.std()) if finite.size else float("nan")
        rows.append(row)
    return rows


def write_tables(rows: list[dict], prefix: Path) -> list[Path]:
    """Writes PREFIX.csv and PREFIX.md."""
    fields = list(rows[0]) if rows else ["method"]
    csv_path, md_path = prefix.with_suffix(".csv"), prefix.with_suffix(".md")
    with open(csv_path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        writer.writerows(rows)
    lines = ["| method | seeds | steps | return | collision rate | route completion | e |",
             "|---|---|---|---|---|---|---|"]
    for row in rows:
        cells = [f"{row[n]:.3g} ± {row[n + '_std']:.2g}" if np.isfinite(row[n]) else "–"
                 for n in TABLE_KEYS]
        lines.append(f"| {row['method']} | {row['seeds']} | {row['steps']} | " + " | ".join(cells) + " |")
    md_path.write_text("\n".join(lines) + "\n")
    return [csv_path, md_path]


# The learning-curve CSV (--learning): one row per evaluation of every run.
LEARNING_COLUMNS = ("method", "seed", "env_steps", "wall_s", "route_progress", "route_completion",
                    "collision_rate", "return", "mask_error_e")
LEARNING_KEYS = {"route_progress": "eval/route_progress", "route_completion": "eval/route_completion_rate",
                 "collision_rate": "eval/collision_rate", "return": "eval/return",
                 "mask_error_e": "eval/mask_error_e"}
IOU_PREFIX = "mask_iou_"     # optional columns: per-class mask IoU (eval/mask_iou/<class>), one panel row


def _process_starts(run: Path) -> list[float]:
    """When each process of the run started, sorted: the creation times of its TensorBoard events
    files (every start and resume opens one, after its start-up). config.json is written before
    that by the newest process (a start or a resume), so its mtime replaces that process's stamp,
    which then counts its start-up too (restoring, compiling)."""
    stamps = sorted(float(events.name.split(".")[3]) for events in run.glob("events.out.tfevents.*")
                    if events.name.split(".")[3].isdigit())
    written = (run / "config.json").stat().st_mtime
    later = [i for i, stamp in enumerate(stamps) if stamp >= written]
    if later and (later[0] == 0 or written > stamps[later[0] - 1]):
        stamps[later[0]] = written
    return stamps or [written]


def _active_seconds(times: list[float], starts: list[float]) -> list[float]:
    """Seconds the run's processes had been running at each record time (sorted ``times``): the time
    from each process's start to its last record, summed over the earlier processes, plus the time
    since the current one started. The time between a stop and its resume does not count."""
    active, done, segment, last = [], 0.0, 0, None
    for t in times:
        while segment + 1 < len(starts) and t >= starts[segment + 1]:   # a later process wrote it
            done += max(0.0, last - starts[segment]) if last is not None else 0.0
            segment, last = segment + 1, None
        active.append(done + max(0.0, t - starts[segment]))
        last = t
    return active


def learning_rows(grid: Path) -> list[dict]:
    """Every evaluation of every run under GRID/<method>/seed<k>: its steps, wall seconds the run had
    been running (the random phase and evaluations count, the time between a stop and its resume
    does not: the run's own ``eval/run_seconds``, else estimated by :func:`_active_seconds` from
    the events files' stamps) and the LEARNING_KEYS metrics (NaN if absent)."""
    from jax_interp_drive.logger import read_metrics

    rows = []
    for run in sorted(grid.glob("*/seed*")):
        if not (run / "metrics.jsonl").exists():
            continue
        records = read_metrics(run / "metrics.jsonl")
        times = sorted(r["wall_time"] for r in records)
        active = dict(zip(times, _active_seconds(times, _process_starts(run))))
        by_step = {r["step"]: r for r in records if "eval/return" in r}
        for step in sorted(by_step):
            record = by_step[step]
            rows.append({"method": run.parent.name, "seed": int(run.name.removeprefix("seed")),
                         "env_steps": int(step),
                         "wall_s": record.get("eval/run_seconds", round(active[record["wall_time"]], 1)),
                         **{name: _number(record.get(key)) for name, key in LEARNING_KEYS.items()},
                         **{IOU_PREFIX + key.split("/")[-1]: _number(value) for key, value in record.items()
                            if key.startswith("eval/mask_iou/")}})
    return rows


def _iou_columns(rows: list[dict]) -> list[str]:
    return sorted({key for row in rows for key in row if key.startswith(IOU_PREFIX)})


def read_learning_csv(path: Path) -> list[dict]:
    """The rows of a CSV written by :func:`plot_learning`, typed as :func:`learning_rows` gives them."""
    if not path.is_file():
        sys.exit(f"--include {path}: no such file")
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        columns = tuple(reader.fieldnames or ())
        if columns[:len(LEARNING_COLUMNS)] != LEARNING_COLUMNS or not all(
                c.startswith(IOU_PREFIX) for c in columns[len(LEARNING_COLUMNS):]):
            sys.exit(f"--include {path}: columns {reader.fieldnames}, expected {list(LEARNING_COLUMNS)} "
                     f"and {IOU_PREFIX}<class> ones")
        return [{"method": r["method"], "seed": int(r["seed"]), "env_steps": int(r["env_steps"]),
                 **{name: _number(r[name] or None) for name in columns[3:]}} for r in reader]


def plot_learning(rows: list[dict], prefix: Path) -> list[Path]:
    """PREFIX.png/.svg: each LEARNING_KEYS metric (rows) against environment steps and wall
    minutes (columns), and where rows have them the per-class mask IoU (a last row: one line style
    per class); one line per run, one colour per method; and PREFIX.csv."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(prefix.with_suffix(".csv"), "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=LEARNING_COLUMNS + tuple(_iou_columns(rows)))
        writer.writeheader()
        writer.writerows(rows)
    methods = sorted({r["method"] for r in rows})
    # tab20's dark shades for the first 10 methods, its light ones after: no two share a colour
    colours = {m: plt.cm.tab20((2 * i) % 20 + (i // 10) % 2) for i, m in enumerate(methods)}
    iou = _iou_columns(rows)
    panels = len(LEARNING_KEYS) + bool(iou)
    fig, axes = plt.subplots(panels, 2, figsize=(11, 2.6 * panels), squeeze=False)
    for (method, seed) in sorted({(r["method"], r["seed"]) for r in rows}):
        run = [r for r in rows if r["method"] == method and r["seed"] == seed]
        for i, name in enumerate(LEARNING_KEYS):
            values = [r[name] for r in run]
            for j, (x, unit) in enumerate(((lambda r: r["env_steps"], "environment steps"),
                                           (lambda r: r["wall_s"] / 60, "wall minutes"))):
                axes[i, j].plot([x(r) for r in run], values, marker="o", ms=3, color=colours[method],
                                label=method if seed == min(r["seed"] for r in rows if r["method"] == method) else None)
                axes[i, j].set_xlabel(unit)
                axes[i, j].set_ylabel(name.replace("_", " "))
                axes[i, j].grid(alpha=0.3)
        for k, name in enumerate(iou):
            for j, x in enumerate((lambda r: r["env_steps"], lambda r: r["wall_s"] / 60)):
                axes[-1, j].plot([x(r) for r in run], [r.get(name, np.nan) for r in run], color=colours[method],
                                 linestyle=("-", "--", ":", "-.")[k % 4], marker="ox^sv+*d"[k % 8], ms=3)
    if iou:
        for j, unit in enumerate(("environment steps", "wall minutes")):
            axes[-1, j].set_xlabel(unit)
            axes[-1, j].set_ylabel("mask IoU per class")
            axes[-1, j].grid(alpha=0.3)
        styles = [plt.Line2D([], [], color="black", linestyle=("-", "--", ":", "-.")[k % 4],
                             marker="ox^sv+*d"[k % 8], ms=3) for k in range(len(iou))]
        axes[-1, 0].legend(styles, [name.removeprefix(IOU_PREFIX) for name in iou], fontsize=7, ncol=4)
    # One legend for the figure, above the panels: inside one it would hide that panel's curves.
    handles, labels = axes[0, 0].get_legend_handles_labels()
    columns = 4
    legend_rows = -(-len(labels) // columns)
    top = 1 - (0.45 + 0.17 * legend_rows) / fig.get_figheight()  # title + legend band, in inches
    fig.legend(handles, labels, loc="upper center", ncol=columns, fontsize=8, frameon=False,
               bbox_to_anchor=(0.5, 1 - 0.4 / fig.get_figheight()))
    fig.suptitle("evaluation after each 1000 steps (one line per seed)")
    fig.tight_layout(rect=(0, 0, 1, top))
    written = []
    for suffix in (".png", ".svg"):
        fig.savefig(prefix.with_suffix(suffix), dpi=90)
        written.append(prefix.with_suffix(suffix))
    plt.close(fig)
    return written + [prefix.with_suffix(".csv")]


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", default="runs/compare", help="grid directory of experiments.compare")
    parser.add_argument("--out", default=None, help="output prefix (default: GRID/comparison)")
    parser.add_argument("--learning", action="store_true",
                        help="learning curves of every run against steps and wall time, and their "
                             f"CSV ({', '.join(LEARNING_COLUMNS)})")
    parser.add_argument("--include", action="append", default=[], metavar="CSV",
                        help="with --learning: also draw the rows of an earlier learning CSV (repeatable)")
    args = parser.parse_args(argv)
    from jax_interp_drive import viz

    grid = Path(args.grid)
    if not grid.is_dir():
        sys.exit(f"grid directory {grid} does not exist")
    if args.learning:
        rows = [row for path in args.include for row in read_learning_csv(Path(path))] + learning_rows(grid)
        if not rows:
            sys.exit(f"no evaluations found under {grid}/<method>/seed*/metrics.jsonl")
        prefix = Path(args.out) if args.out else grid / "learning"
        prefix.parent.mkdir(parents=True, exist_ok=True)
        written = plot_learning(rows, prefix)
        print("\n".join(str(p) for p in written))
        return written
    results = collect(grid)
    if not results:
        sys.exit(f"no evaluations found under {grid}/<method>/seed*/metrics.jsonl")
    prefix = Path(args.out) if args.out else grid / "comparison"
    prefix.parent.mkdir(parents=True, exist_ok=True)
    curves = {m: (r["steps"], r["return"]) for m, r in results.items()}
    viz.plot_learning_curves(curves, prefix.with_suffix(".png"),
                             title="average evaluation return (mean ± std over seeds)")
    written = [prefix.with_suffix(".png"), prefix.with_suffix(".svg")]
    written += write_tables(table_rows(results), prefix)
    print("\n".join(str(p) for p in written))
    return written


if __name__ == "__main__":
    main()
