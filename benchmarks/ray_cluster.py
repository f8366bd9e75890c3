"""A real Ray cluster on one machine: a head node and a worker node, each its own ``ray start``
process (own temp dir, raylet, object store and resources; the worker offers the custom resource
``actor_node``), joined by CLI training runs of a tiny CPU-preset config:

  1 node    actors on the head node (``ray_actor_resource`` unset);
  2 nodes   actors pinned to the worker node (``ray_actor_resource=actor_node``): every step
            comes from an actor process under the worker's raylet;
  fault     as 2 nodes, and the worker's raylet is killed mid-run: the lost actors restart on the
            head; the worker node is started again and the actors move back to it.

Each run ends with ``actors.json`` in its run directory: what each actor handed over, its counter
gaps and duplicates, the calls lost in flight, the steps per node, and replay verified against the
actors' checksums. The script prints env steps/s per node count, the fault's figures, and tears
the cluster down (every process it started, by id).

    python benchmarks/ray_cluster.py                    # all three runs
    python benchmarks/ray_cluster.py --runs fault --fault_steps 1500 --json out.json

The fault run is longer: after the worker node is back, its actors start again (imports,
compiling) while the head's actors keep collecting, and the run must outlast that to use it.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
RAY = str(Path(sys.executable).with_name("ray"))
RESOURCE = "actor_node"
TINY = {  # the tiny CPU-preset config (the end-to-end tests' sizes)
    "env.num_vehicles": 8, "env.max_ticks": 30, "env.sensors.image_size": 16,
    "latent_sac.batch_size": 4, "latent_sac.model_batch": 2, "latent_sac.seq_len": 4,
    "latent_sac.z1_dim": 4, "latent_sac.z2_dim": 8, "latent_sac.feature_dim": 16,
    "latent_sac.hidden_dim": 16, "latent_sac.sac_transitions": 2, "latent_sac.n_step": 2,
    "latent_sac.model_pretrain_steps": 3, "replay.capacity": 8000, "train.random_steps": 20,
    "train.learning_starts": 20, "train.train_every": 2, "train.log_every": 10,
    "train.checkpoint_every": 100_000, "eval.every": 100_000, "eval.episodes": 1,
    "train.actors.num_actors": 2, "train.actors.param_sync_every": 5, "train.actors.ray_chunk_steps": 4,
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Node:
    """One ``ray start --block`` node on 127.0.0.1: few CPUs, a small object store."""

    def __init__(self, temp_dir: str, port: int, head: bool, cpus: int, resources: dict,
                 object_store_mb: int = 80):
        self.temp_dir, self.head = temp_dir, head
        self.command = [RAY, "start", "--block", "--disable-usage-stats", "--node-ip-address=127.0.0.1",
                        f"--temp-dir={temp_dir}", f"--num-cpus={cpus}",
                        f"--object-store-memory={object_store_mb * 2**20}",
                        f"--resources={json.dumps(resources)}",
                        f"--dashboard-agent-listen-port={free_port()}",
                        f"--dashboard-agent-grpc-port={free_port()}",
                        f"--runtime-env-agent-port={free_port()}", f"--metrics-export-port={free_port()}"]
        self.command += ([f"--head", f"--port={port}", "--include-dashboard=false"] if head
                         else [f"--address=127.0.0.1:{port}"])
        self.process: subprocess.Popen | None = None

    def start(self) -> None:
        log = open(Path(self.temp_dir + ".log"), "a")
        self.process = subprocess.Popen(self.command, stdout=log, stderr=subprocess.STDOUT,
                                        start_new_session=True)

    def processes(self) -> list[psutil.Process]:
        """The ``ray start`` process and every process under it (raylet, agents, workers)."""
        try:
            root = psutil.Process(self.process.pid)
            return [root, *root.children(recursive=True)]
        except psutil.NoSuchProcess:
            return []

    def kill_raylet(self) -> int:
        """SIGKILLs this node's raylet (the node fails; ``ray start --block`` then stops the rest)."""
        raylet = next(p for p in self.processes() if p.name() == "raylet")
        raylet.kill()
        return raylet.pid

    def stop(self) -> None:
        """SIGTERM to every process of the node, SIGKILL to what is left after 15 s."""
        processes = self.processes()
        for process in processes:
            try:
                process.send_signal(signal.SIGTERM)
            except psutil.NoSuchProcess:
                pass
        _, alive = psutil.wait_procs(processes, timeout=15)
        for process in alive:
            process.kill()
        psutil.wait_procs(alive, timeout=5)


def alive_nodes(ray) -> list[dict]:
    return [node for node in ray.nodes() if node["Alive"]]


def wait_for(condition, timeout: float, what: str) -> float:
    start = time.monotonic()
    while not condition():
        if time.monotonic() - start > timeout:
            raise TimeoutError(f"{what} did not happen within {timeout} s")
        time.sleep(0.5)
    return time.monotonic() - start


def train_lines(run_dir: Path) -> list[dict]:
    path = run_dir / "metrics.jsonl"
    if not path.exists():
        return []
    lines = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    return [line for line in lines if "train/steps_per_second" in line]


def steady_rate(run_dir: Path, after_step: int = 0) -> float:
    """Env steps/s between the first and the last train line at or after ``after_step``."""
    lines = [line for line in train_lines(run_dir) if line["step"] >= after_step]
    first, last = lines[0], lines[-1]
    return (last["step"] - first["step"]) / (last["wall_time"] - first["wall_time"])


