"""Latent model: KL and likelihood against hand values, posterior first-step handling, ELBO, overfit."""

import jax
import jax.numpy as jnp
import ml_collections
import numpy as np
import optax
import pytest

from jax_interp_drive import latent
from jax_interp_drive.config import merge_config
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.mask_metrics import CLASSES, pixel_classes

from synthetic import random_batch as synthetic_batch

SIZE, B, T, A = 16, 3, 5, 2
TINY = dict(image_size=SIZE, z1_dim=4, z2_dim=6, feature_dim=8, hidden_dim=16)
SPEC = {name: (SIZE, SIZE, 3) for name in SENSOR_NAMES}


def tiny_config(**overrides) -> ml_collections.ConfigDict:
    return merge_config(latent.default_config(), {**TINY, **overrides})


def random_batch(seed: int = 0) -> dict[str, np.ndarray]:
    return synthetic_batch(SPEC, (B, T), seed, A)


@pytest.fixture(scope="module")
def setup():
    """Tiny config, params and jitted closures (one compilation each for the whole module)."""
    config = tiny_config()
    params = latent.init_params(jax.random.PRNGKey(0), config, SPEC, A)
    jitted = dict(
        elbo_and_grad=jax.jit(lambda p, batch, key: jax.value_and_grad(latent.elbo, has_aux=True)(
            p, config, batch, key)),
        posterior=jax.jit(lambda p, feats, actions, is_first, key: latent.posterior(
            p, config, feats, actions, is_first, key)),
        encode=jax.jit(lambda p, batch: latent.encode(p, config, batch)),
    )
    return config, params, jitted


def test_kl_matches_hand_computation_and_is_nonnegative():
    # KL(N(1, 0.5²) ‖ N(0, 1)) = log(1/0.5) + (0.25 + 1)/2 − 1/2
    kl = latent.kl_diag_normal(jnp.array([1.0]), jnp.array([0.5]), jnp.array([0.0]), jnp.array([1.0]))
    np.testing.assert_allclose(kl, np.log(2.0) + 0.625 - 0.5, rtol=1e-6)
    # Two dims sum; KL(N(0, 2²) ‖ N(1, 1)) = −log 2 + (4 + 1)/2 − 1/2
    kl2 = latent.kl_diag_normal(jnp.array([1.0, 0.0]), jnp.array([0.5, 2.0]), jnp.array([0.0, 1.0]),
                                jnp.array([1.0, 1.0]))
    np.testing.assert_allclose(kl2, np.log(2.0) + 0.125 - np.log(2.0) + 2.0, rtol=1e-6)
    keys = jax.random.split(jax.random.PRNGKey(1), 4)
    mean_q, mean_p = jax.random.normal(keys[0], (100, 7)), jax.random.normal(keys[1], (100, 7))
    std_q, std_p = jnp.exp(jax.random.normal(keys[2], (100, 7))), jnp.exp(jax.random.normal(keys[3], (100, 7)))
    assert bool(jnp.all(latent.kl_diag_normal(mean_q, std_q, mean_p, std_p) >= 0))
    np.testing.assert_allclose(latent.kl_diag_normal(mean_q, std_q, mean_q, std_q), 0.0, atol=1e-5)


def test_normal_log_likelihood_matches_hand_computation():
    x, loc = jnp.zeros((2, 1, 2, 1)), jnp.ones((2, 1, 2, 1))
    per_pixel = -0.5 * (1.0 / 2.0) ** 2 - np.log(2.0) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(latent.normal_log_likelihood(x, loc, 2.0), [2 * per_pixel] * 2, rtol=1e-6)


def test_params_follow_config_variants():
    for inputs, reconstruct in [(("camera", "lidar"), ("camera", "lidar", "birdeye")),
                                (("camera", "lidar"), ("camera", "lidar")), (("birdeye",), ("birdeye",))]:
        config = tiny_config(inputs=inputs, reconstruct=reconstruct)
        params = latent.init_params(jax.random.PRNGKey(0), config, SPEC, A)
        assert set(params["encoders"]) == set(inputs) and set(params["decoders"]) == set(reconstruct)
    with pytest.raises(ValueError, match="radar"):
        latent.init_params(jax.random.PRNGKey(0), tiny_config(inputs=("radar",)), SPEC, A)


