"""The sequential latent model (SLAC two-level): posterior filtering, prior rollout, ELBO.

Latent z = concat(z1, z2). Generative model: p(z1_1) = N(0, I); p(z2_1 | z1_1);
p(z1_{t+1} | z2_t, a_{t+1}); p(z2_{t+1} | z1_{t+1}, z2_t, a_{t+1}); p(x_t | z_t) per
reconstructed image. Inference: q(z1_1 | f_1); q(z1_{t+1} | f_{t+1}, z2_t, a_{t+1}); q(z2) is
p(z2)'s network, so KL2 = 0. With the step convention (CONTRIBUTING.md), ``action[t]`` is the
action that led to step ``t``, i.e. the one used for the transition into ``t``.

Everything here is a pure function of ``(params, config, arrays, key)``, usable inside a caller's
own ``jit``/``grad``/``vmap``. Time is unrolled with ``jax.lax.scan``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np

from jax_interp_drive.networks import (DECODER_CHANNELS, DECODER_LAYERS, ENCODER_CHANNELS, ENCODER_LAYERS, Decoder64,
                                       Encoder64, GaussianHead, MeasurementDecoder, MeasurementEncoder,
                                       check_channels, check_conv_backend, compute_dtype)
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.mask_metrics import CLASSES, MASK, pixel_classes

IMAGE_CHANNELS = 3  # every reconstructed image is (S, S, 3)


def default_config() -> ml_collections.ConfigDict:
    """The paper's latent-model settings (proposed variant)."""
    return ml_collections.ConfigDict(dict(
        inputs=("camera", "lidar"),
        # False: each of ``inputs`` has its own encoder and their features are summed (the paper).
        # True: one encoder reads the inputs stacked along channels (one conv stack, not one per
        # sensor; its parameters under ``encoders[fused_encoder_name(config)]``).
        fuse_inputs=False,
        reconstruct=SENSOR_NAMES,
        image_size=64,
        z1_dim=32,
        z2_dim=256,
        feature_dim=256,
        hidden_dim=256,
        # Conv widths (kernel sizes are the paper's): the encoder's stride-2 output channels, and
        # the decoder's 4×4 base channels then its hidden stride-2 outputs; images smaller than 64
        # use the first encoder / last decoder layers (networks.py).
        encoder_channels=ENCODER_CHANNELS,
        decoder_channels=DECODER_CHANNELS,
        # Frames of each window whose images the ELBO reconstructs: 0 = all (the paper); k > 0 =
        # k frames drawn at random per window, their log-likelihood scaled by T / k (unbiased).
        decode_frames=0,
        likelihood_std=float(np.sqrt(0.1)),
        # Float32 vector observations (e.g. ("speed",), the env's `measurements`) encoded beside the
        # images and reconstructed with `measurement_std`; the paper uses none.
        measurements=(),
        measurement_std=0.1,
        compute_dtype="float32",
        conv_backend="auto",  # "auto" (oneDNN where it loads, else XLA) | "xla" | "onednn"
        # Levers for small mask classes; the defaults are the paper's ELBO exactly. The bird-eye
        # log-density of each pixel is weighted by its TRUE class (mask_metrics.CLASSES).
        mask_class_weights={name: 1.0 for name in CLASSES},
        # The lidar's log-density on the pixels where the TRUE bird-eye mask shows a vehicle (the
        # two images share the ego-centred grid), weighted by this; needs the mask in the batch.
        lidar_vehicle_weight=1.0,
        # KL balancing and free nats as in DreamerV3: the KL term's value is max(KL, free_nats) per
        # step; its gradient reaches the prior through KL(sg(q) ‖ p) weighted 2·kl_balance and the
        # posterior through KL(q ‖ sg(p)) weighted 2·(1 − kl_balance), each clipped at free_nats
        # (0.5 and 0: the plain KL; DreamerV3's β_dyn 0.5 / β_rep 0.1 is kl_balance = 5/6).
        kl_balance=0.5,
        free_nats=0.0,
    ))


