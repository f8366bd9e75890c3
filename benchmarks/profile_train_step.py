"""Where the paper-config train step spends its time: each layer timed alone at the paper shapes.

Rows: every encoder and decoder layer, forward+backward on the model batch (32 windows × 11 steps
= 352 frames; gradients w.r.t. parameters and, except for the first layer, the input) and, for the
encoder, forward only on the SAC remainder (224 × 11 = 2464 frames). Each layer runs as the
library computes it (``networks.py``) with each conv backend ("xla", "onednn"; variant names) and
each compute dtype asked for, and, with ``--compare``, as XLA's plain
``lax.conv_general_dilated`` / ``conv_transpose`` of the same function, for the stride-2
encoder layers the lowerings tried (im2col + dot, space-to-depth) and, for the decoder layers, the
former oneDNN lowering (``subpixel``: a oneDNN convolution with the sub-pixel kernel, zero taps
included, then depth-to-space), so before/after come from one run. Times are medians; GFLOP/s counts the nominal MACs of the layer (2 FLOPs each).
With every layer timed, the last line is the paper step's convolutions as arithmetic: their nominal
GFLOP (each layer and pass times the 2 encoders or 3 decoders that run it) and the seconds they
take at the fp32 rate of a dense 4096² matmul timed in the same run.

``--step`` times instead the whole paper-config train step on oneDNN fp32, as the library computes
it and with the former lowerings swapped in (decoders as oneDNN sub-pixel convs; the posterior as a
scan of ``latent.filter_step``), the runs interleaved step by step, beside the same run's fp32 matmul
peak; GFLOP/s are XLA's cost analysis of the XLA-backend step.

    python benchmarks/profile_train_step.py [--dtypes float32,bfloat16] [--backends xla,onednn] [--frames 352]
        [--layers enc1,dec4] [--compare] [--json PATH]
    python benchmarks/profile_train_step.py --step [--steps 3] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

import train_step as step_bench  # benchmarks/train_step.py, beside this script
from jax_interp_drive import latent, latent_sac, networks, train_state
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.ops import onednn

ENC_SHAPES = ((64, 3, 5, 32), (32, 32, 3, 64), (16, 64, 3, 128), (8, 128, 3, 256))  # (H_in, C_in, k, C_out)
DEC_SHAPES = ((4, 256, 3, 128), (8, 128, 3, 64), (16, 64, 3, 32), (32, 32, 5, 3))  # stride-2 transposed
ENCODERS, DECODERS = 2, 3   # the paper config encodes camera and lidar and decodes them and the mask


def timed(fn, *args, repeats: int) -> float:
    """Median wall seconds of a jitted ``fn(*args)`` after one warm-up call."""
    jax.block_until_ready(fn(*args))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def plain_conv(x, kernel, stride, padding, dtype):
    return jax.lax.conv_general_dilated(x.astype(dtype), kernel.astype(dtype), (stride, stride), padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        preferred_element_type=jnp.float32)


def patches_conv(x, kernel, dtype):
    """Tried: SAME stride-2 conv as im2col (k² strided slices concatenated) + one f32-accumulating dot."""
    k, out = kernel.shape[0], x.shape[1] // 2
    low, high = (k - 2) // 2, k - 2 - (k - 2) // 2  # lax's SAME padding for stride 2 on an even size
    x = jnp.pad(x.astype(dtype), ((0, 0), (low, high), (low, high), (0, 0)))
    patches = jnp.concatenate([x[:, i:i + 2 * out - 1:2, j:j + 2 * out - 1:2] for i in range(k) for j in range(k)],
                              axis=-1)  # (N, H/2, W/2, k²·C_in), taps (i, j, c) row-major as the kernel
    return jnp.dot(patches, kernel.reshape(-1, kernel.shape[-1]).astype(dtype), preferred_element_type=jnp.float32)


def space_to_depth_conv(x, kernel, dtype):
    """Tried: SAME stride-2 k×k conv as a stride-1 ⌈k/2⌉² VALID conv on the 2×2 space-to-depth input
    (4·C_in channels), the kernel zero-padded to even size and re-laid out (exact)."""
    k, (n, h, w, c) = kernel.shape[0], x.shape
    half = (k + 1) // 2
    low = (k - 2) // 2  # as lax's SAME padding for stride 2 on an even size
    padded = 2 * (h // 2 - 1 + half)  # covers every tap of every output
    x = jnp.pad(x.astype(dtype), ((0, 0), (low, padded - h - low), (low, padded - w - low), (0, 0)))
    x = x.reshape(n, padded // 2, 2, padded // 2, 2, c).transpose(0, 1, 3, 2, 4, 5).reshape(
        n, padded // 2, padded // 2, 4 * c)  # (N, H', W', (r_h, r_w, c))
    kernel = jnp.pad(kernel, ((0, 2 * half - k), (0, 2 * half - k), (0, 0), (0, 0)))
    kernel = kernel.reshape(half, 2, half, 2, c, -1).transpose(0, 2, 1, 3, 4, 5).reshape(half, half, 4 * c, -1)
    return plain_conv(x, kernel, 1, "VALID", dtype)


def subpixel_onednn(x, kernel, dtype):
    """The former oneDNN lowering of a SAME stride-2 transposed conv: the sub-pixel kernel's oneDNN
    convolution (computing its zero taps) followed by depth-to-space."""
    combined, (low, high) = networks.subpixel_kernel(kernel)
    return networks.depth_to_space(onednn.conv2d(x, combined, (1, 1), ((low, high), (low, high)), dtype))


def filter_step_posterior(params, config, features, actions, is_first, key):
    """The former posterior: a scan of ``latent.filter_step`` (same keys, same function)."""
    is_first = jnp.asarray(is_first, bool).at[:, 0].set(True)
    keys = jax.random.split(key, features.shape[1])

    def step(prev_latent, inputs):
        feature, action, first, step_key = inputs
        new_latent, stats = latent.filter_step(params, config, prev_latent, action, feature, first, step_key)
        return new_latent, (new_latent, stats)

    init = jnp.zeros((features.shape[0], latent.latent_dim(config)), jnp.float32)
    _, (latents, stats) = jax.lax.scan(step, init, jax.tree.map(lambda x: x.swapaxes(0, 1),
                                                                (features, actions, is_first)) + (keys,))
    return latents.swapaxes(0, 1), jax.tree.map(lambda x: x.swapaxes(0, 1), stats)


def subpixel_conv_transpose_2x(x, kernel, dtype, backend="auto"):
    return subpixel_onednn(x, kernel, dtype)


def step_rows(steps: int) -> dict:
    """The paper-config train step (oneDNN fp32) with today's and the former lowerings, interleaved."""
    variants = {"before (sub-pixel decoders, filter_step scan)": (subpixel_conv_transpose_2x, filter_step_posterior),
                "deconvolution decoders, filter_step scan": (networks.conv_transpose_2x, filter_step_posterior),
                "after (deconvolution decoders, posterior)": (networks.conv_transpose_2x, latent.posterior)}
    library = (networks.conv_transpose_2x, latent.posterior)
    config = latent_sac.default_config()
    config.update(conv_backend="onednn", compute_dtype="float32")
    spec = {image: (config.image_size,) * 2 + (3,) for image in SENSOR_NAMES}
    state = latent_sac.init(jax.random.PRNGKey(0), config, spec, 2)
    batch = jax.device_put(train_state.validate_batch(state, step_bench.random_batch(state.config, spec, 2)))
    key = jax.random.PRNGKey(1)
    peak = step_bench.matmul_gflops()
    xla_config = config.copy_and_resolve_references()
    xla_config.conv_backend = "xla"
    xla_state = latent_sac.init(jax.random.PRNGKey(0), xla_config, spec, 2)
    flops = step_bench.flops_of(latent_sac._train_step_jit.lower(xla_state, batch, key).compile())
    fresh = lambda tree: jax.tree.map(lambda x: jnp.array(x, copy=True), tree)  # noqa: E731  (the step donates it)
    compiled = {}
    for name, (conv_transpose, posterior) in variants.items():
        networks.conv_transpose_2x, latent.posterior = conv_transpose, posterior
        jax.clear_caches()  # trace again with this variant's functions
        try:
            start = time.perf_counter()
            compiled[name] = latent_sac._train_step_jit.lower(state, batch, key).compile()
            print(f"compiled {name} in {time.perf_counter() - start:.1f} s", flush=True)
        finally:
            networks.conv_transpose_2x, latent.posterior = library
        jax.block_until_ready(compiled[name](fresh(state), batch, key))  # warm-up
    times = {name: [] for name in variants}
    for step in range(steps):
        for name, fn in compiled.items():
            start = time.perf_counter()
            jax.block_until_ready(fn(fresh(state), batch, jax.random.PRNGKey(step)))
            times[name].append(time.perf_counter() - start)
    before = statistics.median(times[next(iter(variants))])
    rows = []
    for name, seconds in times.items():
        median = statistics.median(seconds)
        rows.append(dict(variant=name, seconds_per_step=median, seconds_all=seconds,
                         gflops_per_second=flops / median / 1e9,
                         utilisation=flops / median / 1e9 / peak, speedup=before / median))
        print(f"{name:<48} {median:7.3f} s/step {flops / median / 1e9:6.1f} GFLOP/s util {rows[-1]['utilisation']:.2f} "
              f"x{before / median:.2f} (all: {', '.join(f'{t:.2f}' for t in seconds)})", flush=True)
    print(f"XLA-counted GFLOP/step {flops / 1e9:.1f}; fp32 matmul 4096² {peak:.1f} GFLOP/s (same run)")
    return dict(rows=rows, flops=flops, matmul_gflops_per_second=peak)


