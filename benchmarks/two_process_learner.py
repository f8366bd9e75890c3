"""The data-parallel learner over 1 and 2 JAX processes on this machine: seconds per train step
and how far the parameters of the two runs are apart after the same global batches.

Each process owns ``shards / processes`` replay shards (``SequenceReplay`` filled with synthetic
episodes, one seed per shard) and samples ``B / shards`` windows from each; the global batch is
the processes' rows in process order, so one process owning every shard sees the same batches.
The 2-process run joins through ``jax.distributed`` (a local coordinator) and gloo CPU
collectives, via ``train.sharding``'s fields.

    python benchmarks/two_process_learner.py                       # CPU-preset agent, 20 steps
    python benchmarks/two_process_learner.py --size tiny --steps 3 --json out.json

``--worker`` runs one process of a run (used by this script and tests/test_scaling.py).
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SIZES = ("cpu", "tiny", "oracle")


def agent_setup(size: str):
    """(agent name, its config, observation spec): the latent agent at the CPU preset ("cpu") or
    tiny (16 px, 4 windows of 4), or the privileged-state oracle with 16 hidden units ("oracle")."""
    sys.path.insert(0, str(ROOT))
    from experiments import urban_cpu

    config = urban_cpu.get_config()
    if size == "oracle":
        config.sac_state.update(dict(batch_size=4, hidden_dim=16))
        return "sac_state", config.sac_state, {"state": (10,)}
    agent = config.latent_sac
    agent.measurements = ()                                            # images only
    agent.image_size = config.env.sensors.image_size
    if size == "tiny":
        agent.update(dict(image_size=16, batch_size=4, model_batch=2, seq_len=4, z1_dim=4, z2_dim=8,
                          feature_dim=16, hidden_dim=16, sac_transitions=2, n_step=2))
    return "latent_sac", agent, {name: (agent.image_size, agent.image_size, 3)
                                 for name in ("camera", "lidar", "birdeye")}


def filled_shard(shard: int, capacity: int, seq_len: int, spec: dict):
    """A replay shard of ``capacity`` synthetic steps in episodes of 20 (seeded by ``shard``):
    random uint8 images, float32 vectors."""
    import numpy as np

    from jax_interp_drive.replay import SequenceReplay

    vectors = {name: np.float32 for name, shape in spec.items() if len(shape) == 1}
    replay = SequenceReplay(capacity, seq_len, spec, 2, seed=np.random.default_rng([shard, 1]),
                            observation_dtypes=vectors)
    rng = np.random.default_rng([shard, 0])
    for t in range(capacity):
        first = t % 20 == 0
        step = {name: (rng.normal(size=shape).astype(np.float32) if name in vectors
                       else rng.integers(0, 256, shape, dtype=np.uint8)) for name, shape in spec.items()}
        step.update(action=np.zeros(2, np.float32) if first else rng.uniform(-1, 1, 2).astype(np.float32),
                    reward=0.0 if first else float(rng.normal()), is_first=first,
                    is_terminal=False, is_truncated=t % 20 == 19)
        replay.add(step)
    return replay


def worker(processes: int, process_id: int, shards: int, port: int, steps: int, size: str,
           out: str) -> None:
    """One process: ``steps`` train steps on its shards' rows; writes its parameters (npz) and
    the seconds of each step (json) to ``out``."""
    import jax
    import numpy as np

    from jax_interp_drive import algorithms, sharding

    name, config, spec = agent_setup(size)
    algo = algorithms.get(name)
    fields = ({"num_devices": -1, "coordinator_address": f"localhost:{port}",
               "num_processes": processes, "process_id": process_id} if processes > 1 else None)
    learner = sharding.make_learner(algo.train_step, fields)          # joins the job first
    owned = range(process_id * shards // processes, (process_id + 1) * shards // processes)
    replays = [filled_shard(s, 200, config.seq_len, spec) for s in owned]
    state = learner.place_state(jax.jit(lambda k: algo.init(k, config, spec, 2))(jax.random.key(0)))
    seconds = []
    for step in range(steps):
        parts = [replay.sample(config.batch_size // shards) for replay in replays]
        batch = {name: np.concatenate([part[name] for part in parts]) for name in parts[0]}
        start = time.perf_counter()
        state, metrics = learner.train_step(state, batch, jax.random.fold_in(jax.random.key(1), step))
        jax.block_until_ready(state)
        seconds.append(time.perf_counter() - start)
    leaves = jax.tree_util.tree_leaves_with_path(state)
    local = {jax.tree_util.keystr(path): np.asarray(leaf.addressable_shards[0].data)
             for path, leaf in leaves}                                # replicated: a local copy
    np.savez(f"{out}/params_{processes}_{process_id}.npz", **local)
    Path(f"{out}/seconds_{processes}_{process_id}.json").write_text(json.dumps(seconds))


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


def launch(processes: int, shards: int, steps: int, size: str, out: str, timeout: float = 600):
    """Runs ``processes`` worker subprocesses to the end; raises RuntimeError with a failed
    worker's stderr tail."""
    port = free_port()
    environment = dict(os.environ, JAX_PLATFORMS="cpu")
    commands = [[sys.executable, __file__, "--worker", "--processes", str(processes), "--process_id",
                 str(i), "--shards", str(shards), "--port", str(port), "--steps", str(steps),
                 "--size", size, "--out", out] for i in range(processes)]
    running = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=environment, cwd=ROOT) for c in commands]
    failures = []
    for i, process in enumerate(running):
        try:
            _, stderr = process.communicate(timeout=timeout)
        except subprocess.TimeoutExpired:
            for other in running:
                other.kill()
            raise RuntimeError(f"worker {i} of {processes} ran past {timeout} s") from None
        if process.returncode:
            failures.append(f"worker {i} of {processes} exited {process.returncode}: {stderr[-3000:]}")
    if failures:
        raise RuntimeError("\n".join(failures))