def check_config(config: ml_collections.ConfigDict) -> None:
    """Raises ValueError naming a bad ``inputs``/``reconstruct`` entry, dtype or conv backend."""
    for field in ("inputs", "reconstruct"):
        names = tuple(config[field])
        if not names:
            raise ValueError(f"config.{field} must name at least one of {SENSOR_NAMES}")
        unknown = [name for name in names if name not in SENSOR_NAMES]
        if unknown:
            raise ValueError(f"config.{field} has unknown image names {unknown}; known: {SENSOR_NAMES}")
    images = [name for name in config.measurements if name in SENSOR_NAMES]
    if images:
        raise ValueError(f"config.measurements names images {images}; put them in config.inputs")
    if not config.measurement_std > 0:
        raise ValueError(f"config.measurement_std must be > 0, got {config.measurement_std}")
    compute_dtype(config.compute_dtype)
    check_conv_backend(config.conv_backend)
    check_channels("config.encoder_channels", config.encoder_channels, len(ENCODER_LAYERS))
    check_channels("config.decoder_channels", config.decoder_channels, len(DECODER_LAYERS))
    if not isinstance(config.decode_frames, int) or config.decode_frames < 0:
        raise ValueError(f"config.decode_frames must be an int >= 0 (0: every frame), got {config.decode_frames!r}")
    weights = dict(config.mask_class_weights)
    if set(weights) != set(CLASSES) or not all(w >= 0 for w in weights.values()):
        raise ValueError(f"config.mask_class_weights must give a weight >= 0 to each of {CLASSES}, got {weights}")
    if not config.lidar_vehicle_weight >= 0:
        raise ValueError(f"config.lidar_vehicle_weight must be >= 0, got {config.lidar_vehicle_weight}")
    if config.lidar_vehicle_weight != 1.0 and not ("lidar" in config.reconstruct and MASK in
                                                   (*config.inputs, *config.reconstruct)):
        raise ValueError("config.lidar_vehicle_weight != 1 needs 'lidar' in config.reconstruct and the "
                         f"mask '{MASK}' in config.inputs or config.reconstruct")
    if not 0.0 <= config.kl_balance <= 1.0:
        raise ValueError(f"config.kl_balance must lie in [0, 1], got {config.kl_balance}")
    if not config.free_nats >= 0:
        raise ValueError(f"config.free_nats must be >= 0, got {config.free_nats}")


class Modules(NamedTuple):
    """The Linen modules of the latent model (stateless; params live in a separate dict)."""

    encoder: Encoder64
    decoder: Decoder64
    z1_post_first: GaussianHead  # q(z1_1 | f_1)
    z1_post: GaussianHead  # q(z1_{t+1} | f_{t+1}, z2_t, a)
    z1_prior: GaussianHead  # p(z1_{t+1} | z2_t, a)
    z2_first: GaussianHead  # p(z2_1 | z1_1) = q(z2_1 | ·)
    z2_prior: GaussianHead  # p(z2_{t+1} | z1_{t+1}, z2_t, a) = q(z2_{t+1} | ·)
    measurement_encoder: MeasurementEncoder  # measurement (..., M) -> (..., F), one per name


def modules(config: ml_collections.ConfigDict) -> Modules:
    """Builds the modules for ``config`` (cheap: Linen modules are dataclasses)."""
    dtype = compute_dtype(config.compute_dtype)
    z1_head = GaussianHead(config.z1_dim, config.hidden_dim, dtype)
    z2_head = GaussianHead(config.z2_dim, config.hidden_dim, dtype)
    return Modules(
        encoder=Encoder64(config.image_size, config.feature_dim, dtype, config.conv_backend,
                          tuple(config.encoder_channels)),
        decoder=Decoder64(config.image_size, IMAGE_CHANNELS, dtype, config.conv_backend,
                          tuple(config.decoder_channels)),
        z1_post_first=z1_head, z1_post=z1_head, z1_prior=z1_head, z2_first=z2_head, z2_prior=z2_head,
        measurement_encoder=MeasurementEncoder(config.feature_dim, config.hidden_dim, dtype),
    )


def measurement_decoder(config: ml_collections.ConfigDict, size: int) -> MeasurementDecoder:
    """The decoder of one ``size``-vector measurement."""
    return MeasurementDecoder(size, config.hidden_dim, compute_dtype(config.compute_dtype))


def fused_encoder_name(config: ml_collections.ConfigDict) -> str:
    """The key of the one encoder of ``fuse_inputs``: the inputs' names joined, e.g. "camera+lidar"."""
    return "+".join(config.inputs)


def latent_dim(config: ml_collections.ConfigDict) -> int:
    return config.z1_dim + config.z2_dim


