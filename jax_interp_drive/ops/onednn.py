"""oneDNN 2-D convolutions for JAX on CPU: an XLA FFI extension (``onednn_conv.cc``) built on first use.

:func:`conv2d` is ``lax.conv_general_dilated`` for NHWC inputs and HWIO kernels (strides, explicit
padding, no dilation) with float32 accumulation and output; its gradient runs oneDNN's
backward-data and backward-weights primitives (``jax.custom_vjp``). :func:`conv2d_transpose` is
oneDNN's deconvolution (the transposed convolution, no zero taps computed), likewise with both
backward passes. With ``dtype=jnp.bfloat16`` the operands are cast to bf16 and oneDNN runs them on
AMX where the CPU has it.

The extension is compiled with the machine's C++ compiler (``$CXX``, else ``c++``/``g++``) into
``$JID_CACHE_DIR`` (default ``~/.cache/jax_interp_drive``), keyed by a hash of the source, the
compiler, jaxlib and oneDNN; later processes load the cached library. oneDNN is looked for under
``$JID_ONEDNN_ROOT``, then this Python's prefix (PyPI ``onednn`` + ``onednn-devel``, the
``onednn`` extra), then ``/usr`` (Debian ``libdnnl-dev``). :func:`available` says whether it
loaded; :func:`status` gives the oneDNN build or the reason it did not (callers fall back to XLA).
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import os
import pathlib
import shutil
import subprocess
import sys
import tempfile
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import jaxlib
import numpy as np

SOURCE = pathlib.Path(__file__).with_name("onednn_conv.cc")
TARGETS = {"forward": "JidConvForward", "backward_data": "JidConvBackwardData",
           "backward_weights": "JidConvBackwardWeights", "transposed_forward": "JidDeconvForward",
           "transposed_backward_data": "JidDeconvBackwardData",
           "transposed_backward_weights": "JidDeconvBackwardWeights"}
Padding = tuple[tuple[int, int], tuple[int, int]]


class BuildError(RuntimeError):
    """The extension could not be built or loaded; the message says why."""


def _onednn_root() -> pathlib.Path:
    """The first prefix holding oneDNN's C++ header and library."""
    candidates = [os.environ["JID_ONEDNN_ROOT"]] if os.environ.get("JID_ONEDNN_ROOT") else [sys.prefix, "/usr"]
    for root in map(pathlib.Path, candidates):
        header = root / "include" / "oneapi" / "dnnl" / "dnnl.hpp"
        if header.is_file() and _library_dir(root) is not None:
            return root
    raise BuildError(f"oneDNN not found under {candidates} (need include/oneapi/dnnl/dnnl.hpp and libdnnl.so); "
                     "install it with `pip install -e .[onednn]` or `apt-get install libdnnl-dev`, "
                     "or point JID_ONEDNN_ROOT at its prefix")


def _library_dir(root: pathlib.Path) -> pathlib.Path | None:
    for sub in ("lib", "lib64", "lib/x86_64-linux-gnu"):
        if (root / sub / "libdnnl.so").exists():
            return root / sub
    return None


def _compiler() -> str:
    name = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not name or not shutil.which(name):
        raise BuildError(f"no C++ compiler found (CXX={os.environ.get('CXX')!r}, no c++/g++ on PATH)")
    return shutil.which(name)


def _sycl_runtime(root: pathlib.Path) -> bool:
    """Whether this oneDNN runs its CPU engine through SYCL (PyPI's build) rather than OpenMP/TBB."""
    config = (root / "include" / "oneapi" / "dnnl" / "dnnl_config.h").read_text()
    return "#define DNNL_CPU_RUNTIME DNNL_RUNTIME_SYCL" in config