def test_fused_inputs_read_the_sensors_stacked_in_the_order_of_inputs():
    """One encoder over (camera, lidar) stacked along channels: with the lidar's first-layer rows
    zeroed it computes what the same weights give on the camera alone, and it sees the lidar once
    those rows are not zero. Bad settings are refused by name."""
    fused_config = tiny_config(fuse_inputs=True)
    params = latent.init_params(jax.random.PRNGKey(0), fused_config, SPEC, A)
    assert set(params["encoders"]) == {"camera+lidar"}
    first = params["encoders"]["camera+lidar"]["params"]["Conv_0"]["kernel"]  # (5, 5, 6, C)
    assert first.shape[2] == 6
    camera_only = tiny_config(inputs=("camera",))
    camera_params = latent.init_params(jax.random.PRNGKey(1), camera_only, SPEC, A)
    encoder = params["encoders"]["camera+lidar"]
    with_kernel = lambda kernel: {"params": {**encoder["params"], "Conv_0": {**encoder["params"]["Conv_0"],
                                                                             "kernel": kernel}}}
    camera_params["encoders"] = {"camera": with_kernel(first[:, :, :3])}
    batch = random_batch(3)
    blind = latent.encode({**params, "encoders": {"camera+lidar": with_kernel(first.at[:, :, 3:].set(0.0))}},
                          fused_config, batch)  # (B, T, F)
    assert blind.shape == (B, T, TINY["feature_dim"])
    np.testing.assert_allclose(blind, latent.encode(camera_params, camera_only, batch), rtol=1e-5, atol=1e-6)
    assert not np.allclose(latent.encode(params, fused_config, batch), blind, atol=1e-3)
    with pytest.raises(ValueError, match="fuse_inputs"):
        latent.init_params(jax.random.PRNGKey(0), tiny_config(fuse_inputs=1), SPEC, A)
    with pytest.raises(ValueError, match="must share"):
        latent.init_params(jax.random.PRNGKey(0), fused_config, {**SPEC, "lidar": (8, 8, 3)}, A)


def test_the_fast_preset_is_the_cpu_preset_with_one_encoder_on_onednn():
    """``urban_cpu_fast.py`` changes the preset's name, encoder sharing and conv backend, nothing
    else, and its model holds one encoder of the preset's widths over the 6 stacked channels."""
    from experiments import urban_cpu, urban_cpu_fast
    from jax_interp_drive import latent_sac, training
    from jax_interp_drive.config import flatten_named

    base, fast = (flatten_named(c.get_config().to_dict(), ".") for c in (urban_cpu, urban_cpu_fast))
    assert {k: (base[k], fast[k]) for k in base if base[k] != fast[k]} == {
        "train.name": ("urban_cpu", "urban_cpu_fast"), "latent_sac.fuse_inputs": (False, True),
        "latent_sac.conv_backend": ("xla", "onednn")}
    config = urban_cpu_fast.get_config()
    training.validate_config(config)
    group = config.latent_sac
    spec = {name: (group.image_size, group.image_size, 3) for name in SENSOR_NAMES}
    spec.update({name: (1,) for name in group.measurements})
    params = latent_sac.init(jax.random.PRNGKey(0), group, spec, A).model.params
    assert set(params["encoders"]) == {"camera+lidar"}
    assert params["encoders"]["camera+lidar"]["params"]["Conv_0"]["kernel"].shape == (5, 5, 6, 16)


def test_posterior_shapes_and_first_step_priors(setup):
    _, params, jitted = setup
    batch = random_batch()
    features = jitted["encode"](params, batch)
    assert features.shape == (B, T, 8)
    latents, stats = jitted["posterior"](params, features, batch["action"], batch["is_first"], jax.random.PRNGKey(1))
    assert latents.shape == (B, T, 10) and latents.dtype == jnp.float32
    assert stats["prior_mean"].shape == (B, T, 4)
    # Step 0 of every window uses p(z1_1) = N(0, I); later steps the learned transition prior.
    np.testing.assert_array_equal(stats["prior_mean"][:, 0], 0.0)
    np.testing.assert_array_equal(stats["prior_std"][:, 0], 1.0)
    assert not np.allclose(stats["prior_std"][:, 1], 1.0)