def init_params(key: jax.Array, config: ml_collections.ConfigDict,
                observation_spec: Mapping[str, tuple[int, int, int]], action_dim: int) -> dict:
    """Initial parameters: {"encoders": {name}, "decoders": {name}, and the five Gaussian heads},
    plus {"measurement_encoders": {name}, "measurement_decoders": {name}} where the config has
    measurements (``observation_spec[name]`` = (M,))."""
    check_config(config)
    m = modules(config)
    keys = iter(jax.random.split(key, 5 + len(config.inputs) + len(config.reconstruct) + 2 * len(config.measurements)))
    z1, z2 = jnp.zeros((1, config.z1_dim)), jnp.zeros((1, config.z2_dim))
    feature, action = jnp.zeros((1, config.feature_dim)), jnp.zeros((1, action_dim))
    if config.fuse_inputs:
        shapes = [tuple(observation_spec[name]) for name in config.inputs]
        if len({shape[:-1] for shape in shapes}) != 1:
            raise ValueError(f"config.fuse_inputs stacks {tuple(config.inputs)} along channels: their images must "
                             f"share (H, W), got {shapes}")
        stacked = shapes[0][:-1] + (sum(shape[-1] for shape in shapes),)
        encoders = {fused_encoder_name(config): m.encoder.init(next(keys), jnp.zeros((1,) + stacked, jnp.uint8))}
    else:
        encoders = {name: m.encoder.init(next(keys), jnp.zeros((1,) + tuple(observation_spec[name]), jnp.uint8))
                    for name in config.inputs}
    params = {
        "encoders": encoders,
        "decoders": {name: m.decoder.init(next(keys), jnp.zeros((1, latent_dim(config))))
                     for name in config.reconstruct},
        "z1_post_first": m.z1_post_first.init(next(keys), feature),
        "z1_post": m.z1_post.init(next(keys), jnp.concatenate([feature, z2, action], -1)),
        "z1_prior": m.z1_prior.init(next(keys), jnp.concatenate([z2, action], -1)),
        "z2_first": m.z2_first.init(next(keys), z1),
        "z2_prior": m.z2_prior.init(next(keys), jnp.concatenate([z1, z2, action], -1)),
    }
    if config.measurements:
        latent = jnp.zeros((1, latent_dim(config)))
        params["measurement_encoders"] = {
            name: m.measurement_encoder.init(next(keys), jnp.zeros((1,) + tuple(observation_spec[name])))
            for name in config.measurements}
        params["measurement_decoders"] = {
            name: measurement_decoder(config, observation_spec[name][-1]).init(next(keys), latent)
            for name in config.measurements}
    return params


def encode(params: dict, config: ml_collections.ConfigDict, observation: Mapping[str, jax.Array]) -> jax.Array:
    """Σ over ``config.inputs`` of the per-sensor features, uint8 (..., S, S, C) -> (..., feature_dim)
    (with ``fuse_inputs``, one encoder's feature of the inputs stacked along channels), plus Σ over
    ``config.measurements`` of theirs, float32 (..., M) -> (..., feature_dim)."""
    m = modules(config)
    if config.fuse_inputs:
        stacked = jnp.concatenate([observation[name] for name in config.inputs], axis=-1)  # (..., S, S, ΣC)
        feature = m.encoder.apply(params["encoders"][fused_encoder_name(config)], stacked)
    else:
        feature = sum(m.encoder.apply(params["encoders"][name], observation[name]) for name in config.inputs)
    for name in config.measurements:
        feature = feature + m.measurement_encoder.apply(params["measurement_encoders"][name], observation[name])
    return feature


def decode(params: dict, config: ml_collections.ConfigDict, latent: jax.Array) -> dict[str, jax.Array]:
    """Latent (..., z) -> {name: image mean (..., S, S, 3) float32} for ``config.reconstruct``."""
    decoder = modules(config).decoder
    return {name: decoder.apply(params["decoders"][name], latent) for name in config.reconstruct}


def kl_diag_normal(mean_q: jax.Array, std_q: jax.Array, mean_p: jax.Array, std_p: jax.Array) -> jax.Array:
    """KL(N(mean_q, std_q²) ‖ N(mean_p, std_p²)) summed over the last axis -> (...)."""
    var_ratio = (std_q / std_p) ** 2
    return 0.5 * jnp.sum(var_ratio + ((mean_q - mean_p) / std_p) ** 2 - 1.0 - jnp.log(var_ratio), axis=-1)


