"""Seconds per latent-SAC train step of one experiment config at several commits, timed round-robin.

Each commit (a git revision, or ``.`` for the working tree as it is) is extracted with ``git
archive`` and runs in its own worker process, which imports that commit's package, builds the
config's ``latent_sac`` group (``--set FIELD=VALUE`` overrides it in every commit alike,
``--commit REV:FIELD=VALUE;...`` in that one only), a
random batch from that commit's own ``benchmarks/train_step.random_batch``, compiles the train
step and warms it up. Then the workers are timed in turn, one step each per round (the others
wait on a pipe, so only one computes at a time), with a dense fp32 4096² matmul of this process
in every round, so that the machine's drift falls on every commit alike. So a commit's step is
measured against another's with the code and the config each had, not a reconstruction of the
older one in today's code.

GFLOP per step is XLA's cost analysis of each commit's step compiled with ``conv_backend="xla"``
(XLA counts nothing inside oneDNN's custom calls), so a oneDNN row's GFLOP/s counts the same work
as its XLA twin's. The first commit is the reference of the ``× first`` column.

    python benchmarks/train_step_commits.py --commit REV[:FIELD=VALUE;...] --commit ... [--config urban_cpu.py]
        [--set FIELD=VALUE ...] [--steps 20] [--json PATH]
"""

from __future__ import annotations

import argparse
import ast
import json
import os
import pathlib
import statistics
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parent.parent


def worker(root: str, config_module: str, overrides: dict) -> None:
    """Runs in a child process: compiles one commit's train step, then times one step per line read."""
    sys.path[:0] = [root, os.path.join(root, "benchmarks")]
    # An editable install's finder would resolve modules this commit lacks to the installed tree.
    sys.meta_path[:] = [finder for finder in sys.meta_path if "editable" not in type(finder).__name__.lower()]
    os.chdir(root)
    import importlib

    import jax
    import numpy as np

    import jax_interp_drive
    from jax_interp_drive import train_state
    from jax_interp_drive.envs.sensors import SENSOR_NAMES
    from train_step import flops_of, random_batch   # this commit's benchmarks/train_step.py
    name = "latent_sac" if os.path.exists(os.path.join(root, "jax_interp_drive", "latent_sac.py")) else "agent"
    agent = importlib.import_module(f"jax_interp_drive.{name}")   # "agent" before it was named latent_sac
    if not agent.__file__.startswith(root):
        raise SystemExit(f"imported {agent.__file__}, not the commit's package under {root}")
    group = importlib.import_module(f"experiments.{config_module}").get_config().latent_sac
    group = group.copy_and_resolve_references()
    for name, value in overrides.items():
        if name not in group:
            raise SystemExit(f"--set {name}: not a field of latent_sac at {root}")
        group[name] = value
    size = group.image_size
    spec = {name: (size, size, 3) for name in SENSOR_NAMES}
    spec.update({name: (1,) for name in group.get("measurements", ())})
    state = agent.init(jax.random.PRNGKey(0), group, spec, 2)
    batch = jax.device_put(train_state.validate_batch(state, random_batch(state.config, spec, 2)))
    start = time.perf_counter()
    compiled = agent._train_step_jit.lower(state, batch, jax.random.PRNGKey(1)).compile()
    compile_seconds = time.perf_counter() - start
    flops = flops_of(compiled)
    if group.get("conv_backend", "xla") != "xla":
        xla_group = group.copy_and_resolve_references()
        xla_group.conv_backend = "xla"
        xla_state = agent.init(jax.random.PRNGKey(0), xla_group, spec, 2)
        flops = flops_of(agent._train_step_jit.lower(xla_state, batch, jax.random.PRNGKey(1)).compile())
    for step in range(2):   # warm-up
        state, metrics = compiled(state, batch, jax.random.PRNGKey(step))
        jax.block_until_ready(metrics)
    params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(state.model.params))
    print(json.dumps(dict(package=os.path.dirname(jax_interp_drive.__file__), flops=flops,
                          compile_seconds=compile_seconds, model_params=params,
                          loss_finite=float(metrics["loss/finite"]))), flush=True)
    for line in sys.stdin:
        step = int(line)
        start = time.perf_counter()
        state, metrics = compiled(state, batch, jax.random.PRNGKey(step))
        jax.block_until_ready(metrics)
        print(json.dumps(dict(seconds=time.perf_counter() - start)), flush=True)