def test_posterior_equals_a_scan_of_filter_step_with_its_gradients():
    """The batched posterior is the same function as filtering step by step (same keys), values and
    parameter gradients to fp32 tolerance, with episode starts inside the windows."""
    config = tiny_config()
    params = latent.init_params(jax.random.PRNGKey(0), config, SPEC, A)
    params = jax.tree.map(lambda x: x + 0.1 * jax.random.normal(jax.random.PRNGKey(5), x.shape), params)  # biases ≠ 0
    features = jax.random.normal(jax.random.PRNGKey(1), (B, T, TINY["feature_dim"]))
    actions = jax.random.uniform(jax.random.PRNGKey(2), (B, T, A), minval=-1.0)
    is_first = np.zeros((B, T), bool)
    is_first[0, 2] = is_first[1, 1] = is_first[1, 4] = True
    key = jax.random.PRNGKey(3)

    def stepwise(params):
        first = jnp.asarray(is_first).at[:, 0].set(True)
        latent_t, outputs = jnp.zeros((B, TINY["z1_dim"] + TINY["z2_dim"])), []
        for t, step_key in enumerate(jax.random.split(key, T)):
            latent_t, stats = latent.filter_step(params, config, latent_t, actions[:, t], features[:, t], first[:, t],
                                                 step_key)
            outputs.append((latent_t, stats))
        return jax.tree.map(lambda *xs: jnp.stack(xs, axis=1), *outputs)

    batched = lambda params: latent.posterior(params, config, features, actions, is_first, key)  # noqa: E731
    for got, want in zip(jax.tree.leaves(jax.jit(batched)(params)), jax.tree.leaves(stepwise(params))):
        assert got.shape == want.shape
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
    loss = lambda fn: lambda params: jnp.sum(jnp.sin(fn(params)[0])) + jnp.sum(fn(params)[1]["post_std"])  # noqa: E731
    grads, expected = jax.grad(loss(batched))(params), jax.grad(loss(stepwise))(params)
    for got, want in zip(jax.tree.leaves(grads), jax.tree.leaves(expected)):
        np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_episode_start_inside_window_cuts_the_past(setup):
    """With is_first[t], latents from t on do not depend on anything before t."""
    _, params, jitted = setup
    batch = random_batch()
    features = jitted["encode"](params, batch)
    perturbed = features.at[:, :2].add(5.0)  # change the steps before t = 2

    def run(feats, is_first):
        return jitted["posterior"](params, feats, batch["action"], is_first, jax.random.PRNGKey(2))

    start = np.zeros((B, T), bool)
    start[:, 2] = True
    base, base_stats = run(features, start)
    changed, _ = run(perturbed, start)
    np.testing.assert_allclose(base[:, 2:], changed[:, 2:], atol=1e-6)
    assert not np.allclose(base[:, :2], changed[:, :2])
    np.testing.assert_array_equal(base_stats["prior_std"][:, 2], 1.0)
    # Without the flag the perturbation propagates into later steps.
    no_start_base, _ = run(features, np.zeros((B, T), bool))
    no_start_changed, _ = run(perturbed, np.zeros((B, T), bool))
    assert not np.allclose(no_start_base[:, 2:], no_start_changed[:, 2:])
    # Steps before the flag are identical to the run without it (the flag acts exactly at t = 2).
    np.testing.assert_allclose(base[:, :2], no_start_base[:, :2], atol=1e-6)


def test_elbo_terms_and_gradients(setup):
    _, params, jitted = setup
    (loss, metrics), grads = jitted["elbo_and_grad"](params, random_batch(), jax.random.PRNGKey(3))
    assert loss.shape == () and bool(jnp.isfinite(loss))
    assert float(metrics["model/kl2"]) == 0.0 and float(metrics["model/kl1"]) >= 0.0
    log_likelihood = sum(metrics[f"model/log_likelihood/{name}"] for name in SENSOR_NAMES)
    np.testing.assert_allclose(metrics["model/elbo"], log_likelihood - metrics["model/kl1"], rtol=1e-5)
    np.testing.assert_allclose(loss, -metrics["model/elbo"], rtol=1e-6)
    for name in SENSOR_NAMES:
        assert 0.0 < float(metrics[f"model/mse/{name}"]) and 0.0 < float(metrics[f"model/mae/{name}"])
    # Every part of the model gets a gradient: encoders, decoders and all five heads.
    for group, tree in grads.items():
        norm = optax.tree.norm(tree)
        assert float(norm) > 0.0, f"no gradient reaches {group}"
    assert set(grads) == {"encoders", "decoders", "z1_post_first", "z1_post", "z1_prior", "z2_first", "z2_prior"}


