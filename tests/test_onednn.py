"""The oneDNN convolution extension against XLA's convolution, and the fall-back to XLA."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import warnings

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax_interp_drive import latent, networks
from jax_interp_drive.ops import onednn

needs_onednn = pytest.mark.skipif(not onednn.available(), reason=onednn.status())
needs_onednn_bf16 = pytest.mark.skipif(not onednn.supports(jnp.bfloat16),
                                       reason=onednn.bfloat16_status() or "oneDNN runs bf16")
DTYPES = ["float32", pytest.param("bfloat16", marks=needs_onednn_bf16)]

# name: (x shape NHWC, kernel shape HWIO, strides, padding) — the networks' conv kinds, odd batches.
CASES = {
    "enc1 5x5/2 on 3 channels": ((3, 16, 16, 3), (5, 5, 3, 8), (2, 2), ((1, 2), (1, 2))),
    "enc 3x3/2": ((5, 8, 8, 16), (3, 3, 16, 32), (2, 2), ((0, 1), (0, 1))),
    "dec sub-pixel 2x2 (3x3 transposed)": ((1, 4, 4, 32), (2, 2, 32, 64), (1, 1), ((1, 0), (1, 0))),
    "dec sub-pixel 3x3 (5x5 transposed)": ((7, 8, 8, 8), (3, 3, 8, 12), (1, 1), ((1, 1), (1, 1))),
    "odd sizes, uneven padding": ((2, 9, 7, 4), (3, 3, 4, 6), (2, 2), ((1, 1), (0, 2))),
}
TOLERANCE = {"float32": 1e-5, "bfloat16": 2e-2}  # max |error| / max |reference|


def _operands(x_shape, kernel_shape, seed=0):
    kx, kk = jax.random.split(jax.random.PRNGKey(seed))
    return jax.random.normal(kx, x_shape), jax.random.normal(kk, kernel_shape) / np.sqrt(np.prod(kernel_shape[:3]))


def _xla(x, kernel, strides, padding, dtype):
    return jax.lax.conv_general_dilated(x.astype(dtype), kernel.astype(dtype), strides, padding,
                                        dimension_numbers=("NHWC", "HWIO", "NHWC"),
                                        preferred_element_type=jnp.float32)


def _relative_error(actual, reference) -> float:
    return float(jnp.max(jnp.abs(actual - reference)) / jnp.max(jnp.abs(reference)))


def _loss(conv, strides, padding, dtype):
    return lambda x, kernel: jnp.sum(jnp.sin(conv(x, kernel, strides, padding, dtype)))  # non-uniform cotangent


@needs_onednn
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(CASES))
def test_values_and_gradients_match_xla(case, dtype):
    x_shape, kernel_shape, strides, padding = CASES[case]
    x, kernel = _operands(x_shape, kernel_shape)
    dtype = jnp.dtype(dtype)
    ours = jax.jit(onednn.conv2d, static_argnums=(2, 3, 4))(x, kernel, strides, padding, dtype)
    reference = _xla(x, kernel, strides, padding, jnp.float32)  # the fp32 function both dtypes approximate
    assert ours.shape == reference.shape and ours.dtype == jnp.float32
    assert _relative_error(ours, reference) <= TOLERANCE[dtype.name]
    grads = jax.jit(jax.grad(_loss(onednn.conv2d, strides, padding, dtype), (0, 1)))(x, kernel)
    expected = jax.grad(_loss(_xla, strides, padding, jnp.float32), (0, 1))(x, kernel)
    for got, want in zip(grads, expected):
        assert got.shape == want.shape and got.dtype == jnp.float32
        assert _relative_error(got, want) <= TOLERANCE[dtype.name]


# name: (x shape NHWC, kernel shape HWIO, strides, crop) — the decoders' transposed convs, odd batches.
TRANSPOSED_CASES = {
    "dec 3x3/2": ((3, 4, 4, 16), (3, 3, 16, 8), (2, 2), ((0, 1), (0, 1))),
    "dec 5x5/2": ((2, 8, 8, 8), (5, 5, 8, 3), (2, 2), ((1, 2), (1, 2))),
    "odd sizes, uneven crop": ((1, 5, 3, 4), (3, 3, 4, 6), (2, 2), ((2, 0), (0, 1))),
}


def _xla_transposed(x, kernel, strides, crop, dtype):
    """A deconvolution as XLA's correlation of the dilated input with the flipped kernel."""
    k = kernel.shape[:2]
    padding = [(k[i] - 1 - crop[i][0], k[i] - 1 - crop[i][1]) for i in range(2)]
    return jax.lax.conv_transpose(x.astype(dtype), kernel[::-1, ::-1].astype(dtype), strides, padding,
                                  dimension_numbers=("NHWC", "HWIO", "NHWC"), preferred_element_type=jnp.float32)


