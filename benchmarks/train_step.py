"""Seconds per agent.train_step (median after warm-up), compile time, XLA FLOPs and utilisation.

Configs: "paper" (batch 256/32 windows of 11 steps, 2 encoders, 3 decoders, 64×64) and "small"
(the CPU preset's agent: 32×32, batch 32/8, 8 steps). Utilisation = achieved GFLOP/s over this
machine's dense fp32 4096² matmul GFLOP/s measured in the same run.

    python benchmarks/train_step.py [--quick] [--configs paper,small] [--steps N] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax_interp_drive import agent

CONFIGS = {
    "paper": {},
    "small": dict(image_size=32, sac_batch=32, model_batch=8, seq_len=8),
}


def random_batch(config, spec, action_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lead = (config.sac_batch, config.seq_len)
    batch = {name: rng.integers(0, 256, lead + shape, dtype=np.uint8) for name, shape in spec.items()}
    batch.update(action=rng.uniform(-1, 1, lead + (action_dim,)).astype(np.float32),
                 reward=rng.normal(size=lead).astype(np.float32),
                 is_first=rng.random(lead) < 0.05, is_terminal=rng.random(lead) < 0.01)
    return batch


def flops_of(compiled) -> float:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0]
    return float(analysis.get("flops", float("nan")))


def matmul_gflops(size: int = 4096, repeats: int = 5) -> float:
    """Median dense fp32 matmul throughput of this machine through JAX."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32)
    matmul = jax.jit(jnp.matmul)
    matmul(a, a).block_until_ready()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        matmul(a, a).block_until_ready()
        times.append(time.perf_counter() - start)
    return 2.0 * size**3 / statistics.median(times) / 1e9


def bench_config(name: str, overrides: dict, steps: int) -> dict:
    config = agent.default_config()
    config.update(overrides)
    size = config.image_size
    spec = {image: (size, size, 3) for image in ("camera", "lidar", "birdeye")}
    state = agent.init(jax.random.PRNGKey(0), config, spec, 2)
    batch = agent.validate_batch(state, random_batch(state.config, spec, 2))
    batch = jax.device_put(batch)
    key = jax.random.PRNGKey(1)
    start = time.perf_counter()
    compiled = agent._train_step_jit.lower(state, batch, key).compile()
    compile_s = time.perf_counter() - start
    flops = flops_of(compiled)
    state, metrics = compiled(state, batch, key)  # warm-up
    jax.block_until_ready(metrics)
    times = []
    for step in range(steps):
        start = time.perf_counter()
        state, metrics = compiled(state, batch, jax.random.PRNGKey(step))
        jax.block_until_ready(metrics)
        times.append(time.perf_counter() - start)
    seconds = statistics.median(times)
    return dict(config=name, sac_batch=config.sac_batch, model_batch=config.model_batch, seq_len=config.seq_len,
                image_size=size, compile_s=compile_s, step_s_median=seconds, step_s_all=times,
                gflop_per_step=flops / 1e9, achieved_gflops=flops / seconds / 1e9,
                loss_finite=float(metrics["loss/finite"]))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="small config only, 3 timed steps (~1 min)")
    parser.add_argument("--configs", default="paper,small", help="comma-separated subset of paper,small")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per config (default 3 paper, 10 small)")
    parser.add_argument("--json", default=None, help="write the results to this path")
    args = parser.parse_args()
    names = ["small"] if args.quick else [name.strip() for name in args.configs.split(",")]
    unknown = [name for name in names if name not in CONFIGS]
    if unknown:
        raise SystemExit(f"unknown config(s) {unknown}; choose from {sorted(CONFIGS)}")
    peak = matmul_gflops()
    print(f"device: {jax.devices()[0].device_kind}  fp32 matmul 4096²: {peak:.1f} GFLOP/s")
    results = []
    for name in names:
        steps = args.steps or (3 if args.quick or name == "paper" else 10)
        result = bench_config(name, CONFIGS[name], steps)
        result["utilisation"] = result["achieved_gflops"] / peak
        results.append(result)
        print(f"{name:>6}: {result['step_s_median']:.3f} s/step (median of {steps}), compile {result['compile_s']:.1f} s, "
              f"{result['gflop_per_step']:.1f} GFLOP/step, {result['achieved_gflops']:.1f} GFLOP/s, "
              f"utilisation {result['utilisation']:.2f}")
    peak_rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # KiB on Linux
    print(f"peak host memory (ru_maxrss): {peak_rss_mb:.0f} MB")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(dict(device=jax.devices()[0].device_kind, matmul_gflops=peak, peak_rss_mb=peak_rss_mb,
                           results=results), file, indent=2)


if __name__ == "__main__":
    main()