def test_elbo_is_deterministic_under_a_key(setup):
    _, params, jitted = setup
    batch = random_batch()
    loss = lambda seed: float(jitted["elbo_and_grad"](params, batch, jax.random.PRNGKey(seed))[0][0])
    assert loss(4) == loss(4) != loss(5)


def test_prior_rollout_and_decode_shapes(setup):
    config, params, _ = setup
    start = jnp.zeros((3, 10))
    actions = jnp.ones((3, 7, A))
    rollout = latent.prior_rollout(params, config, start, actions, jax.random.PRNGKey(6))
    assert rollout.shape == (3, 7, 10)
    assert not np.allclose(rollout[:, 0], rollout[:, 1])
    images = latent.decode(params, config, rollout)
    assert {name: image.shape for name, image in images.items()} == {n: (3, 7, SIZE, SIZE, 3) for n in SENSOR_NAMES}


def test_overfits_a_fixed_batch():
    """Adam on one fixed batch: the ELBO improves by a large margin within 60 steps."""
    config = tiny_config(inputs=("camera",), reconstruct=("camera",))
    params = latent.init_params(jax.random.PRNGKey(0), config, SPEC, A)
    batch = random_batch(seed=1)
    # A learnable image: a bright square whose position depends on the step.
    images = np.zeros((B, T, SIZE, SIZE, 3), np.uint8)
    for t in range(T):
        images[:, t, 2 * t:2 * t + 4, 3:9] = 255
    batch["camera"] = images
    optimizer = optax.adam(3e-3)

    @jax.jit
    def update(params, opt_state, key):
        (loss, _), grads = jax.value_and_grad(latent.elbo, has_aux=True)(params, config, batch, key)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, loss

    opt_state = optimizer.init(params)
    losses = []
    for step in range(60):
        params, opt_state, loss = update(params, opt_state, jax.random.PRNGKey(step))
        losses.append(float(loss))
    assert np.mean(losses[-5:]) < 0.6 * losses[0], (losses[0], losses[-5:])


def test_measurements_are_encoded_and_reconstructed():
    """A float32 measurement (the speedometer) feeds the features and adds its own Gaussian
    log-likelihood to the ELBO, which the model learns to raise."""
    config = tiny_config(measurements=("speed",))
    spec = {**SPEC, "speed": (1,)}
    params = latent.init_params(jax.random.PRNGKey(0), config, spec, A)
    assert set(params["measurement_encoders"]) == set(params["measurement_decoders"]) == {"speed"}
    batch = random_batch()
    batch["speed"] = np.linspace(0.0, 1.5, B * T, dtype=np.float32).reshape(B, T, 1)
    features = latent.encode(params, config, batch)
    moved = latent.encode(params, config, {**batch, "speed": batch["speed"] + 1.0})
    assert features.shape == (B, T, 8) and not np.allclose(features, moved)
    key = jax.random.PRNGKey(3)
    _, metrics = latent.elbo(params, config, batch, key)
    # The ELBO is the sum of every log-likelihood term minus KL1 (same key, same samples).
    total = sum(float(metrics[f"model/log_likelihood/{name}"]) for name in (*config.reconstruct, "speed"))
    np.testing.assert_allclose(float(metrics["model/elbo"]), total - float(metrics["model/kl1"]), rtol=1e-5)
    # A vector log-likelihood sums over the last axis only: N(0; 1, 2²) twice per row.
    per_value = -0.5 * (1.0 / 2.0) ** 2 - np.log(2.0) - 0.5 * np.log(2 * np.pi)
    np.testing.assert_allclose(latent.normal_log_likelihood(jnp.zeros((3, 2)), jnp.ones((3, 2)), 2.0, event_ndims=1),
                               [2 * per_value] * 3, rtol=1e-6)
    optimizer = optax.adam(3e-3)

    @jax.jit
    def adam_step(params, opt_state, key):
        updates, opt_state = optimizer.update(jax.grad(lambda p: latent.elbo(p, config, batch, key)[0])(params),
                                              opt_state)
        return optax.apply_updates(params, updates), opt_state

    opt_state = optimizer.init(params)
    for step in range(300):
        params, opt_state = adam_step(params, opt_state, jax.random.PRNGKey(step))
    _, trained = latent.elbo(params, config, batch, key)
    assert float(trained["model/mae/speed"]) < 0.5 * float(metrics["model/mae/speed"])
    with pytest.raises(ValueError, match="camera"):
        latent.check_config(tiny_config(measurements=("camera",)))