def plain_conv_transpose(x, kernel, dtype):
    return jax.lax.conv_transpose(x.astype(dtype), kernel.astype(dtype), (2, 2), "SAME",
                                  dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32)


def layer_rows(frames: int, sac_frames: int, dtype, backends: tuple[str, ...], repeats: int, compare: bool,
               layers: tuple[str, ...] = ()) -> list[dict]:
    """Times every layer (only those whose name starts with one of ``layers``, if given)."""
    dtype_name = jnp.dtype(dtype).name
    # A backend whose convs of this dtype fall back to XLA (bf16 without AVX-512 BF16 / AMX) is
    # labelled as train_step.py labels it, e.g. "onednn>xla".
    runs_on = {b: networks.resolve_conv_backend(b, dtype) for b in backends}
    shown = {b: b if runs_on[b] == b else f"{b}>{runs_on[b]}" for b in backends}
    key = jax.random.PRNGKey(0)
    rows = []
    wanted = lambda name: not layers or name.startswith(layers)

    def add(name, variant, apply, x, kernel, macs, input_grad=True):
        if not wanted(name):
            return
        loss = lambda k, x: jnp.sum(apply(x, k) ** 2)
        argnums = (0, 1) if input_grad else 0
        train = jax.jit(jax.grad(loss, argnums=argnums))
        seconds = timed(train, kernel, x, repeats=repeats)
        row = dict(layer=name, variant=variant, dtype=dtype_name, frames=x.shape[0], pass_="fwd+bwd", seconds=seconds,
                   gflops=3 * 2 * macs * x.shape[0] / seconds / 1e9 if input_grad else
                   2 * 2 * macs * x.shape[0] / seconds / 1e9)
        rows.append(row)
        print(f"{name:<12} {variant:<10} {dtype_name:<9} {row['pass_']:<8} N={row['frames']:<5} {seconds * 1e3:8.1f} ms "
              f"{row['gflops']:6.1f} GFLOP/s", flush=True)

    def add_forward(name, variant, apply, x, kernel, macs):
        if not wanted(name):
            return
        seconds = timed(jax.jit(apply), x, kernel, repeats=repeats)
        rows.append(dict(layer=name, variant=variant, dtype=dtype_name, frames=x.shape[0], pass_="fwd",
                         seconds=seconds, gflops=2 * macs * x.shape[0] / seconds / 1e9))
        print(f"{name:<12} {variant:<10} {dtype_name:<9} fwd      N={x.shape[0]:<5} {seconds * 1e3:8.1f} ms "
              f"{rows[-1]['gflops']:6.1f} GFLOP/s", flush=True)

    for index, (size, c_in, k, c_out) in enumerate(ENC_SHAPES):
        name = f"enc{index + 1} {k}x{k}/2"
        kernel = 0.1 * jax.random.normal(key, (k, k, c_in, c_out))
        macs = (size // 2) ** 2 * k * k * c_in * c_out
        ours = [(shown[b], lambda x, w, b=b: networks.encoder_conv(x, w, dtype, b)) for b in backends]
        plain = lambda x, w: plain_conv(x, w, 2, "SAME", dtype)
        tried = [("plain", plain), ("im2col", lambda x, w: patches_conv(x, w, dtype)),
                 ("s2d", lambda x, w: space_to_depth_conv(x, w, dtype))]
        for variant, apply in ours + (tried if compare else []):
            x = jax.random.normal(key, (frames, size, size, c_in))
            add(name, variant, apply, x, kernel, macs, input_grad=index > 0)
            x_sac = jax.random.normal(key, (sac_frames, size, size, c_in))
            add_forward(name, variant, apply, x_sac, kernel, macs)
    kernel = 0.1 * jax.random.normal(key, (4, 4, 256, 256))
    bias = jnp.zeros((256,))
    ours = lambda x, w: networks.VectorConv(256, dtype).apply({"params": {"kernel": w, "bias": bias}}, x)
    plain = lambda x, w: plain_conv(x, w, 1, "VALID", dtype)
    for variant, apply in [("matmul", ours)] + ([("plain", plain)] if compare else []):  # either backend
        add("enc5 4x4", variant, apply, jax.random.normal(key, (frames, 4, 4, 256)), kernel, 16 * 256 * 256)
        add_forward("enc5 4x4", variant, apply, jax.random.normal(key, (sac_frames, 4, 4, 256)), kernel,
                    16 * 256 * 256)
    kernel = 0.1 * jax.random.normal(key, (4, 4, 288, 256))
    x = jax.random.normal(key, (frames, 288))
    add("dec0 1->4", "matmul", lambda x, w: jnp.einsum("nc,hwcf->nhwf", x.astype(dtype), w.astype(dtype),
                                                        preferred_element_type=jnp.float32),
        x, kernel, 16 * 288 * 256)
    for index, (size, c_in, k, c_out) in enumerate(DEC_SHAPES):
        name = f"dec{index + 1} {k}x{k}T"
        kernel = 0.1 * jax.random.normal(key, (k, k, c_in, c_out))
        macs = size * size * k * k * c_in * c_out
        x = jax.random.normal(key, (frames, size, size, c_in))
        ours = [(shown[b], lambda x, w, b=b: networks.conv_transpose_2x(x, w, dtype, b)) for b in backends]
        tried = [("plain", lambda x, w: plain_conv_transpose(x, w, dtype))]
        if runs_on.get("onednn") == "onednn":
            tried.append(("subpixel", lambda x, w: subpixel_onednn(x, w, dtype)))
        variants = ours + (tried if compare else [])
        for variant, apply in variants:
            add(name, variant, apply, x, kernel, macs)
    return rows


def conv_gflop(rows: list[dict]) -> float:
    """GFLOP of the paper step's convolutions, nominal MACs (no zero taps, no padding): each layer and
    pass timed here once, times the encoders or decoders that run it."""
    work = {(row["layer"], row["pass_"], row["frames"]): row["seconds"] * row["gflops"] for row in rows}
    return sum(gflop * (ENCODERS if layer.startswith("enc") else DECODERS) for (layer, _, _), gflop in work.items())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--dtypes", default="float32,bfloat16", help="comma list of compute dtypes")
    parser.add_argument("--backends", default="xla,onednn", help="comma list of conv backends")
    parser.add_argument("--frames", type=int, default=352, help="frames with gradients (32 windows × 11)")
    parser.add_argument("--sac-frames", type=int, default=2464, help="forward-only encoder frames (224 × 11)")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--compare", action="store_true",
                        help="also time XLA's plain lowering of each layer and the lowerings tried")
    parser.add_argument("--layers", default="", help="comma list of layer-name prefixes, e.g. enc1,dec4")
    parser.add_argument("--step", action="store_true", help="time the whole train step before/after instead")
    parser.add_argument("--steps", type=int, default=3, help="timed steps per variant with --step")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    if args.step:
        print(f"jax {jax.__version__}; {onednn.status()}")
        result = step_rows(args.steps)
        if args.json:
            with open(args.json, "w") as file:
                json.dump(dict(result, jax=jax.__version__, onednn=onednn.status(), config="paper",
                               conv_backend="onednn", compute_dtype="float32"), file, indent=2)
        return
    dtypes = [networks.compute_dtype(name) for name in args.dtypes.split(",")]
    backends = tuple(networks.check_conv_backend(name) for name in args.backends.split(","))
    if "onednn" in backends and not onednn.available():
        print(f"skipping conv_backend=onednn: {onednn.status()}")
        backends = tuple(b for b in backends if b != "onednn") or ("xla",)
    print(f"jax {jax.__version__}; {onednn.status()}")
    layers = tuple(name for name in args.layers.split(",") if name)
    rows = [row for dtype in dtypes
            for row in layer_rows(args.frames, args.sac_frames, dtype, backends, args.repeats, args.compare, layers)]
    for key in sorted({(row["variant"], row["dtype"]) for row in rows if row["variant"] != "matmul"}):
        library = key[0].split(">")[0] in backends            # a networks.py variant, maybe fallen back
        total = sum(r["seconds"] for r in rows if (r["variant"], r["dtype"]) == key or
                    (library and (r["variant"], r["dtype"]) == ("matmul", key[1])))
        print(f"sum of {key[0]} {key[1]} rows{' (with the matmul rows)' if library else ''}: {total:.2f} s")
    arithmetic = {}
    if not layers:   # every layer timed: the paper step's convolutions at the machine's matmul rate
        gflop = conv_gflop(rows)
        matmul = step_bench.matmul_gflops(jnp.float32)
        arithmetic = dict(conv_gflop=gflop, matmul_gflops_per_second=matmul,
                          conv_seconds_at_matmul_rate=gflop / matmul)
        print(f"paper step's convolutions: {gflop:.1f} GFLOP of nominal MACs (x{ENCODERS} encoders, x{DECODERS} "
              f"decoders), {gflop / matmul:.2f} s at this run's fp32 matmul rate ({matmul:.1f} GFLOP/s)")
    if args.json:
        with open(args.json, "w") as file:
            json.dump(dict(rows=rows, **arithmetic, jax=jax.__version__, onednn=onednn.status()), file, indent=2)


if __name__ == "__main__":
    main()