@needs_onednn
@pytest.mark.parametrize("dtype", DTYPES)
@pytest.mark.parametrize("case", list(TRANSPOSED_CASES))
def test_transposed_values_and_gradients_match_xla(case, dtype):
    x_shape, kernel_shape, strides, crop = TRANSPOSED_CASES[case]
    x, kernel = _operands(x_shape, kernel_shape, seed=1)
    dtype = jnp.dtype(dtype)
    ours = jax.jit(onednn.conv2d_transpose, static_argnums=(2, 3, 4))(x, kernel, strides, crop, dtype)
    reference = _xla_transposed(x, kernel, strides, crop, jnp.float32)
    assert ours.shape == reference.shape == onednn.transposed_output_shape(x.shape, kernel.shape, strides, crop)
    assert ours.dtype == jnp.float32 and _relative_error(ours, reference) <= TOLERANCE[dtype.name]
    grads = jax.jit(jax.grad(_loss(onednn.conv2d_transpose, strides, crop, dtype), (0, 1)))(x, kernel)
    expected = jax.grad(_loss(_xla_transposed, strides, crop, jnp.float32), (0, 1))(x, kernel)
    for got, want in zip(grads, expected):
        assert got.shape == want.shape and got.dtype == jnp.float32
        assert _relative_error(got, want) <= TOLERANCE[dtype.name]


@needs_onednn
@pytest.mark.parametrize("kernel_size,features", [(3, 8), (5, 3)])  # a deconvolution; a sub-pixel conv
def test_conv_transpose_layer_matches_flax_on_onednn(kernel_size, features):
    x = jax.random.normal(jax.random.PRNGKey(5), (2, 4, 4, 6))
    reference = nn.ConvTranspose(features, (kernel_size, kernel_size), strides=(2, 2), padding="SAME")
    params = reference.init(jax.random.PRNGKey(6), x)
    layer = networks.SubPixelConvTranspose(features, kernel_size, conv_backend="onednn")
    assert jax.tree.structure(layer.init(jax.random.PRNGKey(6), x)) == jax.tree.structure(params)
    loss = lambda p, m: jnp.sum(jnp.sin(m.apply(p, x)))  # noqa: E731
    assert _relative_error(jax.jit(layer.apply)(params, x), reference.apply(params, x)) <= 1e-5
    grads = jax.jit(jax.grad(loss), static_argnums=1)(params, layer)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(jax.grad(loss)(params, reference))):
        assert _relative_error(got, want) <= 1e-5


@needs_onednn_bf16
def test_bf16_forward_is_an_f32_accumulation_of_bf16_operands():
    x_shape, kernel_shape, strides, padding = CASES["enc 3x3/2"]
    x, kernel = _operands(x_shape, kernel_shape)
    ours = onednn.conv2d(x, kernel, strides, padding, jnp.bfloat16)
    same_operands = _xla(x, kernel, strides, padding, jnp.bfloat16)  # XLA on the same bf16 values
    assert _relative_error(ours, same_operands) <= 1e-5 < _relative_error(ours, _xla(x, kernel, strides, padding,
                                                                                    jnp.float32))


@needs_onednn
def test_vmap_over_inputs_and_kernels():
    x_shape, kernel_shape, strides, padding = CASES["odd sizes, uneven padding"]
    xs = jax.random.normal(jax.random.PRNGKey(3), (3,) + x_shape)
    kernels = jax.random.normal(jax.random.PRNGKey(4), (3,) + kernel_shape)
    conv = lambda x, k: onednn.conv2d(x, k, strides, padding, jnp.float32)  # noqa: E731
    shared = jax.jit(jax.vmap(conv, in_axes=(0, None)))(xs, kernels[0])
    paired = jax.jit(jax.vmap(jax.grad(lambda x, k: jnp.sum(conv(x, k) ** 2), 1)))(xs, kernels)
    for i in range(3):
        np.testing.assert_allclose(shared[i], _xla(xs[i], kernels[0], strides, padding, jnp.float32),
                                   rtol=1e-5, atol=1e-5)
        want = jax.grad(lambda k: jnp.sum(_xla(xs[i], k, strides, padding, jnp.float32) ** 2))(kernels[i])
        assert _relative_error(paired[i], want) <= 1e-5