def compare(out: str) -> dict:
    """Worst excess over the fp32 bound |a - b| <= 2e-5 + 1e-4 |a| (1 vs 2 processes), whether
    the two processes hold identical parameters, and the leaf count."""
    import numpy as np

    one, two = (np.load(f"{out}/params_1_0.npz"), np.load(f"{out}/params_2_0.npz"))
    other = np.load(f"{out}/params_2_1.npz")
    worst, where, largest = -np.inf, "", 0.0
    for name in one.files:
        a, b = one[name].astype(np.float64), two[name].astype(np.float64)
        excess = float(np.max(np.abs(a - b) - (2e-5 + 1e-4 * np.abs(a)), initial=-1.0))
        largest = max(largest, float(np.max(np.abs(a - b), initial=0.0)))
        if excess > worst:
            worst, where = excess, name
    identical = all(np.array_equal(two[name], other[name]) for name in two.files)
    return {"worst_excess": worst, "worst_leaf": where, "max_abs_diff": largest,
            "processes_identical": identical, "leaves": len(one.files)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--worker", action="store_true", help="run one process of a run")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--process_id", type=int, default=0)
    parser.add_argument("--shards", type=int, default=2, help="replay shards in all")
    parser.add_argument("--port", type=int, default=0)
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--size", choices=SIZES, default="cpu")
    parser.add_argument("--out", default="")
    parser.add_argument("--json", default="", help="also write the figures here")
    args = parser.parse_args()
    if args.worker:
        worker(args.processes, args.process_id, args.shards, args.port, args.steps, args.size, args.out)
        return
    with tempfile.TemporaryDirectory() as out:
        figures = {}
        for processes in (1, 2):
            start = time.perf_counter()
            launch(processes, args.shards, args.steps, args.size, out)
            seconds = json.loads(Path(f"{out}/seconds_{processes}_0.json").read_text())[1:]  # after compiling
            figures[f"{processes}_process"] = {"wall_s": time.perf_counter() - start,
                                               "median_step_s": sorted(seconds)[len(seconds) // 2]}
            print(f"{processes} process(es): median train step {figures[f'{processes}_process']['median_step_s']:.4f} s "
                  f"({args.size}, global batch from {args.shards} shards), wall {figures[f'{processes}_process']['wall_s']:.1f} s",
                  flush=True)
        figures["match"] = compare(out)
        print(f"parameters after {args.steps} steps, 1 vs 2 processes: largest |a - b| "
              f"{figures['match']['max_abs_diff']:.3g}, worst excess over 2e-5 + 1e-4|a| "
              f"{figures['match']['worst_excess']:.3g} ({figures['match']['worst_leaf']}); "
              f"the 2 processes identical: {figures['match']['processes_identical']}")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
