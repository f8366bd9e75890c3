"""Mixed precision: bf16 compute keeps f32 params and outputs, and follows the fp32 overfit ELBO curve."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jax_interp_drive import latent
from jax_interp_drive.config import merge_config
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.ops import onednn

SIZE, B, T, A, STEPS = 16, 3, 5, 2, 30
TINY = dict(image_size=SIZE, z1_dim=4, z2_dim=6, feature_dim=8, hidden_dim=16, inputs=("camera", "lidar"),
            reconstruct=("camera", "birdeye"))
# The ELBO crosses 0 while it overfits, so the tolerance is relative to fp32's total ELBO gain
# G = max_t ELBO_f32(t) − ELBO_f32(0): at every step |ELBO_bf16(t) − ELBO_f32(t)| ≤ 0.15·G (observed
# 0.066·G with conv_backend="xla", 0.107·G with "onednn", both at step 21 where the fp32 curve itself
# drops by 0.14·G; the first step's gradients are equally close to fp32 on both, median relative
# error 3.0 % vs 3.1 %), and the mean of the last 5 steps within 0.05·G (observed 0.026·G / 0.034·G).
STEP_TOLERANCE, FINAL_TOLERANCE = 0.15, 0.05


def fixed_batch() -> dict[str, np.ndarray]:
    """Learnable images: a bright square whose position depends on the step."""
    rng = np.random.default_rng(1)
    images = np.zeros((B, T, SIZE, SIZE, 3), np.uint8)
    for t in range(T):
        images[:, t, 2 * t:2 * t + 4, 3:9] = 255
    return dict(camera=images, lidar=images[..., ::-1].copy(), birdeye=np.swapaxes(images, 2, 3).copy(),
                action=rng.uniform(-1, 1, (B, T, A)).astype(np.float32), is_first=np.zeros((B, T), bool))


def elbo_curve(dtype: str, conv_backend: str) -> tuple[list[float], dict]:
    """ELBO per Adam step on the fixed batch with ``compute_dtype=dtype``; also the final params."""
    config = merge_config(latent.default_config(), dict(TINY, compute_dtype=dtype, conv_backend=conv_backend))
    params = latent.init_params(jax.random.PRNGKey(0), config, {n: (SIZE, SIZE, 3) for n in SENSOR_NAMES}, A)
    batch = fixed_batch()
    optimizer = optax.adam(3e-3)

    @jax.jit
    def update(params, opt_state, key):
        (_, metrics), grads = jax.value_and_grad(latent.elbo, has_aux=True)(params, config, batch, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, metrics["model/elbo"]

    opt_state = optimizer.init(params)
    curve = []
    for step in range(STEPS):
        params, opt_state, elbo = update(params, opt_state, jax.random.PRNGKey(step))
        assert elbo.dtype == jnp.float32
        curve.append(float(elbo))
    return curve, params


@pytest.mark.parametrize("conv_backend", [
    "xla", pytest.param("onednn", marks=pytest.mark.skipif(not onednn.supports(jnp.bfloat16),
                                                           reason=onednn.bfloat16_status() or "bf16 runs"))])
def test_bf16_elbo_curve_tracks_fp32(conv_backend):
    curve_f32, _ = elbo_curve("float32", conv_backend)
    curve_bf16, params_bf16 = elbo_curve("bfloat16", conv_backend)
    assert all(leaf.dtype == jnp.float32 for leaf in jax.tree.leaves(params_bf16))
    assert curve_f32[-1] > curve_f32[0] + 0.3 * abs(curve_f32[0])  # the check overfits at all
    curve_f32, curve_bf16 = np.asarray(curve_f32), np.asarray(curve_bf16)
    gain = curve_f32.max() - curve_f32[0]
    np.testing.assert_allclose(curve_bf16, curve_f32, atol=STEP_TOLERANCE * gain, rtol=0)
    assert abs(curve_bf16[-5:].mean() - curve_f32[-5:].mean()) <= FINAL_TOLERANCE * gain
    # bf16 really computes in bf16: the curves are close, not identical.
    assert np.abs(curve_bf16 - curve_f32).max() > 0.0
    np.testing.assert_allclose(curve_bf16[0], curve_f32[0], rtol=1e-3)  # same init, same first batch