def checkout(rev: str, into: pathlib.Path) -> tuple[str, str, str]:
    """(root, full sha or "worktree", subject): the commit's files under ``into``, or the working tree."""
    if rev == ".":
        return str(REPO), "worktree", "the working tree"
    git = lambda *args: subprocess.run(["git", "-C", str(REPO), *args], check=True, capture_output=True,
                                       text=True).stdout.strip()
    sha = git("rev-parse", "--verify", f"{rev}^{{commit}}")
    root = into / sha
    if not root.exists():
        root.mkdir(parents=True)
        archive = subprocess.run(["git", "-C", str(REPO), "archive", sha], check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", str(root)], input=archive, check=True)
    return str(root), sha, git("log", "-1", "--format=%s", sha)[:80]


def parse_set(items: list[str]) -> dict:
    overrides = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep:
            raise SystemExit(f"--set expects FIELD=VALUE, got '{item}'")
        try:
            overrides[name] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            overrides[name] = value   # a bare string such as onednn
    return overrides


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--commit", action="append", required=True, metavar="REV[:FIELD=VALUE;...]",
                        help="a git revision ('.': the working tree), with latent_sac fields of its own")
    parser.add_argument("--config", default="urban_cpu.py", help="experiment config file under experiments/")
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help="a latent_sac field changed in every commit (e.g. conv_backend=onednn)")
    parser.add_argument("--steps", type=int, default=20, help="timed rounds")
    parser.add_argument("--json", help="write the results here")
    parser.add_argument("--worker", nargs=2, metavar=("ROOT", "OVERRIDES"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    config_module = args.config.removesuffix(".py")
    if args.worker:
        return worker(args.worker[0], config_module, json.loads(args.worker[1]))
    from train_step import matmul_seconds   # imported here: a worker imports its own commit's
    overrides = parse_set(args.set)
    cache = pathlib.Path(tempfile.gettempdir()) / "jid_commits"
    runs = []
    for spec in args.commit:
        rev, _, own = spec.partition(":")
        root, sha, subject = checkout(rev, cache)
        fields = {**overrides, **parse_set([item for item in own.split(";") if item])}
        child = subprocess.Popen([sys.executable, __file__, "--config", args.config, "--commit", rev,
                                  "--worker", root, json.dumps(fields)],
                                 stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
        ready = child.stdout.readline()
        if not ready:
            raise SystemExit(f"the worker of {spec} ({root}) exited before its step compiled")
        runs.append(dict(rev=spec, sha=sha, subject=subject, overrides=fields, child=child, times=[],
                         **json.loads(ready)))
        print(f"{spec}: compiled in {runs[-1]['compile_seconds']:.1f} s from {runs[-1]['package']}", flush=True)
    matmul = []
    for step in range(args.steps):
        for run in runs:
            run["child"].stdin.write(f"{step + 2}\n")
            run["child"].stdin.flush()
            run["times"].append(json.loads(run["child"].stdout.readline())["seconds"])
        matmul.append(matmul_seconds())
    for run in runs:
        run.pop("child").stdin.close()
    peak = 2 * 4096 ** 3 / statistics.median(matmul) / 1e9
    first = statistics.median(runs[0]["times"])
    print(f"\nconfig {args.config}, overrides {overrides or 'none'}; same-rounds fp32 matmul {peak:.1f} GFLOP/s; "
          f"medians of {args.steps}")
    print("| commit | s/step (median) | min | GFLOP (XLA) | GFLOP/s | ÷ matmul | × first |")
    print("|---|---|---|---|---|---|---|")
    for run in runs:
        median = statistics.median(run["times"])
        gflops = run["flops"] / 1e9
        run.update(seconds_per_step=median, gflop=gflops, speedup_vs_first=first / median)
        print(f"| {run['sha'][:7]} ({run['rev']}) | {median:.4f} | {min(run['times']):.4f} | {gflops:.2f} | "
              f"{gflops / median:.1f} | {gflops / median / peak:.2f} | {first / median:.2f}× |")
    if args.json:
        pathlib.Path(args.json).write_text(json.dumps(dict(config=args.config, overrides=overrides,
                                                           matmul_gflops=peak, runs=runs), indent=1))


if __name__ == "__main__":
    main()
