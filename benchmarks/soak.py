"""Soak test: a training run interrupted at random by SIGTERM, SIGINT and kill -9, resumed each time,
must end with the same parameters and metric lines as an uninterrupted run of the same seed.

    python benchmarks/soak.py --out runs/soak --minutes 120 --config urban_cpu.py
    python benchmarks/soak.py --out /tmp/soak --minutes 10 --interval-s 60 --config urban_cpu.py \
        --set train.total_steps=300 --set env.num_vehicles=8 ...

For `--minutes` from the soak run's start (or until `--until HH:MM`), a random signal (SIGTERM,
SIGINT or SIGKILL) is sent every `--interval-s` seconds on average (uniform in [0.5, 1.5] x
interval), and the run is resumed with `python -m experiments.run --resume DIR` after each exit;
after that window the run is left to finish. Choose `train.total_steps` so that the run outlasts the window. The uninterrupted
reference run (same config, `--out`/reference) runs first, unless `--reference DIR` names one.

Prints each interruption (signal, exit code, checkpoint step), then the comparison: every
parameter leaf bit-equal, and the metric lines (without wall times and steps/s) equal, with any
duplicated or missing line listed. Exits 1 if they differ; `--json PATH` writes the report.
"""

from __future__ import annotations

import argparse
import collections
import datetime
import json
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SIGNALS = (signal.SIGTERM, signal.SIGINT, signal.SIGKILL)


def _command(args, run_dir: Path, resume: bool) -> list[str]:
    if resume:
        return [sys.executable, "-m", "experiments.run", "--resume", str(run_dir)]
    return [sys.executable, "-m", "experiments.run", "--config", args.config, "--run_dir", str(run_dir),
            *(f"--config.{item}" for item in args.set)]


def _start(command: list[str], log) -> subprocess.Popen:
    # SIGINT as in a terminal even when the soak itself runs in the background (SIG_IGN inherited).
    return subprocess.Popen(command, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))


def _latest_checkpoint(run_dir: Path) -> int | None:
    directory = run_dir / "checkpoints"
    steps = [int(p.name) for p in directory.iterdir() if p.name.isdigit()] if directory.is_dir() else []
    return max(steps, default=None)


def soak(args, run_dir: Path) -> list[dict]:
    """Runs the interrupted run to its end; returns one record per process started."""
    rng = random.Random(args.seed)
    events, resume = [], False
    end = time.monotonic() + 60 * args.minutes
    if args.until:                       # a wall-clock end instead, however long the reference took
        hour, minute = map(int, args.until.split(":"))
        until = datetime.datetime.now().replace(hour=hour, minute=minute, second=0, microsecond=0)
        end = time.monotonic() + (until - datetime.datetime.now()).total_seconds()
    log = (run_dir.parent / f"{run_dir.name}.log").open("a")
    while True:
        started = time.monotonic()
        process = _start(_command(args, run_dir, resume), log)
        sent = None
        while sent is None and time.monotonic() < end:
            try:
                process.wait(timeout=rng.uniform(0.5, 1.5) * args.interval_s)
                break                                           # it finished before the signal
            except subprocess.TimeoutExpired:
                sent = rng.choice(SIGNALS)
                process.send_signal(sent)
        process.wait()
        event = {"signal": signal.Signals(sent).name if sent else None, "exit_code": process.returncode,
                 "seconds": round(time.monotonic() - started, 1), "checkpoint": _latest_checkpoint(run_dir)}
        events.append(event)
        print(f"process {len(events)}: {event}", flush=True)
        if process.returncode == 0:
            return events
        if sent is None:
            raise RuntimeError(f"the run failed without a signal (exit {process.returncode}); see "
                               f"{log.name}")
        resume = True


def _final_state(run_dir: Path):
    from jax_interp_drive import training

    trainer = training.Trainer(training.load_config(run_dir), run_dir=run_dir, resume=True)
    state, step = trainer.state, trainer.step
    trainer.close()
    return state, step


def compare(reference: Path, run_dir: Path) -> dict:
    import jax
    import numpy as np

    from jax_interp_drive.logger import is_volatile, read_metrics

    (ref_state, ref_step), (state, step) = _final_state(reference), _final_state(run_dir)
    ref_leaves = jax.tree_util.tree_flatten_with_path(ref_state)[0]
    leaves = jax.tree.leaves(state)
    differing = [jax.tree_util.keystr(path) for (path, a), b in zip(ref_leaves, leaves, strict=True)
                 if not np.array_equal(np.asarray(a), np.asarray(b))]

    def lines(directory):
        return [json.dumps({k: v for k, v in r.items() if not is_volatile(k)}, sort_keys=True)
                for r in read_metrics(directory)]

    ref_lines, soak_lines = collections.Counter(lines(reference)), collections.Counter(lines(run_dir))
    return {"steps": [ref_step, step], "parameter_leaves": len(leaves), "differing_leaves": differing,
            "metric_lines": [sum(ref_lines.values()), sum(soak_lines.values())],
            "duplicated_lines": sorted((soak_lines - ref_lines).elements()),
            "missing_lines": sorted((ref_lines - soak_lines).elements())}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--out", required=True, help="directory for the runs and their logs")
    parser.add_argument("--minutes", type=float, default=0.0, help="how long signals are sent")
    parser.add_argument("--until", help="HH:MM (local time): send signals until then instead")
    parser.add_argument("--interval-s", type=float, default=180.0, help="mean seconds between signals")
    parser.add_argument("--config", default="urban_cpu.py")
    parser.add_argument("--set", action="append", default=[], help="FIELD=VALUE config override")
    parser.add_argument("--seed", type=int, default=0, help="seed of the signal schedule")
    parser.add_argument("--reference", type=Path, help="an uninterrupted run to compare with")
    parser.add_argument("--json", type=Path, help="write the report here")
    args = parser.parse_args(argv)
    out = Path(args.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    started = time.time()
    reference = args.reference
    if reference is None:
        reference = out / "reference"
        with (out / "reference.log").open("w") as log:
            if _start(_command(args, reference, False), log).wait() != 0:
                raise RuntimeError(f"the reference run failed; see {out / 'reference.log'}")
        print(f"reference run: {time.time() - started:.0f} s", flush=True)
    events = soak(args, out / "soak")
    report = {"command": sys.argv, "events": events, **compare(reference, out / "soak"),
              "wall_s": round(time.time() - started)}
    same = not (report["differing_leaves"] or report["duplicated_lines"] or report["missing_lines"])
    report["same_as_uninterrupted"] = same
    print(json.dumps({k: v for k, v in report.items() if k != "events"}, indent=2))
    signals = collections.Counter(e["signal"] for e in events if e["signal"])
    print(f"{len(events) - 1} interruptions ({dict(signals)}): "
          + ("same parameters and metric lines as the uninterrupted run" if same else "DIFFERENT"))
    if args.json:
        args.json.write_text(json.dumps(report, indent=2))
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
