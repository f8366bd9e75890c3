"""Flax Linen networks: per-sensor encoders, sub-pixel decoders, Gaussian heads, twin critic, actor.

Every module takes ``dtype``: the compute dtype (``jnp.float32`` or ``jnp.bfloat16``). Parameters
are always float32; matmuls and convolutions accumulate in float32
(``preferred_element_type``); distribution parameters are returned in float32.

Lowering for XLA:CPU (same parameters and function as the plain ``nn.Conv``/``nn.ConvTranspose``
stack; ``benchmarks/profile_train_step.py`` times each layer both ways): the 4×4 VALID encoder layer
is one matmul (:class:`VectorConv`), each stride-2 transposed conv one ordinary conv plus
depth-to-space (:func:`conv_transpose_2x`); the stride-2 encoder convs stay XLA's conv, which beat
the im2col and space-to-depth forms that were measured, with the 3-channel first layer's input
zero-padded to 4 channels (:func:`encoder_conv`).

Convolution backend (``conv_backend``, same parameters and function either way): ``"xla"`` is the
lowering above; ``"onednn"`` runs the stride-2 encoder convs as oneDNN convolutions and the
decoders' stride-2 transposed convs as oneDNN deconvolutions (no zero taps; the 3-channel image
layer stays a sub-pixel conv), forward, backward-data and backward-weights of each, through XLA FFI
(:mod:`jax_interp_drive.ops.onednn`), bf16 on AVX-512 BF16 / AMX. ``"auto"`` (the default) is
``"onednn"`` where that extension loads and runs the compute dtype, ``"xla"`` otherwise, silently;
``"onednn"`` falls back to ``"xla"`` there with a warning that says why (:func:`resolve_conv_backend`).
A checkpoint trained on one backend resumes on the other.

Image sizes: ``Encoder64``/``Decoder64`` work for ``image_size = 4 · 2**k`` with ``1 <= k <= 4``
(8, 16, 32, 64). At 64 they are the paper's networks; smaller sizes use the first ``k`` stride-2
encoder layers and the last ``k`` stride-2 decoder layers of the paper's stacks.

Widths: ``channels`` of either module (the latent model's ``encoder_channels`` and
``decoder_channels``) replace the paper's channel counts layer by layer, kernel sizes unchanged
(:data:`ENCODER_CHANNELS`, :data:`DECODER_CHANNELS` are the paper's).
"""

from __future__ import annotations

import functools
import os
import warnings
from typing import Any

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from jax_interp_drive.ops import onednn

# The paper's stride-2 stacks (kernel size, output channels).
ENCODER_LAYERS = ((5, 32), (3, 64), (3, 128), (3, 256))
DECODER_LAYERS = ((3, 128), (3, 64), (3, 32), (5, 3))
# The paper's widths as config values: the encoder's stride-2 output channels, and the decoder's
# 4×4 base channels followed by its hidden stride-2 output channels (the last layer outputs the image).
ENCODER_CHANNELS = tuple(channels for _, channels in ENCODER_LAYERS)
DECODER_CHANNELS = (256,) + tuple(channels for _, channels in DECODER_LAYERS[:-1])
BASE_SIZE = 4  # spatial size of the 4×4 VALID layer at the bottom of both stacks
MIN_CONV_CHANNELS = 4  # XLA encoder convs on fewer input channels are zero-padded up to this
# oneDNN runs a stride-2 transposed conv with fewer output channels (the 3-channel image layer) faster
# as the sub-pixel conv, whose 4·C_out channels fill AVX2's 8 lanes (benchmarks/profile_train_step.py)
MIN_DECONV_CHANNELS = 8
CONV_BACKENDS = ("auto", "xla", "onednn")
FORCE_CONV_BACKEND_ENV = "JID_CONV_BACKEND"  # where set, the backend of every conv in the process

_f32_dot = functools.partial(jax.lax.dot_general, preferred_element_type=jnp.float32)
_f32_conv = functools.partial(jax.lax.conv_general_dilated, preferred_element_type=jnp.float32)


def compute_dtype(name: str) -> Any:
    """Maps a config string ("float32" | "bfloat16") to a jnp dtype."""
    dtypes = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
    if name not in dtypes:
        raise ValueError(f"compute_dtype must be one of {sorted(dtypes)}, got {name!r}")
    return dtypes[name]


def check_conv_backend(name: str) -> str:
    """Returns ``name`` if it is one of :data:`CONV_BACKENDS`; raises ValueError naming it otherwise."""
    if name not in CONV_BACKENDS:
        raise ValueError(f"conv_backend must be one of {CONV_BACKENDS}, got {name!r}")
    return name