def run_command(address: str, run_dir: Path, steps: int, resource: str) -> list[str]:
    overrides = {**TINY, "train.total_steps": steps, "train.actors.backend": "ray",
                 "train.actors.ray_address": address, "train.actors.ray_actor_resource": resource}
    return [sys.executable, "-m", "experiments.run", "--config", "urban_cpu.py",
            "--run_dir", str(run_dir), *(f"--config.{k}={v}" for k, v in overrides.items())]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", default="1node,2nodes,fault")
    parser.add_argument("--steps", type=int, default=160, help="env steps of the 1- and 2-node runs")
    parser.add_argument("--fault_steps", type=int, default=2000, help="env steps of the fault run")
    parser.add_argument("--kill_at", type=int, default=60, help="fault: env step to kill the worker at")
    parser.add_argument("--restart_after", type=int, default=40,
                        help="fault: env steps after the kill before the worker node starts again")
    parser.add_argument("--json", default="")
    args = parser.parse_args()
    import ray

    root = tempfile.mkdtemp(prefix="rc", dir="/tmp")        # short: Ray's socket paths are bounded
    port = free_port()
    address = f"127.0.0.1:{port}"
    head = Node(f"{root}/h", port, head=True, cpus=2, resources={})
    workers: list[Node] = []
    figures: dict = {"address": address}
    try:
        head.start()
        wait_for(lambda: os.path.exists(f"{root}/h/ray_current_cluster"), 120, "the head node start")
        ray.init(address=address, log_to_driver=False, configure_logging=False)
        wait_for(lambda: len(alive_nodes(ray)) == 1, 60, "the head node registering")
        labels = {alive_nodes(ray)[0]["NodeID"]: "head"}      # node id -> head / worker0 / worker1 ...

        def start_worker():
            worker = Node(f"{root}/w{len(workers)}", port, head=False, cpus=2, resources={RESOURCE: 2})
            workers.append(worker)
            alive = len(alive_nodes(ray))
            worker.start()
            took = wait_for(lambda: len(alive_nodes(ray)) == alive + 1, 120, "the worker node joining")
            labels.update({node["NodeID"]: f"worker{len(workers) - 1}" for node in alive_nodes(ray)
                           if node["NodeID"] not in labels})
            return took

        for name in args.runs.split(","):
            run_dir = Path(root) / f"run_{name}"
            if name != "1node" and not any(w.process.poll() is None for w in workers):
                print(f"worker node joined in {start_worker():.1f} s", flush=True)
            steps = args.fault_steps if name == "fault" else args.steps
            command = run_command(address, run_dir, steps, "" if name == "1node" else RESOURCE)
            print(("$ " if name != "fault" else "$ (fault) ") + " ".join(command[1:]), flush=True)
            start = time.monotonic()
            training = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                        text=True)
            events = {}
            if name == "fault":
                wait_for(lambda: any(l["step"] >= args.kill_at for l in train_lines(run_dir)), 900,
                         f"step {args.kill_at}")
                events["killed_raylet_pid"] = workers[-1].kill_raylet()
                events["killed_at_s"] = time.monotonic() - start
                down = wait_for(lambda: len(alive_nodes(ray)) == 1, 120, "the worker node's death")
                print(f"killed the worker's raylet at step >= {args.kill_at}; node dead after {down:.1f} s",
                      flush=True)
                wait_for(lambda: any(l["step"] >= args.kill_at + args.restart_after
                                     for l in train_lines(run_dir)), 900, "steps after the kill")
                events["worker_restart_s"] = start_worker()
                events["restarted_at_s"] = time.monotonic() - start
                print(f"worker node started again ({events['worker_restart_s']:.1f} s to join)", flush=True)
            output, _ = training.communicate(timeout=1800)
            if training.returncode:
                raise RuntimeError(f"training run '{name}' exited {training.returncode}:\n{output[-4000:]}")
            stats = json.loads((run_dir / "actors.json").read_text())
            by_node = {f"{labels.get(k, '?')}:{k[:8]}": v for k, v in stats["steps_by_node"].items()}
            figure = {"wall_s": time.monotonic() - start, "steps_per_s": steady_rate(run_dir),
                      "steps_by_node": by_node, "restarts": stats["restarts"],
                      "lost_calls": sum(stats["lost_calls"]), "replay": stats["replay"],
                      "restart_lines": [l for l in output.splitlines() if "ray actor" in l], **events}
            if name == "fault":
                figure["lost_steps_at_most"] = figure["lost_calls"] * TINY["train.actors.ray_chunk_steps"]
            figures[name] = figure
            verified = all(row["checksum_matches"] and row["stored"] == row["handed_over"]
                           and not row["duplicates"] and not row["gaps"] for row in stats["replay"])
            print(f"{name}: {figure['steps_per_s']:.2f} env steps/s (steady, train lines), wall "
                  f"{figure['wall_s']:.0f} s, steps by node {by_node}, restarts {stats['restarts']}, "
                  f"calls lost in flight {figure['lost_calls']}; replay == actors' counters and "
                  f"checksums: {verified} {[(r['stored'], r['handed_over']) for r in stats['replay']]}",
                  flush=True)
            for line in figure["restart_lines"]:
                print("   " + line.strip()[:300], flush=True)
    finally:
        if ray.is_initialized():
            ray.shutdown()
        for node in [*workers, head]:
            node.stop()
    print(f"run directories (actors.json) and node logs under {root}", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    main()
