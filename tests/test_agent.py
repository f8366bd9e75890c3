"""Latent SAC: one compiled train step, determinism, validation, stop-gradients, acting, learning check."""

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jax_interp_drive import latent, latent_sac, sac
from jax_interp_drive.envs.sensors import SENSOR_NAMES

import toy_task
from synthetic import random_batch as synthetic_batch

SIZE, B, M, T1, A = 16, 6, 3, 4, 2
TINY = dict(image_size=SIZE, z1_dim=4, z2_dim=8, feature_dim=16, hidden_dim=32, batch_size=B, model_batch=M,
            seq_len=T1)
SPEC = {name: (SIZE, SIZE, 3) for name in SENSOR_NAMES}


def make_batch(seed: int = 0) -> dict[str, np.ndarray]:
    batch = synthetic_batch(SPEC, (B, T1), seed, A)
    batch["is_first"][1, 2] = True
    batch["is_first"][2, -1] = True  # no valid last transition in window 2
    batch["is_terminal"][3, -1] = True
    return batch


def new_state(seed: int = 0) -> latent_sac.AgentState:
    return latent_sac.init(jax.random.PRNGKey(seed), TINY, SPEC, A)


def test_default_config_is_the_paper():
    config = latent_sac.default_config()
    assert (config.z1_dim, config.z2_dim, config.batch_size, config.model_batch, config.seq_len) == (32, 256, 256, 32, 11)
    assert tuple(config.inputs) == ("camera", "lidar") and "birdeye" in config.reconstruct
    np.testing.assert_allclose(config.likelihood_std, np.sqrt(0.1))


def test_narrow_widths_and_frame_subset_train_with_one_compilation():
    config = dict(TINY, encoder_channels=(4, 8, 8, 8), decoder_channels=(8, 8, 8, 4), decode_frames=2)
    state = latent_sac.init(jax.random.PRNGKey(0), config, SPEC, A)
    encoder = state.model.params["encoders"]["camera"]["params"]
    assert encoder["Conv_1"]["kernel"].shape == (3, 3, 4, 8)
    assert state.model.params["decoders"]["birdeye"]["params"]["VectorConvTranspose_0"]["kernel"].shape[-1] == 8
    before = latent_sac._train_step_jit._cache_size()
    for step in range(3):
        state, metrics = latent_sac.train_step(state, make_batch(step), jax.random.PRNGKey(step))
    assert latent_sac._train_step_jit._cache_size() - before == 1
    assert float(metrics["loss/finite"]) == 1.0


def test_train_step_compiles_once_and_is_deterministic():
    batch = make_batch()
    before = latent_sac._train_step_jit._cache_size()
    state_a, state_b = new_state(), new_state()
    metrics_a = []
    for step in range(3):
        state_a, metrics = latent_sac.train_step(state_a, make_batch(step), jax.random.PRNGKey(step))
        metrics_a.append(metrics)
    assert latent_sac._train_step_jit._cache_size() - before <= 1  # at most this config's one compilation
    assert int(state_a.step) == 3
    for name, value in metrics_a[-1].items():
        assert value.shape == () and value.dtype == jnp.float32, name
    assert float(metrics_a[-1]["loss/finite"]) == 1.0
    assert 0.0 < float(metrics_a[-1]["batch/valid_fraction"]) < 1.0  # window 2 has weight 0
    for step in range(3):
        state_b, metrics = latent_sac.train_step(state_b, make_batch(step), jax.random.PRNGKey(step))
    assert latent_sac._train_step_jit._cache_size() - before <= 1
    for name in metrics:
        assert float(metrics[name]) == float(metrics_a[-1][name]), name
    jax.tree.map(np.testing.assert_array_equal, state_a.model.params, state_b.model.params)
    # Every parameter group moved; the target critic moved by Polyak averaging only.
    fresh = new_state()
    groups = lambda s: {"model": s.model.params, "actor": s.actor.params, "critic": s.critic.params,
                        "alpha": s.alpha.params, "target_critic": s.target["critic"]}
    for group, (moved, initial) in {g: (groups(state_a)[g], groups(fresh)[g]) for g in groups(fresh)}.items():
        delta = jax.tree.map(lambda a, b: a - b, moved, initial)
        assert float(optax.tree.norm(delta)) > 0.0, group
    target_delta = optax.tree.norm(jax.tree.map(jnp.subtract, state_a.target["critic"], fresh.critic.params))
    online_delta = optax.tree.norm(jax.tree.map(jnp.subtract, state_a.critic.params, fresh.critic.params))
    assert float(target_delta) < 0.1 * float(online_delta)
    del batch


