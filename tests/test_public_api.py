"""The README's library example: the public API composed in a caller's own JAX code."""

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jax_interp_drive as jid
from synthetic import random_batch as synthetic_batch

SPEC = {"camera": (16, 16, 3), "lidar": (16, 16, 3), "birdeye": (16, 16, 3)}


def tiny_config():
    config = jid.default_config()
    config.update(dict(image_size=16, z1_dim=4, z2_dim=8, feature_dim=16, hidden_dim=16,
                       batch_size=4, model_batch=2, seq_len=4))
    return config


def random_batch(config, seed=0):
    return synthetic_batch(SPEC, (config.batch_size, config.seq_len), seed)


def test_vmap_init_over_seeds_gives_distinct_independent_agents():
    config = tiny_config()
    keys = jax.random.split(jax.random.key(0), 3)
    states = jax.jit(jax.vmap(lambda k: jid.init(k, config, SPEC, 2)))(keys)  # one compilation
    single = jid.init(keys[1], config, SPEC, 2)
    batched, alone = jax.tree.leaves(states.model.params), jax.tree.leaves(single.model.params)
    for leaf_batched, leaf_single in zip(batched, alone, strict=True):
        assert leaf_batched.shape == (3,) + leaf_single.shape
        np.testing.assert_allclose(leaf_batched[1], leaf_single, rtol=1e-5, atol=1e-6)
    kernels = [leaf for leaf in batched if leaf.ndim >= 3]           # (seeds, ...) weights
    assert kernels and all(not np.allclose(k[0], k[1]) for k in kernels)


def test_elbo_inside_callers_jit_and_grad():
    config = tiny_config()
    state = jid.init(jax.random.key(0), config, SPEC, 2)
    batch = {k: jnp.asarray(v[: config.model_batch]) for k, v in random_batch(config).items()}

    optimizer = optax.adam(1e-3)

    @jax.jit
    def adam_step(params, opt_state, key):
        (loss, _), grads = jax.value_and_grad(
            lambda p: jid.elbo(p, state.config, batch, key), has_aux=True)(params)
        updates, opt_state = optimizer.update(grads, opt_state)
        return optax.apply_updates(params, updates), opt_state, loss

    params, key = state.model.params, jax.random.key(1)
    opt_state = optimizer.init(params)
    losses = []
    for _ in range(15):
        params, opt_state, loss = adam_step(params, opt_state, key)
        losses.append(float(loss))
    assert np.isfinite(losses).all() and losses[-1] < losses[0]


def test_act_decode_predict_shapes():
    config = tiny_config()
    state = jid.init(jax.random.key(0), config, SPEC, 2)
    obs = {n: np.zeros(s, np.uint8) for n, s in SPEC.items()}
    filter_state = jid.initial_filter_state(state)
    action, filter_state = jid.act(state, filter_state, obs, np.zeros(2, np.float32), True,
                                   jax.random.key(2))
    assert action.shape == (2,) and np.all(np.abs(action) <= 1)
    images = jid.decode(state, filter_state.latent)
    assert sorted(images) == ["birdeye", "camera", "lidar"]
    assert all(v.shape == (16, 16, 3) and v.dtype == jnp.float32 for v in images.values())
    future = jid.predict(state, filter_state.latent, jnp.zeros((5, 2)), jax.random.key(3))
    assert future.shape == (5, 4 + 8)
