"""The paper's comparison figure and table from a (possibly unfinished) grid.

    python -m experiments.plot --grid runs/compare [--out docs/compare]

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


def main(argv: list[str] | None = None) -> list[Path]:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--grid", default="runs/compare", help="grid directory of experiments.compare")
    parser.add_argument("--out", default=None, help="output prefix (default: GRID/comparison)")
    args = parser.parse_args(argv)
    from jax_interp_drive import viz

    grid = Path(args.grid)
    if not grid.is_dir():
        sys.exit(f"grid directory {grid} does not exist")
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
