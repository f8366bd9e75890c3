"""Where the paper-config train step spends its time: each layer timed alone at the paper shapes.

Rows: every encoder and decoder layer, forward+backward on the model batch (32 windows × 11 steps
= 352 frames; gradients w.r.t. parameters and, except for the first layer, the input) and, for the
encoder, forward only on the SAC remainder (224 × 11 = 2464 frames). Each layer runs as the
library computes it (``networks.py``) with each conv backend ("xla", "onednn"; variant names) and
each compute dtype asked for, and, with ``--compare``, as XLA's plain
``lax.conv_general_dilated`` / ``conv_transpose`` of the same function and, for the stride-2
encoder layers, the lowerings tried (im2col + dot, space-to-depth), so before/after come from one run. Times are medians; GFLOP/s counts the nominal MACs of the layer (2 FLOPs each).

    python benchmarks/profile_train_step.py [--dtypes float32,bfloat16] [--backends xla,onednn] [--frames 352]
        [--layers enc1,dec4] [--compare] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import jax
import jax.numpy as jnp

from jax_interp_drive import networks
from jax_interp_drive.ops import onednn

ENC_SHAPES = ((64, 3, 5, 32), (32, 32, 3, 64), (16, 64, 3, 128), (8, 128, 3, 256))  # (H_in, C_in, k, C_out)
DEC_SHAPES = ((4, 256, 3, 128), (8, 128, 3, 64), (16, 64, 3, 32), (32, 32, 5, 3))  # stride-2 transposed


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
        variants = ours + ([("plain", lambda x, w: plain_conv_transpose(x, w, dtype))]
                                          if compare else [])
        for variant, apply in variants:
            add(name, variant, apply, x, kernel, macs)
    return rows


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
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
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
    if args.json:
        with open(args.json, "w") as file:
            json.dump(dict(rows=rows, jax=jax.__version__, onednn=onednn.status()), file, indent=2)


if __name__ == "__main__":
    main()
