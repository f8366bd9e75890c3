"""Does the critic value the collisions it trained on?
`python -m experiments.diagnose_critic --run RUN_DIR [--step N] [--out FILE]`.

Reads the checkpoint's replay (inline runs of the latent agent). For every collision stored in it
(a terminal step whose reward is below ``-r_collision / 2``) it takes the window of ``seq_len``
steps that ends at the collision, filters it with the run's latent model (the posterior, as the
train step does) and evaluates the twin critic's min Q on the window's last
``mask_metrics.COLLISION_FRAMES`` transitions, against their discounted return-to-go, which the
window holds exactly because the episode ends at its last step. The same figure over the last
steps before each collision of an evaluation is ``collision_q_bias`` (``evaluation.approach_metrics``):
near 0 on the replay but large in evaluation means the critic fits the collisions it saw and does
not carry them to new scenes; large on both means it does not fit them. For scale, the same Q over
``--random_windows`` windows drawn uniformly from the replay, against their one-step target
``r + γ (1 − d) Q(z', tanh μ(z'))`` (the deterministic action, no entropy term).

Prints a table and writes the figures as JSON (default ``RUN_DIR/diagnosis_critic.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Mapping
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_interp_drive import latent, load_policy, mask_metrics, sac
from jax_interp_drive.checkpoint import Checkpointer
from jax_interp_drive.evaluation import discounted_returns
from jax_interp_drive.replay import collision_threshold


def collision_ends(data: Mapping[str, np.ndarray], seq_len: int, r_collision: float) -> np.ndarray:
    """Indices j of the stored collisions (terminal, reward < ``collision_threshold``) that end a
    window of ``seq_len`` steps inside the storage (j >= seq_len − 1)."""
    hit = np.asarray(data["is_terminal"]) & (np.asarray(data["reward"]) < collision_threshold(r_collision))
    ends = np.flatnonzero(hit)
    return ends[ends >= seq_len - 1]


def windows(data: Mapping[str, np.ndarray], ends: np.ndarray, seq_len: int) -> dict[str, np.ndarray]:
    """The windows ``[j − seq_len + 1, j]`` of every field: (N, seq_len, ...)."""
    rows = ends[:, None] + np.arange(1 - seq_len, 1)[None, :]  # (N, L)
    return {key: np.asarray(value)[rows] for key, value in data.items()}


def same_episode_to_end(is_first: np.ndarray, frames: int) -> np.ndarray:
    """(N, L) flags -> (N, frames): whether the transition into each of the last ``frames`` steps
    exists and belongs to the episode that ends the window (no ``is_first`` from it to the end)."""
    starts = np.flip(np.cumsum(np.flip(is_first[:, -frames:], axis=1), axis=1), axis=1)
    return starts == 0


def critic_on_windows(agent_state, batch: Mapping[str, np.ndarray], key: jax.Array) -> dict[str, np.ndarray]:
    """Posterior latents of the windows, and the critic's min Q of each transition into steps
    1 … L−1: ``q`` (N, L−1), ``next_q`` (N, L−1) = min Q(z_t, tanh μ(z_t)) at the next latent."""
    config = agent_state.config
    params = agent_state.model.params

    @jax.jit
    def run(batch, key):
        features = latent.encode(params, config, batch)  # (N, L, F)
        latents, _ = latent.posterior(params, config, features, batch["action"], batch["is_first"], key)
        q = sac.min_q(agent_state, latents[:, :-1], batch["action"][:, 1:])  # (N, L−1)
        next_action = sac.policy_action(agent_state, latents[:, 1:], key, deterministic=True)
        return q, sac.min_q(agent_state, latents[:, 1:], next_action)

    inputs = {name: jnp.asarray(batch[name]) for name in (*config.inputs, *config.measurements)}
    inputs.update(action=jnp.asarray(batch["action"]), is_first=jnp.asarray(batch["is_first"]))
    q, next_q = run(inputs, key)
    return {"q": np.asarray(q, np.float64), "next_q": np.asarray(next_q, np.float64)}


def diagnose(run_dir: str | Path, step: int | None = None, random_windows: int = 256, seed: int = 0) -> dict:
    """Every figure of the module docstring for the run in ``run_dir`` (its checkpoint ``step``,
    default the newest), as a dict."""
    run_dir = Path(run_dir)
    policy = load_policy(run_dir, step)
    if policy.agent != "latent_sac":
        raise ValueError(f"{run_dir} trains '{policy.agent}'; this diagnosis reads the latent agent's critic")
    if policy.config.train.actors.backend != "inline":
        raise ValueError(f"{run_dir} stored its replay in actor shards; this diagnosis reads an inline run's")
    config, frames = policy.agent_state.config, mask_metrics.COLLISION_FRAMES
    seq_len, gamma = config.seq_len, config.gamma
    with Checkpointer(run_dir / "checkpoints", read_only=True) as checkpointer:
        _, _, host = checkpointer.restore(lambda info: jax.eval_shape(lambda: policy.agent_state), policy.step)
    data = host["replay"]["data"]
    stored = len(data["reward"])
    ends = collision_ends(data, seq_len, float(policy.config.env.reward.r_collision))
    key_collision, key_random = jax.random.split(jax.random.key(seed))
    result = {"run": str(run_dir), "step": policy.step, "replay_steps": float(stored),
              "collisions": float(len(ends)), "frames": float(frames), "gamma": gamma}
    if len(ends):
        batch = windows(data, ends, seq_len)
        q = critic_on_windows(policy.agent_state, batch, key_collision)["q"][:, -frames:]  # (N, K)
        bias = q - discounted_returns(batch["reward"], gamma)[:, -frames:]  # (N, K)
        same_episode = same_episode_to_end(batch["is_first"], frames)  # (N, K)
        result.update({
            "collision_q_bias": float(bias[same_episode].mean()),
            # K steps before … the impact
            "collision_q_bias_by_step": [float(bias[same_episode[:, k], k].mean()) for k in range(frames)],
            "collision_q_mean": float(q[same_episode].mean()),
            "collision_reward_mean": float(batch["reward"][:, -1].mean())})
    valid_ends = np.arange(seq_len - 1, stored)
    if random_windows and valid_ends.size:
        rng = np.random.default_rng(seed)
        batch = windows(data, rng.choice(valid_ends, size=random_windows), seq_len)
        values = critic_on_windows(policy.agent_state, batch, key_random)
        alive = ~batch["is_first"][:, 1:]  # (N, L−1) a transition into the step exists
        target = batch["reward"][:, 1:] + gamma * (1.0 - batch["is_terminal"][:, 1:]) * values["next_q"]
        result.update({
            "random_windows": float(random_windows),
            "random_q_mean": float(values["q"][alive].mean()),
            "random_td_error_mean": float((values["q"] - target)[alive].mean()),
            "random_td_error_abs_mean": float(np.abs(values["q"] - target)[alive].mean()),
            "random_reward_mean": float(batch["reward"][:, 1:][alive].mean())})
    return result


def table(result: dict) -> str:
    """The figures as text, one line each."""
    return "\n".join(f"{key:32s} {value}" for key, value in result.items())


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="run directory (config.json, checkpoints/)")
    parser.add_argument("--step", type=int, default=None, help="checkpoint step (default: the newest)")
    parser.add_argument("--random_windows", type=int, default=256, help="uniform windows for scale")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="JSON file (default RUN/diagnosis_critic.json)")
    args = parser.parse_args(argv)
    try:
        result = diagnose(args.run, args.step, args.random_windows, args.seed)
    except (ValueError, OSError) as error:       # a bad run directory or checkpoint: one line
        sys.exit(f"error: {error}")
    out = Path(args.out) if args.out else Path(args.run) / "diagnosis_critic.json"
    out.write_text(json.dumps(result, indent=1))
    print(table(result))
    return result


if __name__ == "__main__":
    main()