def build() -> pathlib.Path:
    """Compiles the extension (or finds it cached); returns the shared library's path."""
    root, compiler = _onednn_root(), _compiler()
    lib_dir = _library_dir(root)
    command = [compiler, "-O2", "-std=c++17", "-shared", "-fPIC", "-w", str(SOURCE),
               f"-I{jax.ffi.include_dir()}", f"-I{root / 'include'}", f"-L{lib_dir}",
               f"-Wl,--disable-new-dtags,-rpath,{lib_dir}", "-ldnnl"]
    key = hashlib.sha256("\0".join([SOURCE.read_text(), jaxlib.__version__, *command]).encode()).hexdigest()[:16]
    cache = pathlib.Path(os.environ.get("JID_CACHE_DIR") or pathlib.Path.home() / ".cache" / "jax_interp_drive")
    target = cache / f"onednn_conv_{key}.so"
    if target.is_file():
        return target
    cache.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=cache) as scratch:
        partial = pathlib.Path(scratch) / target.name
        result = subprocess.run(command + ["-o", str(partial)], capture_output=True, text=True)
        if result.returncode != 0:
            raise BuildError(f"compiling {SOURCE.name} failed ({' '.join(command)}):\n{result.stderr[-2000:]}")
        os.replace(partial, target)  # atomic: concurrent builders never load a half-written file
    return target


@functools.cache
def _load() -> tuple[ctypes.CDLL | None, str]:
    """(library, description) once per process; (None, reason) where it cannot be built or loaded."""
    try:
        root = _onednn_root()
        if _sycl_runtime(root):  # its CPU device is the OpenCL CPU runtime that ships beside it
            icd = _library_dir(root) / "libintelocl.so"
            if not icd.exists():
                raise BuildError(f"{root}'s oneDNN runs on SYCL but {icd} (intel-opencl-rt) is missing")
            os.environ.setdefault("OCL_ICD_FILENAMES", str(icd))
        path = build()
        library = ctypes.CDLL(str(path))
    except (BuildError, OSError) as error:
        return None, f"oneDNN extension unavailable: {error}"
    library.JidOnednnInit.restype = library.JidOnednnVersion.restype = ctypes.c_char_p
    library.JidOnednnBf16Error.restype = ctypes.c_char_p
    error = library.JidOnednnInit().decode()
    if error:
        return None, f"oneDNN extension unavailable: {error}"
    for name, symbol in TARGETS.items():
        jax.ffi.register_ffi_target(f"jid_onednn_conv_{name}", jax.ffi.pycapsule(getattr(library, symbol)),
                                    platform="cpu")
    return library, f"{library.JidOnednnVersion().decode()} ({path})"


def available() -> bool:
    """Whether the oneDNN extension is built and loaded (builds it on the first call)."""
    return _load()[0] is not None


def status() -> str:
    """The oneDNN build in use, or why the extension is unavailable."""
    return _load()[1]


@functools.cache
def bfloat16_status() -> str:
    """"" where this CPU's oneDNN runs bf16 convolutions (AVX-512 BF16 or AMX), else why not."""
    library, reason = _load()
    if library is None:
        return reason
    error = library.JidOnednnBf16Error().decode()
    return f"this CPU's oneDNN has no bfloat16 convolution ({error.split('. ')[0]})" if error else ""


def supports(dtype) -> bool:
    """Whether :func:`conv2d` and :func:`conv2d_transpose` run with operands of ``dtype`` (float32, or bfloat16 where the CPU has it)."""
    return available() and (jnp.dtype(dtype) != jnp.bfloat16 or not bfloat16_status())


def _call(name: str, out_shape: tuple[int, ...], a: jax.Array, b: jax.Array, strides: tuple[int, int],
          padding: Padding) -> jax.Array:
    if not available():
        raise RuntimeError(status())
    (top, bottom), (left, right) = padding
    call = jax.ffi.ffi_call(f"jid_onednn_conv_{name}", jax.ShapeDtypeStruct(out_shape, jnp.float32),
                            vmap_method="sequential")
    return call(a, b, stride_h=np.int64(strides[0]), stride_w=np.int64(strides[1]), pad_top=np.int64(top),
                pad_bottom=np.int64(bottom), pad_left=np.int64(left), pad_right=np.int64(right))