def test_sac_transition_flags():
    batch = make_batch()
    latents = jnp.arange(B * T1 * 3, dtype=jnp.float32).reshape(B, T1, 3)
    transition = sac.window_transitions(latents, batch, 0.9)
    np.testing.assert_array_equal(transition.latent, latents[:, -2])
    np.testing.assert_array_equal(transition.next_latent, latents[:, -1])
    np.testing.assert_allclose(transition.discount, [0.9, 0.9, 0.9, 0.0, 0.9, 0.9])
    np.testing.assert_array_equal(transition.weight, [1, 1, 0, 1, 1, 1])
    truncated = dict(batch, is_truncated=np.ones((B, T1), bool))  # truncation still bootstraps
    np.testing.assert_allclose(sac.window_transitions(latents, truncated, 0.9).discount, transition.discount)


def test_sac_networks_are_built_once_per_config():
    a, b = new_state(0).config, new_state(1).config   # equal configs, different parameters
    assert sac.networks(a, A) is sac.networks(b, A)
    assert sac.networks(a, A).actor.hidden_dim == TINY["hidden_dim"]
    assert sac.networks(a, A + 1) is not sac.networks(a, A)


def test_sac_losses_do_not_reach_the_model():
    state = new_state()
    batch = jax.tree.map(jnp.asarray, make_batch())
    networks = sac.networks(state.config, A)

    def sac_losses(model_params):
        _, _, latents = latent.elbo_terms(model_params, state.config, batch, jax.random.PRNGKey(0))
        transition = sac.window_transitions(latents, batch, 0.99)
        critic, _ = sac.critic_loss(state.critic.params, state.target["critic"], state.actor.params,
                                    state.alpha.params, networks, transition, jax.random.PRNGKey(1))
        actor, _ = sac.actor_loss(state.actor.params, state.critic.params, state.alpha.params, networks,
                                  transition.latent, transition.weight, jax.random.PRNGKey(2))
        return critic + actor

    grads = jax.jit(jax.grad(sac_losses))(state.model.params)
    assert float(optax.tree.norm(grads)) == 0.0


def test_batch_validation_names_the_problem():
    state = new_state()
    batch = make_batch()
    with pytest.raises(ValueError, match="lidar"):
        latent_sac.train_step(state, {k: v for k, v in batch.items() if k != "lidar"}, jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="camera"):
        latent_sac.train_step(state, dict(batch, camera=batch["camera"][:, :, :8]), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="birdeye.*dtype"):
        latent_sac.train_step(state, dict(batch, birdeye=batch["birdeye"].astype(np.float32)), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="reward"):
        latent_sac.train_step(state, dict(batch, reward=batch["reward"][:, :2]), jax.random.PRNGKey(0))
    with pytest.raises(ValueError, match="unknown config key"):
        latent_sac.init(jax.random.PRNGKey(0), {"zdim": 3}, SPEC, A)
    with pytest.raises(ValueError, match="birdeye"):
        latent_sac.init(jax.random.PRNGKey(0), TINY, {"camera": (SIZE, SIZE, 3), "lidar": (SIZE, SIZE, 3)}, A)
    with pytest.raises(ValueError, match="camera"):
        latent_sac.init(jax.random.PRNGKey(0), TINY, dict(SPEC, camera=(32, 32, 3)), A)


