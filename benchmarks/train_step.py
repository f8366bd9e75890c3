"""Seconds per latent_sac.train_step for each conv backend × compute dtype, utilisation, bf16 speed-up.

Configs: "paper" (batch 256/32 windows of 11 steps, 2 encoders, 3 decoders, 64×64), "cpu" (the
``latent_sac`` group of ``experiments/urban_cpu.py``: 32×32, batch 32/8, 8 steps, its narrow widths
and 4 of 8 frames reconstructed) and "cpu_paper_widths" (the same with the paper's widths and every
frame reconstructed, i.e. the preset before its networks were sized for 32×32). Each config runs
with ``conv_backend`` "xla" and "onednn" (the latter only where the oneDNN extension loads) and
``compute_dtype`` float32 and bfloat16, all in one process. FLOPs per step are XLA's cost analysis of
the XLA-backend fp32 step (XLA does not count the FLOPs inside oneDNN's custom calls, and every run
computes the same function), so GFLOP/s = those FLOPs / the run's median s/step; utilisation = that
over this machine's dense fp32 4096² matmul GFLOP/s, measured in the same rounds; ``bf16_speedup`` = fp32 s/step / bf16 s/step of the same backend; ``onednn_speedup`` = XLA
fp32 s/step / the oneDNN run's s/step. A row whose convolutions fell back to XLA (bf16 on a CPU
without AVX-512 BF16 / AMX) shows its backend as ``onednn>xla`` (``runs_on`` in the JSON).
``--variant NAME:FIELD=VALUE,...`` adds a config: the cpu one with those ``latent_sac`` fields
changed (e.g. ``sac16:batch_size=16`` or ``view64:image_size=64``), timed in the same run.
Every run is compiled and warmed up first, then all are timed round-robin (one step of each, and
one fp32 matmul, per round), so that the machine's drift and the first-timed run's slower start
fall on every row alike; s/step is each run's median over the rounds.

    python benchmarks/train_step.py [--quick] [--configs paper,cpu] [--backends xla,onednn]
        [--dtypes float32] [--variant NAME:FIELD=VALUE,...] [--steps N] [--json PATH]
"""

from __future__ import annotations

import argparse
import ast
import functools
import json
import re
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from jax_interp_drive import latent_sac, networks, train_state
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.networks import CONV_BACKENDS
from jax_interp_drive.ops import onednn

DTYPES = ("float32", "bfloat16")


PRESET_FIELDS = ("image_size", "batch_size", "model_batch", "seq_len", "sac_transitions", "n_step", "measurements",
                 "measurement_std", "encoder_channels", "decoder_channels", "decode_frames")


def cpu_preset() -> dict:
    """The CPU preset's latent-SAC shape (batches, widths, reconstructed frames), read from
    experiments/urban_cpu.py."""
    from experiments import urban_cpu   # benchmarks run from the repository root
    group = urban_cpu.get_config().latent_sac.copy_and_resolve_references()
    return {name: group[name] for name in PRESET_FIELDS}


def cpu_preset_paper_widths() -> dict:
    """The CPU preset with the paper's conv widths and every frame reconstructed (the preset
    before its networks were sized for 32×32 pixels)."""
    return dict(cpu_preset(), encoder_channels=networks.ENCODER_CHANNELS,
                decoder_channels=networks.DECODER_CHANNELS, decode_frames=0)