def test_bad_shapes_raise_errors_naming_the_problem():
    x, kernel = jnp.zeros((2, 8, 8, 3)), jnp.zeros((3, 3, 4, 8))
    with pytest.raises(ValueError, match="3 channels but the kernel expects 4"):
        onednn.output_shape(x.shape, kernel.shape, (2, 2), ((0, 1), (0, 1)))
    with pytest.raises(ValueError, match="NHWC|N, H, W"):
        onednn.output_shape((8, 8, 3), kernel.shape, (2, 2), ((0, 1), (0, 1)))
    with pytest.raises(ValueError, match="conv2d_transpose: x has 3 channels but the kernel expects 4"):
        onednn.transposed_output_shape(x.shape, kernel.shape, (2, 2), ((0, 1), (0, 1)))
    with pytest.raises(ValueError, match="conv2d_transpose: no output"):
        onednn.transposed_output_shape((1, 1, 1, 4), kernel.shape, (2, 2), ((2, 2), (0, 0)))
    config = latent.default_config()
    config.conv_backend = "cuda"
    with pytest.raises(ValueError, match="conv_backend must be one of"):
        latent.check_config(config)


@needs_onednn
@pytest.mark.parametrize("dtype", DTYPES)
def test_networks_give_the_same_function_on_both_backends(dtype):
    dtype = jnp.dtype(dtype)
    images = jax.random.randint(jax.random.PRNGKey(0), (3, 16, 16, 3), 0, 256).astype(jnp.uint8)
    latent_vector = jax.random.normal(jax.random.PRNGKey(1), (5, 24))
    for module, x in ((networks.Encoder64(16, 32, dtype, "xla"), images),
                      (networks.Decoder64(16, 3, dtype, "xla"), latent_vector)):
        params = module.init(jax.random.PRNGKey(2), x)
        fast = module.clone(conv_backend="onednn")
        assert jax.tree.structure(fast.init(jax.random.PRNGKey(2), x)) == jax.tree.structure(params)
        loss = lambda p, m: jnp.sum(jnp.sin(m.apply(p, x)))  # noqa: E731
        assert _relative_error(jax.jit(fast.apply)(params, x), module.apply(params, x)) <= TOLERANCE[dtype.name]
        grads = jax.jit(jax.grad(loss), static_argnums=1)(params, fast)
        for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(jax.grad(loss)(params, module))):
            assert _relative_error(got, want) <= 2 * TOLERANCE[dtype.name]


def test_onednn_root_not_found_names_where_it_looked(monkeypatch, tmp_path):
    monkeypatch.setenv("JID_ONEDNN_ROOT", str(tmp_path))
    with pytest.raises(onednn.BuildError, match="oneDNN not found under"):
        onednn._onednn_root()


def test_without_a_compiler_onednn_falls_back_to_xla(tmp_path):
    """A fresh process with no compiler and an empty build cache: unavailable, with the reason;
    conv_backend="onednn" warns and computes what "xla" computes; "auto" (the default) is "xla"
    without a word."""
    script = textwrap.dedent("""
        import warnings, jax, jax.numpy as jnp
        from jax_interp_drive import networks
        from jax_interp_drive.ops import onednn
        assert not onednn.available()
        print(onednn.status())
        images = jnp.arange(2 * 8 * 8 * 3, dtype=jnp.uint8).reshape(2, 8, 8, 3)
        module = networks.Encoder64(8, 16, conv_backend="xla")
        params = module.init(jax.random.PRNGKey(0), images)
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            automatic = module.clone(conv_backend="auto").apply(params, images)
            assert not caught, [str(w.message) for w in caught]
            fallback = module.clone(conv_backend="onednn").apply(params, images)
        print([str(w.message) for w in caught])
        assert (fallback == module.apply(params, images)).all() and (automatic == fallback).all()
    """)
    env = dict(os.environ, CXX=str(tmp_path / "no-such-compiler"), JID_CACHE_DIR=str(tmp_path / "cache"))
    result = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True,
                            cwd=os.path.dirname(os.path.dirname(__file__)))
    assert result.returncode == 0, result.stderr
    # Where oneDNN is installed the compiler is what is missing; without it (the README's plain
    # `.[dev]` install) the search for oneDNN fails first: either way XLA runs, as asserted above.
    reason = "no C++ compiler found" if onednn.available() else "oneDNN not found under"
    assert f"oneDNN extension unavailable: {reason}" in result.stdout
    assert "conv_backend='onednn' falls back to 'xla'" in result.stdout


