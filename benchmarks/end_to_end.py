"""Environment steps/s of the real training loop (env + replay + acting + training) for the CPU
preset, per collection backend, actor count and convolution backend / compute dtype, with the
loop's time split and, in the same run, the environment alone and the learner alone.

    python benchmarks/end_to_end.py [--backend inline,process] [--actors 1,2] [--steps S]
                                    [--warmup W] [--conv xla/float32,onednn/bfloat16] [--json PATH]

Each row runs `Trainer.run()` on `experiments/urban_cpu.py` (its train ratio: one train step per
`train.train_every` environment steps; no model pre-training) for W + S environment steps, with
random actions and no training for the first W (so the replay holds windows), and measures
steps/s over the last S, from the second train step on (compilation excluded): over the whole
window and as the median over chunks of `--chunk` steps. The split is the learner's wall seconds
per phase over that window (`wait` = waiting for actors); `actor_env` / `actor_act` are the
actors' own seconds (other threads / processes, so they overlap the learner's).
Then, same process: `env` = one environment stepping with random actions (steps/s), `learner`
= train iterations/s on the filled replay (sample + train_step) times `train_every`, in env
steps/s. ratio = loop / min(actors × env, learner); target ≥ 0.8 with overlap (not inline).
All rows run in one process, so jit compilation is paid once (actor processes compile `act`).
"""

from __future__ import annotations

import argparse
import itertools
import json
import statistics
import tempfile
import threading
import time

import jax
import numpy as np

from experiments import urban_cpu
from jax_interp_drive import envs, training

PHASES = ("env", "act", "wait", "replay_add", "sample", "train", "sync", "log", "checkpoint",
          "actor_env", "actor_act")


def bench_config(backend: str, num_actors: int, steps: int, warmup: int, log_dir: str,
                 conv_backend: str = "xla", compute_dtype: str = "float32"):
    config = urban_cpu.get_config()
    config.latent_sac.update(dict(conv_backend=conv_backend, compute_dtype=compute_dtype,
                                  model_pretrain_steps=0))
    config.train.update(dict(total_steps=warmup + steps, random_steps=warmup,
                             learning_starts=warmup, log_dir=log_dir,
                             checkpoint_every=10 * (warmup + steps), log_every=10 * (warmup + steps)))
    config.train.actors.update(dict(backend=backend, num_actors=num_actors))
    config.eval.update(dict(every=10 * (warmup + steps), episodes=1, record_episodes=0))
    return config


class Window:
    """Samples (time, step, timings) from a running Trainer; keeps the window from the second
    train step to the last environment step, and the time each step of it was first seen."""

    def __init__(self, trainer: training.Trainer, total: int):
        self.trainer, self.total = trainer, total
        self.start = self.end = None
        self.seen: list[tuple[float, int]] = []     # (time, step) whenever the step changed
        self.thread = threading.Thread(target=self._watch, daemon=True)
        self.thread.start()

    def _watch(self):
        trainer = self.trainer
        while self.end is None:
            now = (time.perf_counter(), trainer.step, dict(trainer.timings))
            if self.start is None and trainer.updates >= 2:
                self.start = now
            if self.start is not None and (not self.seen or now[1] != self.seen[-1][1]):
                self.seen.append(now[:2])
            if trainer.step >= self.total:
                self.end = now
            time.sleep(0.01)

    def result(self, chunk: int) -> dict:
        self.thread.join(timeout=5)
        (t0, s0, timings0), (t1, s1, timings1) = self.start, self.end
        seconds = t1 - t0
        split = {phase: (timings1.get(phase, 0.0) - timings0.get(phase, 0.0)) / seconds
                 for phase in PHASES}
        chunks = [(b[1] - a[1]) / (b[0] - a[0]) for a, b in zip(self.seen[::chunk], self.seen[chunk::chunk])]
        return {"loop_steps_per_s": (s1 - s0) / seconds,
                "loop_steps_per_s_median": statistics.median(chunks) if chunks else float("nan"),
                "chunks": len(chunks), "window_steps": s1 - s0, "window_s": seconds,
                "split_fraction": split}


def env_rate(config, steps: int) -> float:
    env = envs.make_env(config.env, action_repeat=config.train.action_repeat)
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2).astype(np.float32))
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def learner_rate(trainer: training.Trainer, iterations: int) -> float:
    jax.block_until_ready(trainer.updater.train_iteration(trainer.replay))
    start = time.perf_counter()
    for _ in range(iterations):
        metrics = trainer.updater.train_iteration(trainer.replay)
    jax.block_until_ready(metrics)
    return iterations / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--backend", default="inline,thread,process,ray")
    parser.add_argument("--actors", default="1,2")
    parser.add_argument("--steps", type=int, default=120)
    parser.add_argument("--warmup", type=int, default=40)
    parser.add_argument("--conv", default="xla/float32",
                        help="comma-separated conv_backend/compute_dtype pairs of latent_sac")
    parser.add_argument("--chunk", type=int, default=10, help="steps per chunk of the median rate")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    convs = [tuple(pair.split("/")) for pair in args.conv.split(",")]
    if any(len(pair) != 2 for pair in convs):
        raise SystemExit(f"--conv takes conv_backend/compute_dtype pairs, got {args.conv!r}")
    rows = []
    with tempfile.TemporaryDirectory() as log_dir:
        for (conv_backend, compute_dtype), backend in itertools.product(convs, args.backend.split(",")):
            for num_actors in ([1] if backend == "inline" else
                               [int(n) for n in args.actors.split(",")]):
                config = bench_config(backend, num_actors, args.steps, args.warmup, log_dir,
                                      conv_backend, compute_dtype)
                trainer = training.Trainer(config)
                window = Window(trainer, config.train.total_steps)
                trainer.run()
                row = {"backend": backend, "actors": num_actors, "conv_backend": conv_backend,
                       "compute_dtype": compute_dtype, **window.result(args.chunk),
                       "restarts": len(trainer.collector.events)}
                row["env_steps_per_s"] = env_rate(config, 60)
                row["learner_env_steps_per_s"] = (learner_rate(trainer, 10)
                                                  * config.train.train_every)
                bound = min(num_actors * row["env_steps_per_s"], row["learner_env_steps_per_s"])
                row["ratio"] = row["loop_steps_per_s"] / bound
                rows.append(row)
                print(json.dumps(row), flush=True)
    header = (f"{'backend':8} {'N':>2} {'conv':16} {'loop/s':>7} {'median':>7} {'env/s':>6} "
              f"{'learn/s':>7} {'ratio':>5}  split (fraction of loop wall time)")
    print("\n" + header)
    for row in rows:
        split = " ".join(f"{k}={v:.3f}" for k, v in row["split_fraction"].items() if v >= 0.0005)
        conv = f"{row['conv_backend']}/{row['compute_dtype']}"
        print(f"{row['backend']:8} {row['actors']:>2} {conv:16} {row['loop_steps_per_s']:7.2f} "
              f"{row['loop_steps_per_s_median']:7.2f} {row['env_steps_per_s']:6.1f} "
              f"{row['learner_env_steps_per_s']:7.2f} {row['ratio']:5.2f}  {split}")
    print(f"train ratio: 1 train step per {urban_cpu.get_config().train.train_every} env steps; "
          f"{jax.local_device_count()} device(s), {__import__('os').cpu_count()} CPU cores")
    if args.json:
        with open(args.json, "w") as file:
            json.dump({"rows": rows, "steps": args.steps, "warmup": args.warmup, "chunk": args.chunk},
                      file, indent=2)


if __name__ == "__main__":
    main()