def test_class_weighted_mask_likelihood_matches_hand_computation():
    # A 1x2 mask: a vehicle pixel (0, 1, 0) and an off-road one (0, 0, 0), decoded as 0.5 grey:
    # every channel is 0.5 off, log-density c = -0.5 (0.5 / std)² - log std - log(2π)/2.
    target = jnp.array([[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]])           # (S=1, S=2, 3)
    mean = jnp.full((1, 2, 3), 0.5)
    std = np.sqrt(0.1)
    c = -0.5 * (0.5 / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    weighted = tiny_config(mask_class_weights=dict(vehicle=3.0))
    np.testing.assert_allclose(latent.image_log_likelihood(weighted, "birdeye", target, mean), 12 * c, rtol=1e-6)
    np.testing.assert_allclose(latent.image_log_likelihood(tiny_config(), "birdeye", target, mean), 6 * c, rtol=1e-6)
    np.testing.assert_allclose(latent.image_log_likelihood(weighted, "camera", target, mean), 6 * c, rtol=1e-6)


def test_default_levers_give_the_plain_elbo_bit_for_bit(setup):
    config, params, _ = setup
    batch, key = random_batch(3), jax.random.PRNGKey(4)
    loss, metrics = latent.elbo(params, config, batch, key)
    features = latent.encode(params, config, batch)
    latents, stats = latent.posterior(params, config, features, batch["action"], batch["is_first"], key)
    kl = latent.kl_diag_normal(stats["post_mean"], stats["post_std"], stats["prior_mean"], stats["prior_std"])
    ll = sum(latent.normal_log_likelihood(batch[name].astype(jnp.float32) / 255.0, mean, config.likelihood_std)
             for name, mean in latent.decode(params, config, latents).items())
    plain = -jnp.mean(jnp.sum(ll - kl, axis=1))
    assert np.asarray(loss).tobytes() == np.asarray(plain).tobytes()
    assert float(metrics["model/loss"]) == -float(metrics["model/elbo"])
    # Vehicles weighted 4x: the loss drops by 3x the vehicle pixels' log-density (classes of the
    # true mask by nearest colour; random images hold every class).
    weighted, _ = latent.elbo(params, merge_config(config, {"mask_class_weights": {"vehicle": 4.0}}), batch, key)
    target = batch["birdeye"].astype(np.float32) / 255.0
    per_pixel = latent.normal_log_likelihood(target, latent.decode(params, config, latents)["birdeye"],
                                             config.likelihood_std, event_ndims=1)  # (B, T, S, S)
    vehicle = np.asarray(pixel_classes(target)) == CLASSES.index("vehicle")
    assert vehicle.mean() > 0.05
    expected = plain - 3.0 * np.sum(np.where(vehicle, per_pixel, 0.0)) / B
    np.testing.assert_allclose(weighted, expected, rtol=1e-4)


def test_kl_balance_and_free_nats_match_hand_gradients():
    # q = N(1, 1), p = N(0, 1): KL = 0.5, dKL/dmean_q = 1, dKL/dmean_p = -1.
    def objective(means, **levers):
        stats = dict(post_mean=means[:1][None], post_std=jnp.ones((1, 1)),
                     prior_mean=means[1:][None], prior_std=jnp.ones((1, 1)))
        kl1 = latent.kl_diag_normal(stats["post_mean"], stats["post_std"], stats["prior_mean"], stats["prior_std"])
        return jnp.sum(latent.kl_objective(tiny_config(**levers), stats, kl1))

    means = jnp.array([1.0, 0.0])
    for levers, value, grads in [(dict(), 0.5, [1.0, -1.0]),
                                 (dict(kl_balance=0.8), 0.5, [0.4, -1.6]),      # 2·0.2, 2·0.8
                                 (dict(kl_balance=0.8, free_nats=1.0), 1.0, [0.0, 0.0]),
                                 (dict(free_nats=0.25), 0.5, [1.0, -1.0])]:
        v, g = jax.value_and_grad(lambda m: objective(m, **levers))(means)
        np.testing.assert_allclose(v, value, rtol=1e-6)
        np.testing.assert_allclose(g, grads, rtol=1e-6, atol=1e-7)
    for bad, match in [(dict(kl_balance=1.5), "kl_balance"), (dict(free_nats=-1.0), "free_nats"),
                       (dict(mask_class_weights=dict(vehicle=-2.0)), "mask_class_weights")]:
        with pytest.raises(ValueError, match=match):
            latent.check_config(tiny_config(**bad))


def test_decoding_a_subset_of_frames_is_the_scaled_sum_over_those_frames():
    """decode_frames=K: the image log-likelihood is T/K times the sum over K distinct frames per
    window (the full decoding's per-frame terms at the drawn indices); K = T is the full ELBO."""
    config, subset = tiny_config(), tiny_config(decode_frames=2)
    params = latent.init_params(jax.random.PRNGKey(0), config, SPEC, A)
    batch, key = random_batch(3), jax.random.PRNGKey(5)
    frames, scale = latent.decoded_frames(subset, B, T, key)
    assert frames.shape == (B, 2) and scale == T / 2
    assert all(len(set(row)) == 2 for row in np.asarray(frames).tolist())  # distinct frames per window
    _, metrics, latents = latent.elbo_terms(params, config, batch, key)
    _, subset_metrics, subset_latents = latent.elbo_terms(params, subset, batch, key)
    np.testing.assert_array_equal(latents, subset_latents)   # same posterior samples
    decoded = latent.decode(params, config, latents)
    for name in SENSOR_NAMES:
        per_frame = latent.image_log_likelihood(config, name, batch[name].astype(np.float32) / 255.0,
                                                decoded[name])  # (B, T)
        expected = scale * np.take_along_axis(np.asarray(per_frame), np.asarray(frames), axis=1).sum(1).mean()
        np.testing.assert_allclose(subset_metrics[f"model/log_likelihood/{name}"], expected, rtol=1e-5)
    np.testing.assert_allclose(subset_metrics["model/kl1"], metrics["model/kl1"], rtol=1e-6)
    full = latent.elbo_terms(params, tiny_config(decode_frames=T), batch, key)[1]
    assert float(full["model/loss"]) == float(metrics["model/loss"])
    with pytest.raises(ValueError, match="decode_frames"):
        latent.check_config(tiny_config(decode_frames=-1))


def test_lidar_vehicle_weight_matches_hand_computation():
    # The 1x2 images of the mask test: the mask shows a vehicle at pixel 0 and off-road at pixel 1;
    # the lidar, decoded 0.5 off everywhere, has its log-density at pixel 0 weighted 4x.
    mask = jnp.array([[[0.0, 1.0, 0.0], [0.0, 0.0, 0.0]]])             # (S=1, S=2, 3)
    lidar, mean = jnp.zeros((1, 2, 3)), jnp.full((1, 2, 3), 0.5)
    std = np.sqrt(0.1)
    c = -0.5 * (0.5 / std) ** 2 - np.log(std) - 0.5 * np.log(2 * np.pi)
    weighted = tiny_config(lidar_vehicle_weight=4.0)
    np.testing.assert_allclose(latent.image_log_likelihood(weighted, "lidar", lidar, mean, mask), (12 + 3) * c,
                               rtol=1e-6)
    np.testing.assert_allclose(latent.image_log_likelihood(tiny_config(), "lidar", lidar, mean, mask), 6 * c, rtol=1e-6)
    np.testing.assert_allclose(latent.image_log_likelihood(weighted, "camera", lidar, mean, mask), 6 * c, rtol=1e-6)
    with pytest.raises(ValueError, match="lidar_vehicle_weight"):
        latent.check_config(tiny_config(lidar_vehicle_weight=-1.0))
    with pytest.raises(ValueError, match="needs 'lidar'"):
        latent.check_config(tiny_config(lidar_vehicle_weight=2.0, reconstruct=("camera", "lidar")))