def _tiny_run(log_dir, total_steps, conv_backend, run_dir=None):
    from jax_interp_drive import training
    from tiny import tiny_config
    config = tiny_config(log_dir, total_steps=total_steps)
    config.latent_sac.conv_backend = conv_backend
    trainer = training.Trainer(config, run_dir=run_dir, resume=run_dir is not None)
    trainer.run()
    trainer.close()
    return trainer


@needs_onednn
def test_training_on_onednn_resumes_bit_exactly_and_resumes_across_backends(tmp_path, capsys):
    """On oneDNN a run resumed at step 20 ends with the parameters of an uninterrupted one (the
    kernels are deterministic), and a run trained on XLA resumes on oneDNN (same parameters)."""
    first = _tiny_run(tmp_path / "a", 20, "onednn")
    resumed = _tiny_run(tmp_path / "a", 40, "onednn", run_dir=first.run_dir)
    straight = _tiny_run(tmp_path / "b", 40, "onednn")
    assert int(straight.state.step) > int(first.state.step) > 0
    jax.tree.map(np.testing.assert_array_equal, resumed.state, straight.state)

    on_xla = _tiny_run(tmp_path / "c", 20, "xla")
    capsys.readouterr()
    switched = _tiny_run(tmp_path / "c", 40, "onednn", run_dir=on_xla.run_dir)
    assert "latent_sac.conv_backend: 'xla' -> 'onednn'" in capsys.readouterr().out
    assert switched.step == 40 and switched.state.config.conv_backend == "onednn"
    assert all(np.isfinite(leaf).all() for leaf in jax.tree.leaves(switched.state.model.params))


def test_process_actors_act_on_xla_whatever_the_agents_backend(monkeypatch):
    """$JID_CONV_BACKEND, which process and Ray actors get from train.actors.actor_conv_backend,
    replaces every conv_backend in that process without a warning; a bad value is refused by name."""
    from jax_interp_drive import actor_processes, collector
    config = collector.default_config()
    assert actor_processes._actor_environment(config)[networks.FORCE_CONV_BACKEND_ENV] == "xla"
    config.actor_conv_backend = "cuda"
    with pytest.raises(ValueError, match="train.actors.actor_conv_backend must be"):
        collector.validate_config(config)
    try:
        monkeypatch.setenv(networks.FORCE_CONV_BACKEND_ENV, "xla")
        networks.resolve_conv_backend.cache_clear()
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert [networks.resolve_conv_backend(name) for name in networks.CONV_BACKENDS] == ["xla"] * 3
        monkeypatch.setenv(networks.FORCE_CONV_BACKEND_ENV, "cuda")
        networks.resolve_conv_backend.cache_clear()
        with pytest.raises(ValueError, match="conv_backend must be one of"):
            networks.resolve_conv_backend("auto")
    finally:
        networks.resolve_conv_backend.cache_clear()


@needs_onednn
def test_bfloat16_runs_on_xla_where_the_cpus_onednn_lacks_it(monkeypatch):
    """Without bf16 convolutions (no AVX-512 BF16 / AMX, e.g. on AVX2-only CPUs) "auto" runs bf16
    on XLA silently and "onednn" with a warning naming the reason; float32 stays on oneDNN."""
    monkeypatch.setattr(onednn, "bfloat16_status", lambda: "this CPU's oneDNN has no bfloat16 convolution (x)")
    networks.resolve_conv_backend.cache_clear()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            assert networks.resolve_conv_backend("auto", jnp.bfloat16) == "xla"
            assert networks.resolve_conv_backend("auto", jnp.float32) == "onednn"
        with pytest.warns(RuntimeWarning, match="falls back to 'xla' for bfloat16: this CPU's oneDNN has no"):
            assert networks.resolve_conv_backend("onednn", jnp.bfloat16) == "xla"
    finally:
        networks.resolve_conv_backend.cache_clear()
