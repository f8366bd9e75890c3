"""Networks: shapes, dtypes, sub-pixel decoder == ConvTranspose, actor log-prob numerics."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_interp_drive.networks import (ENCODER_LAYERS, Actor, Decoder64, Encoder64, GaussianHead,
                                       SubPixelConvTranspose, TwinCritic, VectorConvTranspose, compute_dtype,
                                       num_stride_layers, tanh_gaussian)

KEY = jax.random.PRNGKey(0)


def _perturbed(params, key):
    return jax.tree.map(lambda p: p + 0.1 * jax.random.normal(key, p.shape), params)


@pytest.mark.parametrize("kernel,height", [(3, 4), (5, 8), (4, 3)])
def test_subpixel_matches_conv_transpose(kernel, height):
    x = jax.random.normal(KEY, (2, height, height, 5))  # (N, H, W, C_in)
    reference = nn.ConvTranspose(6, (kernel, kernel), strides=(2, 2), padding="SAME")
    params = _perturbed(reference.init(KEY, x), jax.random.PRNGKey(1))  # nonzero bias too
    ours = SubPixelConvTranspose(6, kernel, conv_backend="xla")
    assert jax.tree.map(jnp.shape, jax.eval_shape(ours.init, KEY, x)) == jax.tree.map(jnp.shape, params)
    _assert_same_function(reference, ours, params, x, atol=1e-5, grad_atol=1e-4)


def _assert_same_function(reference, ours, params, x, atol, grad_atol):
    """Equal outputs and equal gradients w.r.t. the shared parameters (one compilation)."""
    loss = lambda module: lambda p: jnp.sum(jnp.sin(module.apply(p, x)))

    @jax.jit
    def both(params):
        return (reference.apply(params, x), ours.apply(params, x),
                jax.grad(loss(reference))(params), jax.grad(loss(ours))(params))

    expected, got, grads_ref, grads_ours = both(params)
    np.testing.assert_allclose(got, expected, atol=atol)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=grad_atol), grads_ref, grads_ours)


class PlainEncoder(nn.Module):
    """The paper's encoder written with nn.Conv only: the reference for Encoder64's lowering."""

    image_size: int
    feature_dim: int
    layers: tuple = ENCODER_LAYERS

    @nn.compact
    def __call__(self, image):
        x = image.astype(jnp.float32) / 255.0
        for kernel, channels in self.layers[: num_stride_layers(self.image_size)]:
            x = nn.leaky_relu(nn.Conv(channels, (kernel, kernel), strides=2, padding="SAME")(x))
        x = nn.leaky_relu(nn.Conv(self.feature_dim, (4, 4), padding="VALID")(x))
        return x.reshape(image.shape[:-3] + (self.feature_dim,))


def test_encoder_matches_plain_nn_conv_stack():
    images = jax.random.randint(KEY, (2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    reference = PlainEncoder(16, 24)  # 5×5/2, 3×3/2 and the 4×4 VALID layer
    params = _perturbed(reference.init(KEY, images), jax.random.PRNGKey(3))
    ours = Encoder64(16, 24, conv_backend="xla")
    assert jax.tree.map(jnp.shape, jax.eval_shape(ours.init, KEY, images)) == jax.tree.map(jnp.shape, params)
    _assert_same_function(reference, ours, params, images, atol=1e-4, grad_atol=1e-3)


def test_narrow_encoder_matches_plain_nn_conv_stack():
    images = jax.random.randint(KEY, (2, 16, 16, 3), 0, 256).astype(jnp.uint8)
    reference = PlainEncoder(16, 24, ((5, 8), (3, 12), (3, 99), (3, 99)))
    params = _perturbed(reference.init(KEY, images), jax.random.PRNGKey(3))
    ours = Encoder64(16, 24, conv_backend="xla", channels=(8, 12, 99, 99))
    assert jax.tree.map(jnp.shape, jax.eval_shape(ours.init, KEY, images)) == jax.tree.map(jnp.shape, params)
    assert params["params"]["Conv_1"]["kernel"].shape == (3, 3, 8, 12)
    _assert_same_function(reference, ours, params, images, atol=1e-4, grad_atol=1e-3)


class PlainDecoder(nn.Module):
    """A decoder written with nn.ConvTranspose only: the reference for a narrow Decoder64."""

    base: int
    layers: tuple  # (kernel, channels) of the stride-2 layers

    @nn.compact
    def __call__(self, latent):
        x = nn.ConvTranspose(self.base, (4, 4), padding="VALID", name="VectorConvTranspose_0")(
            latent[:, None, None, :])
        for index, (kernel, channels) in enumerate(self.layers):
            x = nn.ConvTranspose(channels, (kernel, kernel), strides=(2, 2), padding="SAME",
                                 name=f"SubPixelConvTranspose_{index}")(nn.leaky_relu(x))
        return x


def test_narrow_decoder_matches_plain_conv_transpose_stack():
    latent = jax.random.normal(KEY, (2, 7))
    reference = PlainDecoder(10, ((3, 6), (5, 3)))  # 16×16: the last two stride-2 layers
    params = _perturbed(reference.init(KEY, latent), jax.random.PRNGKey(4))
    ours = Decoder64(16, 3, conv_backend="xla", widths=(10, 99, 6, 6))
    assert jax.tree.map(jnp.shape, jax.eval_shape(ours.init, KEY, latent)) == jax.tree.map(jnp.shape, params)
    _assert_same_function(reference, ours, params, latent, atol=1e-4, grad_atol=1e-3)


def test_bad_widths_raise():
    with pytest.raises(ValueError, match="encoder channels must be 4 positive ints"):
        Encoder64(16, 8, channels=(8, 8)).init(KEY, jnp.zeros((1, 16, 16, 3), jnp.uint8))
    with pytest.raises(ValueError, match="decoder channels must be 4 positive ints"):
        Decoder64(16, widths=(8, 0, 8, 8)).init(KEY, jnp.zeros((1, 5)))


def test_vector_conv_transpose_matches_valid_conv_transpose():
    x = jax.random.normal(KEY, (3, 7))
    reference = nn.ConvTranspose(5, (4, 4), padding="VALID")
    params = _perturbed(reference.init(KEY, x[:, None, None, :]), jax.random.PRNGKey(2))
    expected = reference.apply(params, x[:, None, None, :])  # (3, 4, 4, 5)
    np.testing.assert_allclose(VectorConvTranspose(5, 4).apply(params, x), expected, atol=1e-5)


@pytest.mark.parametrize("size", [16, 64])
def test_encoder_decoder_shapes(size):
    images = jnp.zeros((2, 3, size, size, 3), jnp.uint8)
    encoder = Encoder64(size, 24)
    features = jax.eval_shape(lambda: encoder.apply(encoder.init(KEY, images), images))
    assert features.shape == (2, 3, 24) and features.dtype == jnp.float32
    decoder = Decoder64(size)
    latent = jnp.ones((2, 3, 10))
    decoded = jax.eval_shape(lambda: decoder.apply(decoder.init(KEY, latent), latent))
    assert decoded.shape == (2, 3, size, size, 3) and decoded.dtype == jnp.float32


def test_paper_encoder_decoder_parameter_shapes():
    encoder_params = jax.eval_shape(Encoder64(64, 256).init, KEY, jnp.zeros((1, 64, 64, 3), jnp.uint8))["params"]
    kernels = [encoder_params[f"Conv_{i}"]["kernel"].shape for i in range(5)]
    assert kernels == [(5, 5, 3, 32), (3, 3, 32, 64), (3, 3, 64, 128), (3, 3, 128, 256), (4, 4, 256, 256)]
    decoder_params = jax.eval_shape(Decoder64(64).init, KEY, jnp.zeros((1, 288)))["params"]
    assert decoder_params["VectorConvTranspose_0"]["kernel"].shape == (4, 4, 288, 256)
    kernels = [decoder_params[f"SubPixelConvTranspose_{i}"]["kernel"].shape for i in range(4)]
    assert kernels == [(3, 3, 256, 128), (3, 3, 128, 64), (3, 3, 64, 32), (5, 5, 32, 3)]


def test_bad_sizes_and_dtypes_raise():
    with pytest.raises(ValueError, match="image_size"):
        Encoder64(48).init(KEY, jnp.zeros((1, 48, 48, 3), jnp.uint8))
    with pytest.raises(ValueError, match="expects"):
        Encoder64(16).init(KEY, jnp.zeros((1, 32, 32, 3), jnp.uint8))
    with pytest.raises(ValueError, match="compute_dtype"):
        compute_dtype("float16")


def test_bfloat16_compute_keeps_float32_params_and_outputs():
    images = jax.random.randint(KEY, (4, 16, 16, 3), 0, 255).astype(jnp.uint8)
    params = Encoder64(16, 32).init(KEY, images)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params))
    full = jax.jit(Encoder64(16, 32).apply)(params, images)
    half = jax.jit(Encoder64(16, 32, jnp.bfloat16).apply)(params, images)
    assert half.dtype == jnp.float32
    np.testing.assert_allclose(half, full, atol=0.05 * float(jnp.abs(full).max()))


def test_gaussian_head_positive_std():
    head = GaussianHead(5, 16)
    x = 10.0 * jax.random.normal(KEY, (7, 3))
    mean, std = head.apply(head.init(KEY, x), x)
    assert mean.shape == std.shape == (7, 5)
    assert bool(jnp.all(std >= 1e-5))


def test_twin_critic_has_independent_members():
    critic = TwinCritic(16)
    latent, action = jax.random.normal(KEY, (4, 6)), jnp.zeros((4, 2))
    params = critic.init(KEY, latent, action)
    assert all(leaf.shape[0] == 2 for leaf in jax.tree.leaves(params))
    q = critic.apply(params, latent, action)
    assert q.shape == (2, 4)
    assert not np.allclose(q[0], q[1])


def test_actor_log_prob_matches_hand_computation():
    actor = Actor(2, 16)
    latent = jax.random.normal(KEY, (5, 6))
    params = actor.init(KEY, latent)
    mean, log_std = actor.apply(params, latent)
    assert mean.shape == log_std.shape == (5, 2)
    sample = jax.jit(lambda mean, log_std, key: tanh_gaussian(mean, log_std).sample_and_log_prob(seed=key))
    action, log_prob = sample(mean, log_std, jax.random.PRNGKey(3))
    pre_tanh = jnp.arctanh(action)
    base = jnp.sum(-0.5 * ((pre_tanh - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * np.log(2 * np.pi), -1)
    expected = base - jnp.sum(jnp.log(1.0 - action**2), -1)
    np.testing.assert_allclose(log_prob, expected, rtol=1e-4, atol=1e-3)
    assert bool(jnp.all(jnp.abs(action) < 1.0))
    # Saturated pre-tanh values still give a finite log-prob (no inversion of tanh needed).
    _, far_log_prob = sample(jnp.full((1, 2), 30.0), jnp.zeros((1, 2)), KEY)
    assert bool(jnp.all(jnp.isfinite(far_log_prob)))


def test_actor_clips_log_std():
    actor = Actor(1, 4, log_std_min=-1.0, log_std_max=0.5)
    latent = 1000.0 * jax.random.normal(KEY, (50, 3))
    _, log_std = actor.apply(actor.init(KEY, latent), latent)
    assert float(log_std.min()) >= -1.0 and float(log_std.max()) <= 0.5
    assert float(log_std.min()) == -1.0 or float(log_std.max()) == 0.5


class _PlainMLP(nn.Module):
    """The actor's layers (16, 16, 4) as plain ``nn.Dense`` with Flax's default init."""

    @nn.compact
    def __call__(self, x):
        x = nn.relu(nn.Dense(16)(x))
        x = nn.relu(nn.Dense(16)(x))
        return nn.Dense(4)(x)


def test_actor_output_scale_multiplies_the_last_layers_initial_weights():
    latent = 3.0 * jax.random.normal(KEY, (64, 8))  # large inputs: the default head saturates tanh
    default = Actor(2, 16)
    params = default.init(KEY, latent)
    same = Actor(2, 16, output_scale=1.0).init(KEY, latent)
    assert all(bool(jnp.array_equal(a, b)) for a, b in zip(jax.tree.leaves(params), jax.tree.leaves(same)))
    flax_default = _PlainMLP().init(KEY, latent)["params"]  # the same layers with Flax's own init
    for layer, plain in flax_default.items():
        np.testing.assert_array_equal(params["params"][layer]["kernel"], plain["kernel"])
    mean, log_std = default.apply(params, latent)
    assert float(jnp.abs(mean).max()) > 0.5  # (the default: a state-dependent offset)
    half = Actor(2, 16, output_scale=0.5)
    half_params = half.init(KEY, latent)
    head = sorted(half_params["params"])[-1]  # the last Dense layer
    np.testing.assert_array_equal(half_params["params"][head]["kernel"], 0.5 * params["params"][head]["kernel"])
    for layer in sorted(params["params"])[:-1]:  # the hidden layers keep their init
        np.testing.assert_array_equal(half_params["params"][layer]["kernel"], params["params"][layer]["kernel"])
    half_mean, half_log_std = half.apply(half_params, latent)
    np.testing.assert_allclose(half_mean, 0.5 * mean, rtol=1e-5, atol=1e-6)
    unclipped = np.asarray(log_std) < default.log_std_max
    np.testing.assert_allclose(np.asarray(half_log_std)[unclipped], 0.5 * np.asarray(log_std)[unclipped],
                               rtol=1e-5, atol=1e-6)
    zero = Actor(2, 16, output_scale=0.0)
    zero_mean, zero_log_std = zero.apply(zero.init(KEY, latent), latent)
    assert float(jnp.abs(zero_mean).max()) == 0.0 and float(jnp.abs(zero_log_std).max()) == 0.0
