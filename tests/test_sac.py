"""SAC losses: targets by hand, stop-gradients, weights, temperature direction, Polyak."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from jax_interp_drive import sac
from jax_interp_drive.networks import Actor, TwinCritic

Z, A, N = 6, 2, 8


@pytest.fixture(scope="module")
def setup():
    networks = sac.Networks(actor=Actor(A, 16), critic=TwinCritic(16))
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    latent = jax.random.normal(keys[0], (N, Z))
    actor_params = networks.actor.init(keys[1], latent)
    critic_params = networks.critic.init(keys[2], latent, jnp.zeros((N, A)))
    target_params = networks.critic.init(keys[3], latent, jnp.zeros((N, A)))
    transition = sac.Transition(
        latent=latent, action=jax.random.uniform(keys[4], (N, A), minval=-1, maxval=1),
        reward=jax.random.normal(keys[5], (N,)), next_latent=latent[::-1],
        discount=jnp.full((N,), 0.99), weight=jnp.ones((N,)))
    return networks, actor_params, critic_params, target_params, transition


def test_weighted_mean():
    np.testing.assert_allclose(sac.weighted_mean(jnp.array([1.0, 3.0, 100.0]), jnp.array([1.0, 1.0, 0.0])), 2.0)
    assert float(sac.weighted_mean(jnp.array([5.0]), jnp.array([0.0]))) == 0.0


def test_critic_target_by_hand(setup):
    networks, actor_params, critic_params, target_params, transition = setup
    log_alpha, key = jnp.log(0.3), jax.random.PRNGKey(1)
    loss, metrics = sac.critic_loss(critic_params, target_params, actor_params, log_alpha, networks, transition, key)
    next_action, next_log_prob = sac.sample_action(networks, actor_params, transition.next_latent, key)
    next_q = networks.critic.apply(target_params, transition.next_latent, next_action)  # (2, N)
    target = transition.reward + 0.99 * (np.minimum(next_q[0], next_q[1]) - 0.3 * next_log_prob)
    q = networks.critic.apply(critic_params, transition.latent, transition.action)
    expected = 0.5 * np.mean((q[0] - target) ** 2) + 0.5 * np.mean((q[1] - target) ** 2)
    np.testing.assert_allclose(loss, expected, rtol=1e-5)
    np.testing.assert_allclose(metrics["critic/target_q"], np.mean(target), rtol=1e-5)
    # At a terminal (discount 0) the target is the reward alone.
    terminal = transition._replace(discount=jnp.zeros((N,)))
    _, metrics = sac.critic_loss(critic_params, target_params, actor_params, log_alpha, networks, terminal, key)
    np.testing.assert_allclose(metrics["critic/target_q"], np.mean(transition.reward), rtol=1e-5)


def test_zero_weight_transitions_do_not_count(setup):
    networks, actor_params, critic_params, target_params, transition = setup
    weight = jnp.ones((N,)).at[0].set(0.0)
    masked = transition._replace(weight=weight)
    changed = masked._replace(reward=masked.reward.at[0].add(1000.0))
    args = (target_params, actor_params, jnp.zeros(()), networks)
    loss_a, _ = sac.critic_loss(critic_params, *args, masked, jax.random.PRNGKey(2))
    loss_b, _ = sac.critic_loss(critic_params, *args, changed, jax.random.PRNGKey(2))
    np.testing.assert_allclose(loss_a, loss_b, rtol=1e-6)


def test_critic_loss_does_not_move_actor_or_target(setup):
    networks, actor_params, critic_params, target_params, transition = setup
    grads, _ = jax.grad(sac.critic_loss, argnums=(0, 1, 2, 3), has_aux=True)(
        critic_params, target_params, actor_params, jnp.zeros(()), networks, transition, jax.random.PRNGKey(3))
    critic_grad, target_grad, actor_grad, alpha_grad = grads
    assert float(optax.tree.norm(critic_grad)) > 0.0
    assert float(optax.tree.norm(target_grad)) == 0.0
    assert float(optax.tree.norm(actor_grad)) == 0.0
    assert float(alpha_grad) == 0.0


def test_actor_loss_moves_only_the_actor_and_raises_q(setup):
    networks, actor_params, critic_params, _, transition = setup
    loss_fn = lambda params: sac.actor_loss(params, critic_params, jnp.log(0.01), networks, transition.latent,
                                            transition.weight, jax.random.PRNGKey(4))[0]
    critic_grad = jax.grad(lambda c: sac.actor_loss(actor_params, c, 0.0, networks, transition.latent,
                                                    transition.weight, jax.random.PRNGKey(4))[0])(critic_params)
    assert float(optax.tree.norm(critic_grad)) > 0.0  # the critic's gradient exists but is not applied
    optimizer = optax.adam(1e-2)
    params, opt_state = actor_params, optimizer.init(actor_params)
    first = float(loss_fn(params))
    for _ in range(30):
        grads = jax.grad(loss_fn)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        params = optax.apply_updates(params, updates)
    assert float(loss_fn(params)) < first - 0.05


def test_alpha_moves_toward_target_entropy(setup):
    weight = jnp.ones((4,))
    low_entropy = jnp.full((4,), 3.0)  # log π = 3 ⇒ entropy −3 < target −2: α must grow
    grad = jax.grad(lambda la: sac.alpha_loss(la, low_entropy, -2.0, weight)[0])(jnp.zeros(()))
    np.testing.assert_allclose(grad, -(3.0 - 2.0))
    high_entropy = jnp.full((4,), -5.0)
    assert float(jax.grad(lambda la: sac.alpha_loss(la, high_entropy, -2.0, weight)[0])(jnp.zeros(()))) > 0


def test_polyak_update_by_hand():
    target = {"w": jnp.zeros(3), "b": jnp.ones(())}
    online = {"w": jnp.ones(3), "b": jnp.zeros(())}
    updated = sac.polyak_update(target, online, 0.005)
    np.testing.assert_allclose(updated["w"], 0.005)
    np.testing.assert_allclose(updated["b"], 0.995)