def test_act_decode_predict_batched_and_unbatched():
    space = gym.spaces.Dict({name: gym.spaces.Box(0, 255, (SIZE, SIZE, 3), np.uint8) for name in SENSOR_NAMES})
    state = latent_sac.init(jax.random.PRNGKey(0), TINY, space, A)  # a gymnasium Dict space works as the spec
    rng = np.random.default_rng(0)
    observation = {name: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for name in SENSOR_NAMES}
    filter_state = latent_sac.initial_filter_state(state)
    action, filter_state = latent_sac.act(state, filter_state, observation, np.zeros(A, np.float32), True,
                                     jax.random.PRNGKey(1))
    assert action.shape == (A,) and filter_state.latent.shape == (12,)
    assert bool(jnp.all(jnp.abs(action) < 1.0))
    # is_first ignores the previous latent; otherwise the previous latent matters.
    garbage = latent_sac.FilterState(latent=jnp.full((12,), 7.0))
    key = jax.random.PRNGKey(2)
    first_a = latent_sac.act(state, filter_state, observation, action, True, key)[1].latent
    first_b = latent_sac.act(state, garbage, observation, action, True, key)[1].latent
    np.testing.assert_allclose(first_a, first_b)
    next_a = latent_sac.act(state, filter_state, observation, action, False, key)[1].latent
    next_b = latent_sac.act(state, garbage, observation, action, False, key)[1].latent
    assert not np.allclose(next_a, next_b)
    deterministic = [latent_sac.act(state, filter_state, observation, action, False, jax.random.PRNGKey(s),
                               deterministic=True)[0] for s in (3, 4)]
    assert deterministic[0].shape == (A,)
    # Batched over N = 3 environments.
    batched = {name: np.stack([image] * 3) for name, image in observation.items()}
    actions, batched_state = latent_sac.act(state, latent_sac.initial_filter_state(state, (3,)), batched,
                                       np.zeros((3, A), np.float32), np.array([True, False, True]), key)
    assert actions.shape == (3, A) and batched_state.latent.shape == (3, 12)
    with pytest.raises(ValueError, match="prev_action"):
        latent_sac.act(state, filter_state, observation, np.zeros(5, np.float32), False, key)
    images = latent_sac.decode(state, batched_state.latent)
    assert {name: image.shape for name, image in images.items()} == {n: (3, SIZE, SIZE, 3) for n in SENSOR_NAMES}
    assert all(float(image.min()) >= 0.0 and float(image.max()) <= 1.0 for image in images.values())
    rollout = latent_sac.predict(state, batched_state.latent, jnp.zeros((3, 5, A)), key)
    assert rollout.shape == (3, 5, 12)


TOY = dict(inputs=("camera",), reconstruct=("camera",), image_size=16, z1_dim=8, z2_dim=32, feature_dim=32,
           hidden_dim=64, batch_size=32, model_batch=8, seq_len=4, model_lr=1e-3, actor_lr=1e-3, critic_lr=1e-3,
           alpha_lr=1e-3, gamma=0.8, tau=0.02, init_log_alpha=-2.3)


@pytest.mark.slow
def test_agent_beats_random_policy_on_point_mass():
    state = toy_task.train(TOY, env_steps=1000, random_steps=300, seed=0)
    rng = np.random.default_rng(1)
    random_return = toy_task.evaluate(toy_task.PointMassEnv(16, seed=123), lambda *_: rng.uniform(-1, 1, 2), 10)
    agent_return = toy_task.evaluate(toy_task.PointMassEnv(16, seed=123),
                                     toy_task.policy(latent_sac, state, jax.random.PRNGKey(5)), 10)
    assert agent_return > random_return + 5.0, (agent_return, random_return)