def normal_log_likelihood(x: jax.Array, loc: jax.Array, std: float, event_ndims: int = 3) -> jax.Array:
    """Σ over the last ``event_ndims`` axes of log N(x; loc, std²): images (..., H, W, C) -> (...)
    (``event_ndims=1``: vectors (..., M) -> (...))."""
    log_density = -0.5 * ((x - loc) / std) ** 2 - np.log(std) - 0.5 * np.log(2.0 * np.pi)
    return jnp.sum(log_density, axis=tuple(range(-event_ndims, 0)))


def filter_step(params: dict, config: ml_collections.ConfigDict, prev_latent: jax.Array, action: jax.Array,
                feature: jax.Array, is_first: jax.Array, key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """One posterior step, broadcasting over leading axes.

    prev_latent (..., z) (ignored where is_first), action (..., A) (the action into this step),
    feature (..., F), is_first (...) bool. Returns the sampled latent (..., z) and z1's posterior
    and prior parameters {"post_mean", "post_std", "prior_mean", "prior_std"} each (..., z1).
    """
    m = modules(config)
    z2_prev = prev_latent[..., config.z1_dim:]  # (..., z2)
    first = jnp.asarray(is_first, bool)[..., None]  # (..., 1)
    key_z1, key_z2 = jax.random.split(key)

    post_mean_first, post_std_first = m.z1_post_first.apply(params["z1_post_first"], feature)
    post_mean_next, post_std_next = m.z1_post.apply(
        params["z1_post"], jnp.concatenate([feature, z2_prev, action], -1))
    prior_mean_next, prior_std_next = m.z1_prior.apply(params["z1_prior"], jnp.concatenate([z2_prev, action], -1))
    post_mean = jnp.where(first, post_mean_first, post_mean_next)  # (..., z1)
    post_std = jnp.where(first, post_std_first, post_std_next)
    prior_mean = jnp.where(first, 0.0, prior_mean_next)
    prior_std = jnp.where(first, 1.0, prior_std_next)
    z1 = post_mean + post_std * jax.random.normal(key_z1, post_mean.shape)

    z2_mean_first, z2_std_first = m.z2_first.apply(params["z2_first"], z1)
    z2_mean_next, z2_std_next = m.z2_prior.apply(params["z2_prior"], jnp.concatenate([z1, z2_prev, action], -1))
    z2_mean = jnp.where(first, z2_mean_first, z2_mean_next)  # (..., z2)
    z2_std = jnp.where(first, z2_std_first, z2_std_next)
    z2 = z2_mean + z2_std * jax.random.normal(key_z2, z2_mean.shape)
    stats = dict(post_mean=post_mean, post_std=post_std, prior_mean=prior_mean, prior_std=prior_std)
    return jnp.concatenate([z1, z2], -1), stats


def _dense(layer: Mapping[str, jax.Array], x: jax.Array, dtype) -> jax.Array:
    """A Dense layer's ``{"kernel", "bias"}`` on x (..., in) -> (..., out) float32, as networks.py's."""
    return jnp.dot(x.astype(dtype), layer["kernel"].astype(dtype), preferred_element_type=jnp.float32) + layer["bias"]


def _head_after_first(head: Mapping[str, dict], hidden: jax.Array, dtype) -> tuple[jax.Array, jax.Array]:
    """A :class:`GaussianHead` given its first Dense's output (..., hidden) -> (mean, std) (..., size)."""
    x = jax.nn.leaky_relu(hidden).astype(dtype)
    x = jax.nn.leaky_relu(_dense(head["Dense_1"], x, dtype)).astype(dtype)
    mean, raw_std = jnp.split(_dense(head["Dense_2"], x, dtype).astype(jnp.float32), 2, axis=-1)
    return mean, jax.nn.softplus(raw_std) + 1e-5


def posterior(params: dict, config: ml_collections.ConfigDict, features: jax.Array, actions: jax.Array,
              is_first: jax.Array, key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Filters a window: features (B, T, F), actions (B, T, A), is_first (B, T) bool.

    Step 0 of every window is treated as a first step. Returns latents (B, T, z) and the z1
    statistics of :func:`filter_step`, each (B, T, z1): a scan of :func:`filter_step` (same keys,
    same function), with fewer sequential ops: q(z1_1 | f) and the first layers' feature and action
    terms are computed for all steps at once before the scan, and per step the first layers that
    read z2_{t-1} (of q(z1), p(z1), p(z2)) are one matmul, those that read z1_t (p(z2_1), p(z2)) another.
    """
    batch, steps = features.shape[:2]
    dtype = compute_dtype(config.compute_dtype)
    z1_dim, z2_dim, feature_dim = config.z1_dim, config.z2_dim, features.shape[-1]
    is_first = jnp.asarray(is_first, bool).at[:, 0].set(True)
    keys = jax.random.split(key, steps)
    heads = {name: params[name]["params"] for name in ("z1_post", "z1_prior", "z2_first", "z2_prior")}
    post, prior, z2_prior = (heads[name]["Dense_0"] for name in ("z1_post", "z1_prior", "z2_prior"))
    hidden = post["kernel"].shape[-1]
    # Rows of each first-layer kernel per input: q(z1): (f, z2, a); p(z1): (z2, a); p(z2): (z1, z2, a).
    feature_rows, action_rows = slice(0, feature_dim), slice(feature_dim + z2_dim, None)
    from_z2 = jnp.concatenate([post["kernel"][feature_dim:feature_dim + z2_dim], prior["kernel"][:z2_dim],
                               z2_prior["kernel"][z1_dim:z1_dim + z2_dim]], axis=1)  # (z2, 3H)
    from_z1 = jnp.concatenate([heads["z2_first"]["Dense_0"]["kernel"], z2_prior["kernel"][:z1_dim]], axis=1)  # (z1, 2H)
    z1_bias = jnp.concatenate([heads["z2_first"]["Dense_0"]["bias"], jnp.zeros((hidden,))])  # (2H,)
    dense = lambda kernel, bias, x: _dense(dict(kernel=kernel, bias=bias), x, dtype)
    first_mean, first_std = modules(config).z1_post_first.apply(params["z1_post_first"], features)  # (B, T, z1)
    post_in = dense(post["kernel"][feature_rows], post["bias"], features) + dense(
        post["kernel"][action_rows], 0.0, actions)  # (B, T, H)
    prior_in = dense(prior["kernel"][z2_dim:], prior["bias"], actions)  # (B, T, H)
    z2_in = dense(z2_prior["kernel"][z1_dim + z2_dim:], z2_prior["bias"], actions)  # (B, T, H)

    def step(prev_latent, inputs):
        first_mean, first_std, post_in, prior_in, z2_in, first, step_key = inputs
        first = first[:, None]  # (B, 1)
        key_z1, key_z2 = jax.random.split(step_key)
        h_post, h_prior, h_z2 = jnp.split(dense(from_z2, 0.0, prev_latent[:, z1_dim:]), 3, axis=-1)  # (B, H) each
        post_mean_next, post_std_next = _head_after_first(heads["z1_post"], post_in + h_post, dtype)
        prior_mean_next, prior_std_next = _head_after_first(heads["z1_prior"], prior_in + h_prior, dtype)
        post_mean = jnp.where(first, first_mean, post_mean_next)  # (B, z1)
        post_std = jnp.where(first, first_std, post_std_next)
        prior_mean = jnp.where(first, 0.0, prior_mean_next)
        prior_std = jnp.where(first, 1.0, prior_std_next)
        z1 = post_mean + post_std * jax.random.normal(key_z1, post_mean.shape)
        g_first, g_next = jnp.split(dense(from_z1, z1_bias, z1), 2, axis=-1)  # (B, H) each
        z2_mean_first, z2_std_first = _head_after_first(heads["z2_first"], g_first, dtype)
        z2_mean_next, z2_std_next = _head_after_first(heads["z2_prior"], g_next + z2_in + h_z2, dtype)
        z2_mean = jnp.where(first, z2_mean_first, z2_mean_next)  # (B, z2)
        z2_std = jnp.where(first, z2_std_first, z2_std_next)
        z2 = z2_mean + z2_std * jax.random.normal(key_z2, z2_mean.shape)
        latent = jnp.concatenate([z1, z2], -1)
        return latent, (latent, dict(post_mean=post_mean, post_std=post_std, prior_mean=prior_mean,
                                     prior_std=prior_std))

    init = jnp.zeros((batch, latent_dim(config)), jnp.float32)
    time_major = jax.tree.map(lambda x: x.swapaxes(0, 1), (first_mean, first_std, post_in, prior_in, z2_in, is_first))
    _, (latents, stats) = jax.lax.scan(step, init, time_major + (keys,))
    return latents.swapaxes(0, 1), jax.tree.map(lambda x: x.swapaxes(0, 1), stats)


def prior_rollout(params: dict, config: ml_collections.ConfigDict, latent: jax.Array, actions: jax.Array,
                  key: jax.Array) -> jax.Array:
    """Open-loop imagination: latent (..., z), actions (..., H, A) -> latents (..., H, z).

    ``actions[..., h, :]`` leads from latent h−1 (h = 0: the given latent) to output latent h.
    """
    m = modules(config)
    horizon = actions.shape[-2]
    keys = jax.random.split(key, horizon)

    def step(prev_latent, inputs):
        action, step_key = inputs
        key_z1, key_z2 = jax.random.split(step_key)
        z2_prev = prev_latent[..., config.z1_dim:]
        z1_mean, z1_std = m.z1_prior.apply(params["z1_prior"], jnp.concatenate([z2_prev, action], -1))
        z1 = z1_mean + z1_std * jax.random.normal(key_z1, z1_mean.shape)
        z2_mean, z2_std = m.z2_prior.apply(params["z2_prior"], jnp.concatenate([z1, z2_prev, action], -1))
        z2 = z2_mean + z2_std * jax.random.normal(key_z2, z2_mean.shape)
        latent = jnp.concatenate([z1, z2], -1)
        return latent, latent

    _, latents = jax.lax.scan(step, latent, (jnp.moveaxis(actions, -2, 0), keys))  # (H, ..., z)
    return jnp.moveaxis(latents, 0, -2)


def decoded_frames(config: ml_collections.ConfigDict, batch: int, steps: int,
                   key: jax.Array) -> tuple[jax.Array | None, float]:
    """Which frames of each window the ELBO reconstructs: (None, 1.0) for all of them, else
    ``config.decode_frames`` distinct frames per window drawn uniformly, indices (B, K) int32, and
    the factor T / K that keeps the summed log-likelihood unbiased."""
    count = int(config.decode_frames)
    if count == 0 or count >= steps:
        return None, 1.0
    keys = jax.random.split(jax.random.fold_in(key, 1), batch)  # the posterior keeps using ``key``
    order = jax.vmap(lambda k: jax.random.permutation(k, steps))(keys)  # (B, T)
    return order[:, :count], steps / count


def image_log_likelihood(config: ml_collections.ConfigDict, name: str, target: jax.Array,
                         mean: jax.Array, mask: jax.Array | None = None) -> jax.Array:
    """log N(target; mean, likelihood_std²) summed over (..., S, S, 3) -> (...); for the mask, each
    pixel's log-density is weighted by ``config.mask_class_weights`` of its class in ``target``;
    for the lidar, by ``config.lidar_vehicle_weight`` where the true ``mask`` (same shape, in
    [0, 1]) shows a vehicle."""
    weights = dict(config.mask_class_weights)
    if name == MASK and any(weights[c] != 1.0 for c in CLASSES):
        weight = jnp.asarray([weights[c] for c in CLASSES], jnp.float32)[pixel_classes(target, xp=jnp)]
    elif name == "lidar" and config.lidar_vehicle_weight != 1.0:
        vehicle = pixel_classes(mask, xp=jnp) == CLASSES.index("vehicle")              # (..., S, S)
        weight = jnp.where(vehicle, jnp.float32(config.lidar_vehicle_weight), jnp.float32(1.0))
    else:
        return normal_log_likelihood(target, mean, config.likelihood_std)
    per_pixel = normal_log_likelihood(target, mean, config.likelihood_std, event_ndims=1)  # (..., S, S)
    return jnp.sum(weight * per_pixel, axis=(-2, -1))


def kl_objective(config: ml_collections.ConfigDict, stats: Mapping[str, jax.Array],
                 kl1: jax.Array) -> jax.Array:
    """The KL term the loss minimises, (B, T): ``kl1`` itself at the defaults, else DreamerV3's
    balanced KL with free nats (``default_config``)."""
    alpha, free = config.kl_balance, config.free_nats
    if alpha == 0.5 and free == 0.0:
        return kl1
    sg = jax.lax.stop_gradient
    dynamics = kl_diag_normal(sg(stats["post_mean"]), sg(stats["post_std"]), stats["prior_mean"], stats["prior_std"])
    representation = kl_diag_normal(stats["post_mean"], stats["post_std"], sg(stats["prior_mean"]),
                                    sg(stats["prior_std"]))
    if free > 0:
        dynamics, representation = jnp.maximum(dynamics, free), jnp.maximum(representation, free)
    doubled = 2.0 * alpha * dynamics + 2.0 * (1.0 - alpha) * representation  # value 2·max(KL, free)
    return doubled - 0.5 * sg(doubled)


def elbo_terms(params: dict, config: ml_collections.ConfigDict, batch: Mapping[str, jax.Array],
               key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array], jax.Array]:
    """Like :func:`elbo`, also returning the posterior latent samples (B, T, z)."""
    features = encode(params, config, batch)  # (B, T, F)
    latents, stats = posterior(params, config, features, batch["action"], batch["is_first"], key)
    kl1 = kl_diag_normal(stats["post_mean"], stats["post_std"], stats["prior_mean"], stats["prior_std"])  # (B, T)
    kl_loss = kl_objective(config, stats, kl1)  # (B, T)
    frames, scale = decoded_frames(config, latents.shape[0], latents.shape[1], key)  # (B, K) or None
    pick = (lambda x: x) if frames is None else (
        lambda x: jnp.take_along_axis(x, frames.reshape(frames.shape + (1,) * (x.ndim - 2)), axis=1))
    decoded = decode(params, config, pick(latents))  # name -> (B, K, S, S, 3)
    metrics = {}
    log_likelihood = jnp.zeros_like(kl1)  # (B, T)
    true_mask = pick(batch[MASK]).astype(jnp.float32) / 255.0 if MASK in batch else None  # (B, K, S, S, 3)
    for name, mean in decoded.items():
        target = pick(batch[name]).astype(jnp.float32) / 255.0  # (B, K, S, S, 3)
        image_ll = scale * image_log_likelihood(config, name, target, mean, true_mask)  # (B, K)
        log_likelihood = log_likelihood.at[:, : image_ll.shape[1]].add(image_ll)  # summed over time below
        metrics[f"model/log_likelihood/{name}"] = jnp.mean(jnp.sum(image_ll, axis=1))
        metrics[f"model/mse/{name}"] = jnp.mean((mean - target) ** 2)
        metrics[f"model/mae/{name}"] = jnp.mean(jnp.abs(mean - target))
    for name in config.measurements:
        target = batch[name].astype(jnp.float32)  # (B, T, M)
        mean = measurement_decoder(config, target.shape[-1]).apply(params["measurement_decoders"][name], latents)
        measurement_ll = normal_log_likelihood(target, mean, config.measurement_std, event_ndims=1)  # (B, T)
        log_likelihood = log_likelihood + measurement_ll
        metrics[f"model/log_likelihood/{name}"] = jnp.mean(jnp.sum(measurement_ll, axis=1))
        metrics[f"model/mae/{name}"] = jnp.mean(jnp.abs(mean - target))
    elbo_value = jnp.mean(jnp.sum(log_likelihood - kl1, axis=1))
    objective = elbo_value if kl_loss is kl1 else jnp.mean(jnp.sum(log_likelihood - kl_loss, axis=1))
    metrics["model/kl1"] = jnp.mean(jnp.sum(kl1, axis=1))
    metrics["model/kl2"] = jnp.zeros((), jnp.float32)  # q(z2) is p(z2)'s network
    metrics["model/elbo"] = elbo_value
    metrics["model/loss"] = -objective
    return -objective, metrics, latents


def elbo(params: dict, config: ml_collections.ConfigDict, batch: Mapping[str, jax.Array],
         key: jax.Array) -> tuple[jax.Array, dict[str, jax.Array]]:
    """Model loss −mean_B Σ_t [Σ_images log N(x | decoded, std) + Σ_measurements log N(m | decoded,
    measurement_std) − KL1_t − KL2_t] and its metrics (the mask's log-density class-weighted and
    KL1 balanced / clipped where the config's levers say so; model/elbo stays the plain ELBO).

    batch: images uint8 (B, T, S, S, C) for ``config.inputs``/``reconstruct``, measurements float32
    (B, T, M) for ``config.measurements``, ``action`` (B, T, A), ``is_first`` (B, T). Metrics (f32 scalars): model/loss, model/elbo, model/kl1,
    model/kl2 (= 0), and per image model/log_likelihood/{name}, model/mse/{name}, model/mae/{name}.
    """
    loss, metrics, _ = elbo_terms(params, config, batch, key)
    return loss, metrics