@functools.cache
def resolve_conv_backend(name: str, dtype: Any = jnp.float32) -> str:
    """The backend that runs convs of compute ``dtype`` for config value ``name`` ("xla" | "onednn"):
    ``"auto"`` is ``"onednn"`` where the oneDNN extension loads and runs ``dtype`` (bfloat16 needs
    AVX-512 BF16 or AMX), else ``"xla"``; ``"onednn"`` becomes ``"xla"`` there with one warning
    giving the reason. ``$JID_CONV_BACKEND``, where set, replaces ``name`` for the whole process
    (same parameters either way)."""
    forced = os.environ.get(FORCE_CONV_BACKEND_ENV)
    if forced:                   # e.g. set for process actors: their act calls run single-threaded XLA
        name = forced
    if check_conv_backend(name) == "xla":
        return "xla"
    if onednn.supports(dtype):
        return "onednn"
    if name == "onednn":
        reason = onednn.status() if not onednn.available() else onednn.bfloat16_status()
        warnings.warn(f"conv_backend='onednn' falls back to 'xla' for {jnp.dtype(dtype).name}: {reason}",
                      RuntimeWarning, stacklevel=2)
    return "xla"


def same_padding(size: int, kernel: int, stride: int) -> tuple[int, int]:
    """XLA's SAME (low, high) padding of one spatial axis."""
    total = max((-(-size // stride) - 1) * stride + kernel - size, 0)
    return total // 2, total - total // 2


def num_stride_layers(image_size: int) -> int:
    """Number of stride-2 layers for ``image_size = 4 · 2**k``; raises ValueError otherwise."""
    k = int(np.log2(image_size // BASE_SIZE)) if image_size >= 2 * BASE_SIZE else 0
    if not 1 <= k <= len(ENCODER_LAYERS) or BASE_SIZE * 2**k != image_size:
        raise ValueError(f"image_size must be one of 8, 16, 32, 64; got {image_size}")
    return k


def check_channels(name: str, channels: Any, length: int) -> tuple[int, ...]:
    """``channels`` as a tuple of ``length`` positive ints; raises ValueError naming ``name`` otherwise."""
    values = tuple(channels) if isinstance(channels, (tuple, list)) else ()
    if len(values) != length or not all(isinstance(c, (int, np.integer)) and c > 0 for c in values):
        raise ValueError(f"{name} must be {length} positive ints, got {channels!r}")
    return tuple(int(c) for c in values)


def _dense(features: int, dtype: Any, name: str | None = None, init_scale: float = 1.0) -> nn.Dense:
    """A Dense layer with float32 accumulation; ``init_scale`` multiplies its initial kernel
    (1.0 leaves Flax's default init bit for bit)."""
    def kernel_init(key, shape, dtype=jnp.float32):
        return init_scale * nn.linear.default_kernel_init(key, shape, dtype)
    return nn.Dense(features, dtype=dtype, dot_general=_f32_dot, name=name, kernel_init=kernel_init)


def encoder_conv(x: jax.Array, kernel: jax.Array, dtype: Any, backend: str = "auto") -> jax.Array:
    """SAME stride-2 convolution (N, H, W, C_in) x (k, k, C_in, C_out) -> (N, H/2, W/2, C_out) float32.

    On XLA, fewer than ``MIN_CONV_CHANNELS`` input channels (the RGB images) are zero-padded up to
    it, in the input and the kernel: the same result (and gradient), but XLA:CPU's convolution runs
    about twice as fast on 4 input channels as on 3 (``benchmarks/profile_train_step.py``, enc1 rows).
    """
    if resolve_conv_backend(backend, dtype) == "onednn":
        padding = tuple(same_padding(x.shape[axis], kernel.shape[axis - 1], 2) for axis in (1, 2))
        return onednn.conv2d(x, kernel, (2, 2), padding, dtype)
    missing = MIN_CONV_CHANNELS - x.shape[-1]
    if missing > 0:
        x = jnp.pad(x, ((0, 0), (0, 0), (0, 0), (0, missing)))
        kernel = jnp.pad(kernel, ((0, 0), (0, 0), (0, missing), (0, 0)))
    return _f32_conv(x.astype(dtype), kernel.astype(dtype), window_strides=(2, 2), padding="SAME",
                     dimension_numbers=("NHWC", "HWIO", "NHWC"))


class StrideConv(nn.Module):
    """``nn.Conv(features, (k, k), strides=2, padding="SAME")`` (same params) via :func:`encoder_conv`."""

    features: int
    kernel_size: int
    dtype: Any = jnp.float32
    conv_backend: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (N, H, W, C_in) -> (N, H/2, W/2, features)
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return encoder_conv(x, kernel, self.dtype, self.conv_backend) + bias


class VectorConv(nn.Module):
    """``nn.Conv(features, (H, W), padding="VALID")`` on an (N, H, W, C) input (same params), whose
    (N, 1, 1, features) output is returned as (N, features): one (N, H·W·C) × (H·W·C, features) matmul
    (XLA:CPU runs this conv ~5× slower than the matmul)."""

    features: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (N, H, W, C) -> (N, features)
        n, h, w, c = x.shape
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (h, w, c, self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        flat = x.reshape(n, h * w * c).astype(self.dtype)  # (N, H·W·C), (h, w, c) row-major as the kernel
        return jnp.dot(flat, kernel.reshape(h * w * c, self.features).astype(self.dtype),
                       preferred_element_type=jnp.float32) + bias


class Encoder64(nn.Module):
    """uint8 image (..., S, S, C) -> feature (..., feature_dim); paper conv stack, leaky_relu."""

    image_size: int = 64
    feature_dim: int = 256
    dtype: Any = jnp.float32
    conv_backend: str = "auto"  # "auto" | "xla" | "onednn"
    channels: tuple[int, ...] = ENCODER_CHANNELS  # stride-2 output channels, the paper's by default

    @nn.compact
    def __call__(self, image: jax.Array) -> jax.Array:
        if image.shape[-3:-1] != (self.image_size, self.image_size):
            raise ValueError(f"Encoder64 expects (..., {self.image_size}, {self.image_size}, C), got {image.shape}")
        lead = image.shape[:-3]
        x = image.reshape((-1,) + image.shape[-3:]).astype(self.dtype) / 255.0  # (N, S, S, C)
        channels = check_channels("encoder channels", self.channels, len(ENCODER_LAYERS))
        layers = tuple(zip((kernel for kernel, _ in ENCODER_LAYERS), channels))[: num_stride_layers(self.image_size)]
        for index, (kernel, channels) in enumerate(layers):  # names as nn.Conv's: checkpoints unchanged
            x = StrideConv(channels, kernel, self.dtype, self.conv_backend, name=f"Conv_{index}")(x)
            x = nn.leaky_relu(x).astype(self.dtype)
        x = VectorConv(self.feature_dim, self.dtype, name=f"Conv_{len(layers)}")(x)  # (N, F)
        x = nn.leaky_relu(x)
        return x.reshape(lead + (self.feature_dim,)).astype(jnp.float32)


def conv_transpose_padding(kernel: int, stride: int) -> tuple[int, int]:
    """(low, high) padding of the ``stride``-dilated input in ``lax.conv_transpose``'s SAME, whose
    output is ``stride`` times the input size."""
    total = kernel + stride - 2
    low = kernel - 1 if stride > kernel - 1 else int(np.ceil(total / 2))
    return low, total - low


def subpixel_kernel(kernel: jax.Array, stride: int = 2) -> tuple[jax.Array, tuple[int, int]]:
    """Rewrites a SAME stride-``stride`` conv-transpose kernel as one ordinary conv kernel.

    ``kernel`` is (k, k, C_in, C_out) as ``nn.ConvTranspose`` (``transpose_kernel=False``) holds
    it. Output phase ``r`` of ``y[s·q + r] = Σ_d x[q + d] · K[s·d − r + pad_a]`` becomes output
    channel block ``r`` of an ordinary correlation over offsets ``d ∈ [d_lo, d_hi]``. Returns the
    (D, D, C_in, s·s·C_out) kernel, channels ordered (r_h, r_w, C_out), and the (low, high)
    spatial padding ``(−d_lo, d_hi)`` of that correlation.
    """
    k = kernel.shape[0]
    pad_a, _ = conv_transpose_padding(k, stride)
    d_lo = -((pad_a) // stride)
    d_hi = (k - 1 + stride - 1 - pad_a) // stride
    offsets = np.arange(d_lo, d_hi + 1)  # (D,)
    taps = stride * offsets[:, None] - np.arange(stride)[None, :] + pad_a  # (D, s): tap per offset, phase
    valid = (taps >= 0) & (taps < k)
    taps = np.clip(taps, 0, k - 1)
    # (D, s, D, s, C_in, C_out): kernel tap for (offset_h, phase_h, offset_w, phase_w)
    gathered = kernel[taps[:, :, None, None], taps[None, None, :, :]]
    mask = (valid[:, :, None, None] & valid[None, None, :, :]).astype(kernel.dtype)
    gathered = gathered * mask[..., None, None]
    D, c_in, c_out = len(offsets), kernel.shape[2], kernel.shape[3]
    combined = gathered.transpose(0, 2, 4, 1, 3, 5).reshape(D, D, c_in, stride * stride * c_out)
    return combined, (-d_lo, d_hi)


def depth_to_space(x: jax.Array, stride: int = 2) -> jax.Array:
    """(N, H, W, s·s·C) with channels ordered (r_h, r_w, C) -> (N, s·H, s·W, C)."""
    n, h, w, c = x.shape
    c_out = c // (stride * stride)
    x = x.reshape(n, h, w, stride, stride, c_out).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(n, h * stride, w * stride, c_out)


def conv_transpose_2x(x: jax.Array, kernel: jax.Array, dtype: Any, backend: str = "auto") -> jax.Array:
    """SAME stride-2 conv-transpose (N, H, W, C_in) x (k, k, C_in, C_out) -> (N, 2H, 2W, C_out) float32.

    On oneDNN with at least :data:`MIN_DECONV_CHANNELS` output channels: its deconvolution with the
    kernel flipped (``nn.ConvTranspose`` correlates the dilated input, a deconvolution scatters),
    cropped by ``k − 1 −`` lax's padding. Otherwise one ordinary convolution (oneDNN's or XLA's)
    with the :func:`subpixel_kernel` followed by depth-to-space.
    """
    onednn_backend = resolve_conv_backend(backend, dtype) == "onednn"
    if onednn_backend and kernel.shape[-1] >= MIN_DECONV_CHANNELS:
        crop = tuple(kernel.shape[0] - 1 - pad for pad in conv_transpose_padding(kernel.shape[0], 2))
        return onednn.conv2d_transpose(x, kernel[::-1, ::-1], (2, 2), (crop, crop), dtype)
    combined, (low, high) = subpixel_kernel(kernel)
    if onednn_backend:
        return depth_to_space(onednn.conv2d(x, combined, (1, 1), ((low, high), (low, high)), dtype))
    y = _f32_conv(x.astype(dtype), combined.astype(dtype), window_strides=(1, 1),
                  padding=((low, high), (low, high)), dimension_numbers=("NHWC", "HWIO", "NHWC"))
    return depth_to_space(y)


class SubPixelConvTranspose(nn.Module):
    """Exactly ``nn.ConvTranspose(features, (k, k), strides=2, padding="SAME")`` (same params), via
    :func:`conv_transpose_2x`: a oneDNN deconvolution, or on XLA one ordinary convolution followed by
    depth-to-space (fast on XLA:CPU)."""

    features: int
    kernel_size: int
    dtype: Any = jnp.float32
    conv_backend: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (N, H, W, C_in) -> (N, 2H, 2W, features)
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        return conv_transpose_2x(x, kernel, self.dtype, self.conv_backend) + bias  # float32


class VectorConvTranspose(nn.Module):
    """Exactly ``nn.ConvTranspose(features, (k, k), padding="VALID")`` on a 1×1 input, i.e. a
    vector (..., C_in) -> (N, k, k, features), computed as one matmul."""

    features: int
    kernel_size: int
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:  # (N, C_in) -> (N, k, k, features)
        k = self.kernel_size
        kernel = self.param("kernel", nn.initializers.lecun_normal(), (k, k, x.shape[-1], self.features))
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,))
        flipped = kernel[::-1, ::-1].astype(self.dtype)  # a 1×1 input sees the kernel reversed
        y = jnp.einsum("nc,hwcf->nhwf", x.astype(self.dtype), flipped, preferred_element_type=jnp.float32)
        return y + bias


class Decoder64(nn.Module):
    """Latent (..., z) -> image mean (..., S, S, 3) float32 (unbounded; the likelihood's loc)."""

    image_size: int = 64
    channels: int = 3                 # of the output image
    dtype: Any = jnp.float32
    conv_backend: str = "auto"  # "auto" | "xla" | "onednn"
    widths: tuple[int, ...] = DECODER_CHANNELS  # 4×4 base, then hidden stride-2 outputs (paper's default)

    @nn.compact
    def __call__(self, latent: jax.Array) -> jax.Array:
        widths = check_channels("decoder channels", self.widths, len(DECODER_LAYERS))
        lead = latent.shape[:-1]
        x = latent.reshape(-1, latent.shape[-1])  # (N, z)
        x = VectorConvTranspose(widths[0], BASE_SIZE, dtype=self.dtype)(x)  # (N, 4, 4, base)
        outputs = widths[1:] + (self.channels,)
        layers = tuple(zip((kernel for kernel, _ in DECODER_LAYERS), outputs))
        layers = layers[len(layers) - num_stride_layers(self.image_size):]
        for kernel, channels in layers:
            x = nn.leaky_relu(x).astype(self.dtype)
            x = SubPixelConvTranspose(channels, kernel, self.dtype, self.conv_backend)(x)
        return x.reshape(lead + x.shape[1:]).astype(jnp.float32)


class MeasurementEncoder(nn.Module):
    """float32 measurement vector (..., M) -> feature (..., feature_dim): Dense → Dense (leaky_relu),
    added to the image features (a speedometer beside the cameras)."""

    feature_dim: int = 256
    hidden_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        x = nn.leaky_relu(_dense(self.hidden_dim, self.dtype)(x.astype(self.dtype))).astype(self.dtype)
        return nn.leaky_relu(_dense(self.feature_dim, self.dtype)(x)).astype(jnp.float32)


class MeasurementDecoder(nn.Module):
    """Latent (..., z) -> measurement mean (..., size) float32: Dense (leaky_relu) → Dense."""

    size: int
    hidden_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, latent: jax.Array) -> jax.Array:
        x = nn.leaky_relu(_dense(self.hidden_dim, self.dtype)(latent.astype(self.dtype))).astype(self.dtype)
        return _dense(self.size, self.dtype)(x).astype(jnp.float32)


class GaussianHead(nn.Module):
    """x (..., in) -> (mean, std) each (..., size): Dense → Dense (leaky_relu) → 2·size;
    std = softplus + 1e-5."""

    size: int
    hidden_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        x = x.astype(self.dtype)
        for _ in range(2):
            x = nn.leaky_relu(_dense(self.hidden_dim, self.dtype)(x)).astype(self.dtype)
        out = _dense(2 * self.size, self.dtype)(x).astype(jnp.float32)
        mean, raw_std = jnp.split(out, 2, axis=-1)
        return mean, jax.nn.softplus(raw_std) + 1e-5


class Critic(nn.Module):
    """Q(z, a): concat → Dense → Dense (relu) → 1; returns (...,)."""

    hidden_dim: int = 256
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, latent: jax.Array, action: jax.Array) -> jax.Array:
        x = jnp.concatenate([latent, action], axis=-1).astype(self.dtype)
        for _ in range(2):
            x = nn.relu(_dense(self.hidden_dim, self.dtype)(x)).astype(self.dtype)
        return _dense(1, self.dtype)(x).astype(jnp.float32)[..., 0]


class TwinCritic(nn.Module):
    """An ensemble of ``num_critics`` independent critics: (z, a) -> Q (num_critics, ...)."""

    hidden_dim: int = 256
    num_critics: int = 2
    dtype: Any = jnp.float32

    @nn.compact
    def __call__(self, latent: jax.Array, action: jax.Array) -> jax.Array:
        ensemble = nn.vmap(Critic, variable_axes={"params": 0}, split_rngs={"params": True},
                           in_axes=None, out_axes=0, axis_size=self.num_critics)
        return ensemble(self.hidden_dim, self.dtype)(latent, action)


def tanh_gaussian(mean: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """Tanh-squashed diagonal Gaussian over the last axis."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), 1))


class Actor(nn.Module):
    """z (..., z) -> tanh-squashed Gaussian policy (state-dependent, clipped log-std).

    ``output_scale`` multiplies the initial weights of the last layer (1: Flax's default init;
    0: the fresh policy is tanh N(0, 1) in every state, whatever the input's scale).
    """

    action_dim: int
    hidden_dim: int = 256
    log_std_min: float = -20.0
    log_std_max: float = 2.0
    dtype: Any = jnp.float32
    output_scale: float = 1.0

    @nn.compact
    def __call__(self, latent: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Returns the pre-tanh (mean, log_std), each (..., action_dim), float32."""
        x = latent.astype(self.dtype)
        for _ in range(2):
            x = nn.relu(_dense(self.hidden_dim, self.dtype)(x)).astype(self.dtype)
        out = _dense(2 * self.action_dim, self.dtype, init_scale=self.output_scale)(x).astype(jnp.float32)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)