def test_n_step_returns_over_several_transitions_hand_computed():
    # One window of L = 6 steps; latents and actions hold their step index. Starts j = 2, 3, 4
    # (3 transitions, 2-step returns, γ = 0.5).
    latents = jnp.arange(6, dtype=jnp.float32)[None, :, None]
    batch = {"reward": jnp.array([[0.0, 1, 2, 3, 4, 5]]), "action": latents,
             "is_first": jnp.array([[1, 0, 0, 1, 0, 0]], bool),
             "is_terminal": jnp.zeros((1, 6), bool)}
    t = jax.tree.map(np.asarray, sac.window_transitions(latents, batch, 0.5, num_transitions=3, n_step=2))
    np.testing.assert_array_equal(t.latent.ravel(), [1, 2, 3])
    np.testing.assert_array_equal(t.action.ravel(), [2, 3, 4])
    # j=2 stops at the episode start at 3 (a truncation: bootstrap from z[2]); j=3 is a first
    # step (weight 0); j=4 is a full 2-step return 4 + 0.5·5 bootstrapped from z[5].
    np.testing.assert_allclose(t.reward[[0, 2]], [2.0, 6.5])
    np.testing.assert_array_equal(t.next_latent.ravel()[[0, 2]], [2, 5])
    np.testing.assert_allclose(t.discount[[0, 2]], [0.5, 0.25])
    np.testing.assert_array_equal(t.weight, [1, 0, 1])
    # A terminal at step 4: no bootstrap from it, and nothing after it counts.
    batch.update(is_first=jnp.array([[1, 0, 0, 0, 0, 1]], bool),
                 is_terminal=jnp.array([[0, 0, 0, 0, 1, 0]], bool))
    t = sac.window_transitions(latents, batch, 0.5, num_transitions=3, n_step=2)
    np.testing.assert_allclose(t.reward, [2 + 0.5 * 3, 3 + 0.5 * 4, 4])
    np.testing.assert_array_equal(t.next_latent.ravel(), [3, 4, 4])
    np.testing.assert_allclose(t.discount, [0.25, 0.0, 0.0])


def test_sac_transitions_and_n_step_must_fit_the_window():
    with pytest.raises(ValueError, match="sac_transitions \\+ n_step <= seq_len"):
        latent_sac.init(jax.random.PRNGKey(0), dict(TINY, sac_transitions=3, n_step=2), SPEC, A)
    state = latent_sac.init(jax.random.PRNGKey(0), dict(TINY, sac_transitions=2, n_step=2), SPEC, A)
    state, metrics = latent_sac.train_step(state, make_batch(), jax.random.PRNGKey(1))
    assert float(metrics["loss/finite"]) == 1.0


def test_actor_output_scale_zero_starts_the_policy_centred_in_every_state():
    rng = np.random.default_rng(0)
    observation = {name: rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8) for name in SENSOR_NAMES}
    actions = {}
    for scale in (1.0, 0.0):
        state = latent_sac.init(jax.random.PRNGKey(0), dict(TINY, actor_output_scale=scale), SPEC, A)
        filter_state = latent_sac.initial_filter_state(state)
        actions[scale] = np.asarray(latent_sac.act(state, filter_state, observation, np.zeros(A, np.float32),
                                                   True, jax.random.PRNGKey(1), deterministic=True)[0])
    assert np.abs(actions[1.0]).max() > 0.0
    np.testing.assert_array_equal(actions[0.0], np.zeros(A, np.float32))  # tanh of a zero mean
    state, metrics = latent_sac.train_step(state, make_batch(), jax.random.PRNGKey(2))
    assert float(metrics["loss/finite"]) == 1.0
    for bad in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="actor_output_scale must be a finite number >= 0"):
            latent_sac.init(jax.random.PRNGKey(0), dict(TINY, actor_output_scale=bad), SPEC, A)


def test_model_train_step_changes_only_the_model_and_raises_the_elbo():
    state = new_state()
    actor, critic = jax.tree.map(np.asarray, (state.actor.params, state.critic.params))  # donated
    batch = make_batch()
    elbos = []
    for step in range(15):
        state, metrics = latent_sac.model_train_step(state, batch, jax.random.PRNGKey(step))
        elbos.append(float(metrics["model/elbo"]))
    assert int(state.step) == 0                       # SAC updates counted apart
    jax.tree.map(np.testing.assert_array_equal, state.actor.params, actor)
    jax.tree.map(np.testing.assert_array_equal, state.critic.params, critic)
    assert np.mean(elbos[-3:]) > np.mean(elbos[:3]), elbos
    assert not any(name.split("/")[0] in ("critic", "actor", "alpha", "batch") for name in metrics)
