"""Seconds per agent.train_step (median after warm-up), compile time, XLA FLOPs, utilisation, bf16 speed-up.

Configs: "paper" (batch 256/32 windows of 11 steps, 2 encoders, 3 decoders, 64×64) and "cpu" (the
``latent_sac`` group of ``experiments/urban_cpu.py``: 32×32, batch 32/8, 8 steps). Each config runs
with ``compute_dtype`` float32 and bfloat16. Utilisation = achieved GFLOP/s (XLA cost-analysis FLOPs
of the compiled fp32 step over its median time) / this machine's dense fp32 4096² matmul GFLOP/s,
measured in the same run right before that config; ``bf16_speedup`` = fp32 s/step / bf16 s/step.

    python benchmarks/train_step.py [--quick] [--configs paper,cpu] [--steps N] [--json PATH]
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

DTYPES = ("float32", "bfloat16")


def cpu_preset() -> dict:
    """The CPU preset's latent-SAC batch shape, read from experiments/urban_cpu.py."""
    try:
        from experiments import urban_cpu
    except ImportError:  # run outside the repository root
        return dict(image_size=32, sac_batch=32, model_batch=8, seq_len=8)
    group = urban_cpu.get_config().latent_sac
    return dict(image_size=int(group.image_size), sac_batch=int(group.sac_batch),
                model_batch=int(group.model_batch), seq_len=int(group.seq_len))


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


def matmul_gflops(dtype=jnp.float32, size: int = 4096, repeats: int = 5) -> float:
    """Median dense matmul throughput through JAX (``dtype`` inputs, f32 accumulation and output)."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32).astype(dtype)
    matmul = jax.jit(lambda x: jnp.dot(x, x, preferred_element_type=jnp.float32))
    matmul(a).block_until_ready()
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        matmul(a).block_until_ready()
        times.append(time.perf_counter() - start)
    return 2.0 * size**3 / statistics.median(times) / 1e9


def bench_step(overrides: dict, dtype: str, steps: int) -> dict:
    """Compile and time agent.train_step for one config and compute dtype."""
    config = agent.default_config()
    config.update(overrides, compute_dtype=dtype)
    size = config.image_size
    spec = {image: (size, size, 3) for image in ("camera", "lidar", "birdeye")}
    state = agent.init(jax.random.PRNGKey(0), config, spec, 2)
    batch = jax.device_put(agent.validate_batch(state, random_batch(state.config, spec, 2)))
    key = jax.random.PRNGKey(1)
    start = time.perf_counter()
    compiled = agent._train_step_jit.lower(state, batch, key).compile()
    compile_seconds = time.perf_counter() - start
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
    return dict(compute_dtype=dtype, seconds_per_step=seconds, seconds_all=times, compile_seconds=compile_seconds,
                flops=flops, gflops_per_second=flops / seconds / 1e9, loss_finite=float(metrics["loss/finite"]))


def bench_config(overrides: dict, steps: int) -> dict:
    """fp32 and bf16 runs of one config, with the fp32 matmul peak measured just before."""
    peak = matmul_gflops()
    runs = {dtype: bench_step(overrides, dtype, steps) for dtype in DTYPES}
    fp32 = runs["float32"]
    return dict(**overrides, **{k: fp32[k] for k in ("seconds_per_step", "seconds_all", "compile_seconds", "flops",
                                                      "gflops_per_second")},
                matmul_gflops_per_second=peak, utilisation=fp32["gflops_per_second"] / peak,
                bf16=runs["bfloat16"], bf16_speedup=fp32["seconds_per_step"] / runs["bfloat16"]["seconds_per_step"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="cpu config only, 3 timed steps (~1 min)")
    parser.add_argument("--configs", default="paper,cpu", help="comma-separated subset of paper,cpu")
    parser.add_argument("--steps", type=int, default=None, help="timed steps per run (default 3 paper, 10 cpu)")
    parser.add_argument("--json", default=None, help="write the results to this path")
    args = parser.parse_args()
    configs = {"paper": {}, "cpu": cpu_preset()}
    names = ["cpu"] if args.quick else [name.strip() for name in args.configs.split(",")]
    unknown = [name for name in names if name not in configs]
    if unknown:
        raise SystemExit(f"unknown config(s) {unknown}; choose from {sorted(configs)}")
    bf16_peak = matmul_gflops(jnp.bfloat16)
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}; bf16→f32 matmul 4096²: {bf16_peak:.1f} GFLOP/s")
    header = (f"{'config':<6} {'dtype':<9} {'s/step':>8} {'compile s':>9} {'GFLOP':>7} {'GFLOP/s':>8} "
              f"{'fp32 mm GFLOP/s':>15} {'util':>5} {'bf16 x':>6}")
    results = {}
    for name in names:
        steps = args.steps or (3 if args.quick or name == "paper" else 10)
        results[name] = result = bench_config(configs[name], steps)
        print(header)
        print(f"{name:<6} {'float32':<9} {result['seconds_per_step']:8.3f} {result['compile_seconds']:9.1f} "
              f"{result['flops'] / 1e9:7.1f} {result['gflops_per_second']:8.1f} "
              f"{result['matmul_gflops_per_second']:15.1f} {result['utilisation']:5.2f}")
        bf16 = result["bf16"]
        print(f"{name:<6} {'bfloat16':<9} {bf16['seconds_per_step']:8.3f} {bf16['compile_seconds']:9.1f} "
              f"{bf16['flops'] / 1e9:7.1f} {bf16['gflops_per_second']:8.1f} {'':>15} {'':>5} "
              f"{result['bf16_speedup']:6.2f}", flush=True)
    peak_rss_bytes = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # ru_maxrss is KiB on Linux
    print(f"peak host memory (ru_maxrss): {peak_rss_bytes / 2**20:.0f} MiB")
    if args.json:
        first = results[names[0]]
        summary = {k: first[k] for k in ("seconds_per_step", "compile_seconds", "flops", "gflops_per_second",
                                         "matmul_gflops_per_second", "utilisation", "bf16_speedup")}
        with open(args.json, "w") as file:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, summary_config=names[0],
                           **summary, bf16_matmul_gflops_per_second=bf16_peak, peak_rss_bytes=peak_rss_bytes,
                           configs=results), file, indent=2)


if __name__ == "__main__":
    main()