def random_batch(config, spec, action_dim: int, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    lead = (config.batch_size, config.seq_len)
    batch = {name: (rng.integers(0, 256, lead + shape, dtype=np.uint8) if len(shape) == 3   # images
                    else rng.uniform(0, 1, lead + shape).astype(np.float32))              # measurements
             for name, shape in spec.items()}
    batch.update(action=rng.uniform(-1, 1, lead + (action_dim,)).astype(np.float32),
                 reward=rng.normal(size=lead).astype(np.float32),
                 is_first=rng.random(lead) < 0.05, is_terminal=rng.random(lead) < 0.01)
    return batch


def flops_of(compiled) -> float:
    analysis = compiled.cost_analysis()
    if isinstance(analysis, list | tuple):
        analysis = analysis[0]
    return float(analysis.get("flops", float("nan")))


@jax.jit
def _matmul(x: jax.Array) -> jax.Array:
    return jnp.dot(x, x, preferred_element_type=jnp.float32)


@functools.cache
def _matmul_operand(dtype, size: int) -> jax.Array:
    """A random (size, size) operand, its matmul compiled and run once."""
    a = jax.random.normal(jax.random.PRNGKey(0), (size, size), jnp.float32).astype(dtype)
    _matmul(a).block_until_ready()
    return a


def matmul_seconds(dtype=jnp.float32, size: int = 4096) -> float:
    """Seconds of one dense size² matmul (``dtype`` inputs, f32 accumulation and output)."""
    a = _matmul_operand(dtype, size)
    start = time.perf_counter()
    _matmul(a).block_until_ready()
    return time.perf_counter() - start


def matmul_gflops(dtype=jnp.float32, size: int = 4096, repeats: int = 5) -> float:
    """Dense matmul GFLOP/s, median of `repeats`: the machine's practical peak for this dtype."""
    return 2.0 * size**3 / statistics.median(matmul_seconds(dtype, size) for _ in range(repeats)) / 1e9


def prepare_step(overrides: dict, backend: str, dtype: str) -> dict:
    """Compile latent_sac.train_step for one config, conv backend and compute dtype, and run it once."""
    config = latent_sac.default_config()
    config.update(overrides, compute_dtype=dtype, conv_backend=backend)
    size = config.image_size
    spec = {image: (size, size, 3) for image in SENSOR_NAMES}
    spec.update({name: (1,) for name in config.measurements})   # the speedometer
    state = latent_sac.init(jax.random.PRNGKey(0), config, spec, 2)
    batch = jax.device_put(train_state.validate_batch(state, random_batch(state.config, spec, 2)))
    key = jax.random.PRNGKey(1)
    start = time.perf_counter()
    compiled = latent_sac._train_step_jit.lower(state, batch, key).compile()
    compile_seconds = time.perf_counter() - start
    state, metrics = compiled(state, batch, key)  # warm-up
    jax.block_until_ready(metrics)
    return dict(conv_backend=backend, compute_dtype=dtype, runs_on=networks.resolve_conv_backend(backend, dtype),
                compile_seconds=compile_seconds, xla_counted_flops=flops_of(compiled),
                compiled=compiled, state=state, batch=batch, metrics=metrics, seconds_all=[])


def time_step(run: dict, step: int) -> None:
    """One timed train step of a prepared run (its state carried on)."""
    start = time.perf_counter()
    run["state"], run["metrics"] = run["compiled"](run["state"], run["batch"], jax.random.PRNGKey(step))
    jax.block_until_ready(run["metrics"])
    run["seconds_all"].append(time.perf_counter() - start)


def time_interleaved(runs: list[dict], steps: int) -> float:
    """Times `steps` steps of every run round-robin (one step of each per round, plus one fp32 matmul),
    so that drift and the first-timed run's penalty fall on every run alike; returns the fp32 matmul
    GFLOP/s of those rounds (median). Each run gets seconds_per_step (median) and loss_finite."""
    matmul = []
    for step in range(steps):
        matmul.append(matmul_seconds())
        for run in runs:
            time_step(run, step)
    for run in runs:
        run["seconds_per_step"] = statistics.median(run["seconds_all"])
        run["loss_finite"] = float(run.pop("metrics")["loss/finite"])
        for name in ("compiled", "state", "batch"):
            del run[name]
    return 2.0 * 4096**3 / statistics.median(matmul) / 1e9


def parse_variant(text: str) -> tuple[str, dict]:
    """``NAME:FIELD=VALUE,FIELD=VALUE`` -> (NAME, the cpu config with those latent_sac fields);
    values are Python literals. SystemExit naming the problem for a malformed or unknown field."""
    name, _, assignments = text.partition(":")
    if not name:
        raise SystemExit(f"--variant {text!r}: expected NAME:FIELD=VALUE,... (no NAME)")
    overrides = cpu_preset()
    fields = latent_sac.default_config()
    for item in filter(None, re.split(r",(?=\s*\w+=)", assignments)):   # commas inside values stay
        field, _, value = item.partition("=")
        if field not in fields or not value:
            raise SystemExit(f"--variant {text!r}: expected NAME:FIELD=VALUE,... with latent_sac "
                             f"fields; {item!r} is not one")
        try:
            overrides[field] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            raise SystemExit(f"--variant {text!r}: {field}={value!r} is not a Python literal") from None
    return name, overrides


def prepare_config(overrides: dict, backends: list[str], dtypes: tuple[str, ...] = DTYPES) -> dict:
    """Every backend × dtype run of one config, compiled and warmed up (timed later)."""
    runs = {f"{backend}/{dtype}": prepare_step(overrides, backend, dtype)
            for backend in ["xla"] + [b for b in backends if b != "xla"] for dtype in dtypes}
    return dict(**overrides, flops=runs["xla/float32"]["xla_counted_flops"], runs=runs)


def finish_config(result: dict, backends: list[str], peak: float) -> dict:
    """Adds GFLOP/s, utilisation against `peak` and the speed-ups to a timed config's runs."""
    runs, flops = result["runs"], result["flops"]
    for run in runs.values():
        run.update(gflops_per_second=flops / run["seconds_per_step"] / 1e9,
                   utilisation=flops / run["seconds_per_step"] / 1e9 / peak,
                   onednn_speedup=runs["xla/float32"]["seconds_per_step"] / run["seconds_per_step"])
        pair = [runs.get(f"{run['conv_backend']}/{dtype}") for dtype in DTYPES]
        run["bf16_speedup"] = (pair[0]["seconds_per_step"] / pair[1]["seconds_per_step"]
                               if all(pair) else float("nan"))
    if "xla" not in backends:
        result["runs"] = {name: run for name, run in runs.items() if not name.startswith("xla/")}
    result["matmul_gflops_per_second"] = peak
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--quick", action="store_true", help="the cpu configs only, 3 timed steps (~1 min)")
    parser.add_argument("--configs", default="paper,cpu,cpu_paper_widths",
                        help="comma-separated subset of paper,cpu,cpu_paper_widths")
    parser.add_argument("--backends", default="xla,onednn", help="comma-separated subset of xla,onednn")
    parser.add_argument("--dtypes", default=",".join(DTYPES), help="comma-separated subset of "
                        + ",".join(DTYPES) + " (float32 always runs)")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME:FIELD=VALUE,...",
                        help="also time the cpu config with these latent_sac fields (repeatable)")
    parser.add_argument("--steps", type=int, default=None, help="timed steps (rounds) per run (default 3 with paper or --quick, else 10)")
    parser.add_argument("--json", default=None, help="write the results to this path")
    args = parser.parse_args()
    configs = {"paper": {}, "cpu": cpu_preset(), "cpu_paper_widths": cpu_preset_paper_widths()}
    names = ["cpu", "cpu_paper_widths"] if args.quick else [name.strip() for name in args.configs.split(",")]
    for text in args.variant:
        name, overrides = parse_variant(text)
        configs[name] = overrides
        names.append(name)
    dtypes = tuple(dict.fromkeys(("float32", *(d.strip() for d in args.dtypes.split(",")))))
    if any(dtype not in DTYPES for dtype in dtypes):
        raise SystemExit(f"unknown dtype(s) in --dtypes {args.dtypes!r}; choose from {DTYPES}")
    backends = [name.strip() for name in args.backends.split(",")]
    unknown = [name for name in names if name not in configs] + [b for b in backends if b not in CONV_BACKENDS]
    if unknown:
        raise SystemExit(f"unknown config(s)/backend(s) {unknown}; choose from {sorted(configs)} / {CONV_BACKENDS}")
    if "onednn" in backends and not onednn.available():
        print(f"skipping conv_backend=onednn: {onednn.status()}")
        backends = [b for b in backends if b != "onednn"] or ["xla"]
    bf16_peak = matmul_gflops(jnp.bfloat16)
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}; {onednn.status()}")
    print(f"bf16→f32 matmul 4096²: {bf16_peak:.1f} GFLOP/s")
    header = (f"{'config':<16} {'backend':<7} {'dtype':<9} {'s/step':>8} {'compile s':>9} {'GFLOP':>7} {'GFLOP/s':>8} "
              f"{'fp32 mm GFLOP/s':>15} {'util':>5} {'bf16 x':>6} {'vs xla fp32':>11}")
    steps = args.steps or (3 if args.quick or "paper" in names else 10)
    results = {name: prepare_config(configs[name], backends, dtypes) for name in names}
    peak = time_interleaved([run for name in names for run in results[name]["runs"].values()], steps)
    print(header)
    for name in names:
        result = finish_config(results[name], backends, peak)
        for run in result["runs"].values():
            bf16 = run["compute_dtype"] == "bfloat16"
            shown = run["conv_backend"] if run["runs_on"] == run["conv_backend"] else f"{run['conv_backend']}>{run['runs_on']}"
            print(f"{name:<16} {shown:<7} {run['compute_dtype']:<9} {run['seconds_per_step']:8.3f} "
                  f"{run['compile_seconds']:9.1f} {result['flops'] / 1e9:7.1f} {run['gflops_per_second']:8.1f} "
                  f"{result['matmul_gflops_per_second']:15.1f} {run['utilisation']:5.2f} "
                  f"{run['bf16_speedup'] if bf16 else float('nan'):6.2f} {run['onednn_speedup']:11.2f}", flush=True)
    peak_rss_bytes = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024  # ru_maxrss is KiB on Linux
    print(f"peak host memory (ru_maxrss): {peak_rss_bytes / 2**20:.0f} MiB")
    if args.json:
        first = results[names[0]]
        main_run = first["runs"][f"{backends[-1]}/float32"]  # the default backend where it loads
        summary = {k: main_run[k] for k in ("seconds_per_step", "compile_seconds", "gflops_per_second",
                                            "utilisation", "bf16_speedup")}
        with open(args.json, "w") as file:
            json.dump(dict(device=jax.devices()[0].device_kind, jax=jax.__version__, onednn=onednn.status(),
                           summary_config=names[0], summary_backend=backends[-1], flops=first["flops"],
                           matmul_gflops_per_second=first["matmul_gflops_per_second"], **summary,
                           bf16_matmul_gflops_per_second=bf16_peak, peak_rss_bytes=peak_rss_bytes,
                           configs=results), file, indent=2)


if __name__ == "__main__":
    main()
