"""A toy image task for learning checks: a point mass that must reach the centre of a square.

Observation {"camera": uint8 (S, S, 3)}: the point is a red square, the goal a green square, each
``block`` pixels wide.
Action (2,) in [−1, 1] moves the point by ``speed · a``; reward −‖p − goal‖ per step; episodes are
cut after ``horizon`` steps (truncation, never terminal). Also a minimal training loop for the
agent, with a flat step store that follows the step convention (CONTRIBUTING.md).
"""

from __future__ import annotations

import jax
import numpy as np

from jax_interp_drive import latent_sac


class PointMassEnv:
    """Point mass in [−1, 1]² with a fixed goal at the centre, rendered to an S×S image."""

    def __init__(self, image_size: int = 16, horizon: int = 20, speed: float = 0.15, block: int = 4, seed: int = 0):
        self.image_size, self.horizon, self.speed, self.block = image_size, horizon, speed, block
        self.goal = np.zeros(2)
        self.rng = np.random.default_rng(seed)
        self.position, self.t = np.zeros(2), 0

    def _pixel(self, point: np.ndarray) -> tuple[int, int]:
        top_left = np.round((point + 1.0) / 2.0 * (self.image_size - self.block)).astype(int)
        col, row = np.clip(top_left, 0, self.image_size - self.block)
        return row, col

    def render(self) -> dict[str, np.ndarray]:
        image = np.zeros((self.image_size, self.image_size, 3), np.uint8)
        for point, channel in ((self.goal, 1), (self.position, 0)):
            row, col = self._pixel(point)
            image[row:row + self.block, col:col + self.block, channel] = 255
        return {"camera": image}

    def reset(self) -> dict[str, np.ndarray]:
        self.position, self.t = self.rng.uniform(-1.0, 1.0, 2), 0
        return self.render()

    def step(self, action: np.ndarray) -> tuple[dict[str, np.ndarray], float, bool]:
        """Returns (observation, reward, truncated)."""
        self.position = np.clip(self.position + self.speed * np.clip(action, -1.0, 1.0), -1.0, 1.0)
        self.t += 1
        reward = -float(np.linalg.norm(self.position - self.goal))
        return self.render(), reward, self.t >= self.horizon


class StepStore:
    """Flat store of steps; windows are slices of consecutive steps (they may cross episodes,
    with is_first marking the boundary)."""

    def __init__(self):
        self.steps = {name: [] for name in ("camera", "action", "reward", "is_first", "is_terminal")}

    def add(self, observation, action, reward, is_first):
        for name, value in (("camera", observation["camera"]), ("action", np.asarray(action, np.float32)),
                            ("reward", np.float32(reward)), ("is_first", is_first), ("is_terminal", False)):
            self.steps[name].append(value)

    def sample(self, rng: np.random.Generator, batch_size: int, length: int) -> dict[str, np.ndarray]:
        starts = rng.integers(0, len(self.steps["reward"]) - length + 1, batch_size)
        arrays = {name: np.asarray(values) for name, values in self.steps.items()}
        return {name: np.stack([array[s:s + length] for s in starts]) for name, array in arrays.items()}


def evaluate(env: PointMassEnv, policy, episodes: int) -> float:
    """Mean episode return of ``policy(observation, prev_action, is_first) -> action``."""
    returns = []
    for _ in range(episodes):
        observation, prev_action, is_first, total, done = env.reset(), np.zeros(2, np.float32), True, 0.0, False
        while not done:
            prev_action = policy(observation, prev_action, is_first)
            observation, reward, done = env.step(prev_action)
            total, is_first = total + reward, False
        returns.append(total)
    return float(np.mean(returns))


def policy(algo, state, key):
    """A stateful closure acting with ``algo``'s filter (stochastic, as in the paper), where
    ``algo`` is a module with the agent API (``latent_sac`` or a baseline)."""
    filter_state, keys = [algo.initial_filter_state(state)], iter(jax.random.split(key, 100_000))

    def act(observation, prev_action, is_first):
        action, filter_state[0] = algo.act(state, filter_state[0], observation, prev_action, is_first, next(keys))
        return np.asarray(action)

    return act


def train(config: dict, env_steps: int, random_steps: int, seed: int = 0):
    """Collects and trains one update per env step after ``random_steps``; returns the agent state."""
    env, rng = PointMassEnv(config["image_size"], seed=seed), np.random.default_rng(seed)
    key = jax.random.PRNGKey(seed)
    key, init_key = jax.random.split(key)
    state = latent_sac.init(init_key, config, {"camera": (config["image_size"],) * 2 + (3,)}, 2)
    store = StepStore()
    observation, prev_action, is_first = env.reset(), np.zeros(2, np.float32), True
    filter_state = latent_sac.initial_filter_state(state)
    for step in range(env_steps):
        store.add(observation, prev_action, 0.0 if is_first else store_reward, is_first)
        key, act_key, train_key = jax.random.split(key, 3)
        action, filter_state = latent_sac.act(state, filter_state, observation, prev_action, is_first, act_key)
        if step < random_steps:
            action = rng.uniform(-1.0, 1.0, 2).astype(np.float32)
        observation, store_reward, truncated = env.step(np.asarray(action))
        prev_action, is_first = np.asarray(action, np.float32), False
        if truncated:  # store the final observation, then start a new episode
            store.add(observation, prev_action, store_reward, False)
            observation, prev_action, is_first = env.reset(), np.zeros(2, np.float32), True
        if step >= random_steps:
            state, _ = latent_sac.train_step(state, store.sample(rng, config["batch_size"], config["seq_len"]), train_key)
    return state