def output_shape(x_shape: Sequence[int], kernel_shape: Sequence[int], strides: tuple[int, int],
                 padding: Padding) -> tuple[int, int, int, int]:
    """(N, H_out, W_out, C_out) of an NHWC × HWIO convolution; raises ValueError on mismatched shapes."""
    if len(x_shape) != 4 or len(kernel_shape) != 4:
        raise ValueError(f"conv2d needs x (N, H, W, C_in) and kernel (KH, KW, C_in, C_out), "
                         f"got {tuple(x_shape)} and {tuple(kernel_shape)}")
    if x_shape[3] != kernel_shape[2]:
        raise ValueError(f"conv2d: x has {x_shape[3]} channels but the kernel expects {kernel_shape[2]}")
    spatial = [(x_shape[1 + i] + sum(padding[i]) - kernel_shape[i]) // strides[i] + 1 for i in range(2)]
    if min(spatial) < 1 or min(strides) < 1:
        raise ValueError(f"conv2d: no output for x {tuple(x_shape)}, kernel {tuple(kernel_shape)}, "
                         f"strides {strides}, padding {padding}")
    return x_shape[0], spatial[0], spatial[1], kernel_shape[3]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv2d(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Padding, dtype=jnp.float32) -> jax.Array:
    """NHWC x (N, H, W, C_in) ⋆ HWIO kernel (KH, KW, C_in, C_out) -> (N, H_out, W_out, C_out) float32.

    Operands are cast to ``dtype`` (float32 or bfloat16); ``padding`` is ((top, bottom), (left, right)).
    """
    return _forward(x, kernel, strides, padding, dtype)[0]


def _forward(x, kernel, strides, padding, dtype, transposed=False):
    shape = (transposed_output_shape if transposed else output_shape)(x.shape, kernel.shape, strides, padding)
    xc, kc = x.astype(dtype), kernel.astype(dtype)
    dtypes = (jnp.zeros((0,), x.dtype), jnp.zeros((0,), kernel.dtype))  # residuals carry arrays only
    prefix = "transposed_" if transposed else ""
    return _call(prefix + "forward", shape, xc, kc, strides, padding), (xc, kc, dtypes)


def _backward(strides, padding, dtype, residuals, grad, transposed=False):
    xc, kc, (x_like, kernel_like) = residuals
    g = grad.astype(dtype)  # (N, H_out, W_out, C_out)
    prefix = "transposed_" if transposed else ""
    dx = _call(prefix + "backward_data", xc.shape, g, kc, strides, padding)
    dk = _call(prefix + "backward_weights", kc.shape, xc, g, strides, padding)
    return dx.astype(x_like.dtype), dk.astype(kernel_like.dtype)


conv2d.defvjp(_forward, _backward)


def transposed_output_shape(x_shape: Sequence[int], kernel_shape: Sequence[int], strides: tuple[int, int],
                            padding: Padding) -> tuple[int, int, int, int]:
    """(N, H_out, W_out, C_out) of an NHWC × HWIO transposed convolution, H_out = stride · (H − 1) + KH −
    pad_top − pad_bottom; raises ValueError on mismatched shapes."""
    if len(x_shape) != 4 or len(kernel_shape) != 4:
        raise ValueError(f"conv2d_transpose needs x (N, H, W, C_in) and kernel (KH, KW, C_in, C_out), "
                         f"got {tuple(x_shape)} and {tuple(kernel_shape)}")
    if x_shape[3] != kernel_shape[2]:
        raise ValueError(f"conv2d_transpose: x has {x_shape[3]} channels but the kernel expects {kernel_shape[2]}")
    spatial = [strides[i] * (x_shape[1 + i] - 1) + kernel_shape[i] - sum(padding[i]) for i in range(2)]
    if min(spatial) < 1 or min(strides) < 1 or min(min(pair) for pair in padding) < 0:
        raise ValueError(f"conv2d_transpose: no output for x {tuple(x_shape)}, kernel {tuple(kernel_shape)}, "
                         f"strides {strides}, padding {padding}")
    return x_shape[0], spatial[0], spatial[1], kernel_shape[3]


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def conv2d_transpose(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding: Padding,
                     dtype=jnp.float32) -> jax.Array:
    """Transposed convolution (the gradient of :func:`conv2d` w.r.t. its input, with the kernel's
    in/out roles swapped): x (N, H, W, C_in), HWIO kernel (KH, KW, C_in, C_out) -> (N, H_out, W_out,
    C_out) float32, ``y[s·i − pad_low + tap] += x[i] · kernel[tap]`` per axis. ``padding`` is
    ((top, bottom), (left, right)), cropped from the full output; operands are cast to ``dtype``.
    """
    return _forward(x, kernel, strides, padding, dtype, transposed=True)[0]


conv2d_transpose.defvjp(functools.partial(_forward, transposed=True), functools.partial(_backward, transposed=True))
