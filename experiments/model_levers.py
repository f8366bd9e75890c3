"""Which lever lets the latent model keep the other vehicles? The model alone, on a run's replay.

    python -m experiments.model_levers --run RUN_DIR [--levers preset,kl_balance,...] [--seeds 0,1]
        [--steps 2000] [--out FILE]

Restores the replay of a finished inline run (its latest checkpoint) and splits it by position:
windows that lie in the first ``--train_share`` of the stored steps train, windows in the rest
(later episodes, never trained on) are held out. For each lever (``LEVERS``: overrides of the
run's ``latent_sac`` group) and seed, a fresh latent model takes ``--steps`` ELBO-only Adam steps
(``latent_sac.model_train_step``, the model's part of the train step) on windows drawn from the
training part. Then the held-out steps, cut into consecutive windows, are filtered (encoder +
posterior, as the policy filters), every frame's latent is decoded, and the decoded bird-eye masks are scored against the
true ones with ``mask_metrics`` (IoU and recall per class, pooled over the frames that show it,
and the vehicles within 10 m ahead), the decoded masks' mean squared error (``mask_mse``) and the
ELBO's terms on the held-out windows.

No policy acts: this separates what the model can represent from what SAC does with it, at a
small fraction of a training run's cost. Prints one row per lever (mean over seeds, and each
seed) and writes the figures as JSON (default ``RUN_DIR/model_levers.json``).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from jax_interp_drive import latent, latent_sac, load_policy, mask_metrics
from jax_interp_drive.checkpoint import Checkpointer
from jax_interp_drive.config import load_config, merge_config
from jax_interp_drive.replay import SIDE_FIELDS

# name -> overrides of the latent_sac group (the run's group, e.g. the CPU preset, underneath)
LEVERS: dict[str, dict] = {
    "preset": {},
    "vehicle_weight1": {"mask_class_weights": {"vehicle": 1.0}},
    "vehicle_weight10": {"mask_class_weights": {"vehicle": 10.0}},
    "vehicle_weight30": {"mask_class_weights": {"vehicle": 30.0}},
    "vehicle_weight100": {"mask_class_weights": {"vehicle": 100.0}},
    "model_lr3e-4": {"model_lr": 3e-4},
    "kl_balance": {"kl_balance": 0.8, "free_nats": 1.0},
    "free_nats3": {"free_nats": 3.0},
    "z1_64": {"z1_dim": 64},
    "decode_all_frames": {"decode_frames": 0},
    "likelihood_std0.1": {"likelihood_std": 0.1},
    "kl_balance_vehicle_weight10": {"kl_balance": 0.8, "free_nats": 1.0, "mask_class_weights": {"vehicle": 10.0}},
}
REPORTED = ("mask_iou/vehicle", "mask_recall/vehicle", "mask_iou/vehicle_ahead", "mask_recall/vehicle_ahead",
            "mask_iou/route", "mask_iou/road", "mask_mse", "heldout/elbo", "heldout/kl1")


def restore_replay(run_dir: Path) -> tuple[dict, int]:
    """The replay's stored steps {field: (N, ...)} of the run's latest checkpoint, and its step."""
    config = load_config(run_dir)
    if config.train.actors.backend != "inline":
        raise ValueError(f"{run_dir} collected with train.actors.backend="
                         f"'{config.train.actors.backend}': only inline runs keep one replay in order")
    policy = load_policy(run_dir)
    template = jax.eval_shape(lambda: policy.agent_state)
    with Checkpointer(run_dir / "checkpoints", read_only=True) as checkpointer:
        step, _, host = checkpointer.restore(lambda info: template, policy.step)
    replay = host["replay"]
    if int(replay["head"]) != int(replay["size"]):
        raise ValueError(f"the replay of {run_dir} has wrapped around (capacity reached): its order "
                         f"is not the collection order, so a positional split would mix episodes")
    return {k: np.asarray(v) for k, v in replay["data"].items() if k not in SIDE_FIELDS}, step


def window_starts(data: dict, begin: int, end: int, seq_len: int, stride: int = 1) -> np.ndarray:
    """Start indices of the windows that lie inside [begin, end), every ``stride`` steps."""
    return np.arange(begin, max(begin, end - seq_len + 1), stride)


def gather(data: dict, starts: np.ndarray, seq_len: int) -> dict:
    """{field: (len(starts), seq_len, ...)} windows."""
    index = starts[:, None] + np.arange(seq_len)[None, :]
    return {k: v[index] for k, v in data.items()}


def lever_config(run_config, overrides: dict):
    """The run's ``latent_sac`` group with the lever's overrides, checked."""
    group = merge_config(run_config.latent_sac, overrides, name="latent_sac")
    latent_sac.check_config(group)
    return group


def heldout_scores(state, data: dict, starts: np.ndarray, sensors, chunk: int = 64) -> dict:
    """Decoded-mask metrics and ELBO terms over the held-out windows (every frame of each)."""
    config = state.config
    seq_len = config.seq_len

    @jax.jit
    def filter_and_decode(params, batch, key):
        features = latent.encode(params, config, batch)                  # (W, L, F)
        latents, _ = latent.posterior(params, config, features, batch["action"], batch["is_first"], key)
        mask = jnp.clip(latent.decode(params, config, latents)[mask_metrics.MASK], 0.0, 1.0)  # (W, L, S, S, 3)
        _, metrics, _ = latent.elbo_terms(params, config, batch, key)
        return mask, metrics

    ahead = mask_metrics.ahead_region(sensors)
    counts, squared, elbos, kls = [], [], [], []
    for i, first in enumerate(range(0, len(starts), chunk)):
        windows = gather(data, starts[first:first + chunk], seq_len)
        batch = {k: jnp.asarray(v) for k, v in windows.items()}
        mask, metrics = filter_and_decode(state.model.params, batch, jax.random.PRNGKey(i))
        decoded = np.asarray(mask).reshape(-1, *mask.shape[-3:])
        true = windows[mask_metrics.MASK].reshape(-1, *mask.shape[-3:])
        counts.append(mask_metrics.frame_counts(mask_metrics.mask_classes(true, sensors),
                                                mask_metrics.mask_classes(decoded, sensors), ahead))
        squared.append(np.mean((decoded - mask_metrics.unit_mask(true)) ** 2))
        metrics = jax.device_get(metrics)
        elbos.append(float(metrics["model/elbo"]))
        kls.append(float(metrics["model/kl1"]))
    result = mask_metrics.class_metrics(np.concatenate(counts))
    result.update({"mask_mse": float(np.mean(squared)), "heldout/elbo": float(np.mean(elbos)),
                   "heldout/kl1": float(np.mean(kls)), "heldout/windows": float(len(starts))})
    return result


def train_lever(run_config, overrides: dict, seed: int, data: dict, train_starts: np.ndarray,
                steps: int, spec: dict, action_dim: int) -> tuple:
    """A fresh model under the lever, ``steps`` model-only updates; (state, last metrics, seconds)."""
    group = lever_config(run_config, overrides)
    state = latent_sac.init(jax.random.PRNGKey(seed), group, spec, action_dim)
    rng = np.random.default_rng([seed, 2])
    key = jax.random.PRNGKey(seed + 1)
    started, metrics = time.perf_counter(), {}
    for _ in range(steps):
        batch = gather(data, rng.choice(train_starts, size=group.batch_size), group.seq_len)
        key, step_key = jax.random.split(key)
        state, metrics = latent_sac.model_train_step(state, batch, step_key)
    metrics = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if not all(np.isfinite(v) for v in metrics.values()):
        raise FloatingPointError(f"the model diverged under {overrides}, seed {seed}: {metrics}")
    return state, metrics, time.perf_counter() - started


def screen(run_dir: str | Path, levers: list[str], seeds: list[int], steps: int,
           train_share: float = 0.8) -> dict:
    """Every figure of the module docstring, as a dict."""
    run_dir = Path(run_dir)
    unknown = [name for name in levers if name not in LEVERS]
    if unknown:
        raise ValueError(f"unknown levers {unknown}; known: {sorted(LEVERS)}")
    if not 0.0 < train_share < 1.0:
        raise ValueError(f"--train_share must lie in (0, 1), got {train_share}")
    run_config = load_config(run_dir)
    if run_config.agent != "latent_sac":
        raise ValueError(f"{run_dir} trained '{run_config.agent}': the screen needs a latent_sac run")
    data, step = restore_replay(run_dir)
    seq_len, size = run_config.latent_sac.seq_len, len(data["action"])
    split = int(train_share * size)
    while split < size and not data["is_first"][split]:   # the held-out part starts an episode
        split += 1
    train_starts, held_starts = (window_starts(data, 0, split, seq_len),
                                 window_starts(data, split, size, seq_len, stride=seq_len))
    if len(train_starts) == 0 or len(held_starts) == 0:
        raise ValueError(f"the replay of {run_dir} ({size} steps) is too short to split at {train_share}")
    spec = {k: v.shape[1:] for k, v in data.items() if k not in ("action", "reward", "is_first",
                                                                   "is_terminal", "is_truncated")}
    action_dim = data["action"].shape[-1]
    sensors = run_config.env.sensors
    result = {"run": str(run_dir), "checkpoint_step": step, "replay_steps": size, "split_step": split,
              "train_windows": len(train_starts), "heldout_windows": len(held_starts),
              "model_steps": steps, "seeds": seeds, "levers": {}}
    for name in levers:
        per_seed = []
        for seed in seeds:
            state, metrics, seconds = train_lever(run_config, LEVERS[name], seed, data, train_starts,
                                                  steps, spec, action_dim)
            scores = heldout_scores(state, data, held_starts, sensors)
            scores.update({"train/elbo_last": metrics["model/elbo"], "seconds": round(seconds, 1)})
            per_seed.append(scores)
            print(f"{name} seed {seed}: " + ", ".join(f"{k}={scores.get(k, float('nan')):.3f}"
                                                    for k in REPORTED) + f" ({seconds:.0f} s)", flush=True)
        mean = {k: statistics.fmean(s[k] for s in per_seed) for k in per_seed[0] if all(k in s for s in per_seed)}
        result["levers"][name] = {"overrides": LEVERS[name], "mean": mean, "per_seed": per_seed}
    return result


def table(result: dict) -> str:
    header = "lever".ljust(28) + "".join(k.split("/")[-1][:14].rjust(15) for k in REPORTED)
    keys = "".ljust(28) + "".join(k.split("/")[0][:14].rjust(15) for k in REPORTED)
    rows = [keys, header]
    for name, entry in result["levers"].items():
        rows.append(name.ljust(28) + "".join(f"{entry['mean'].get(k, float('nan')):15.3f}" for k in REPORTED))
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="a finished inline latent_sac run directory")
    parser.add_argument("--levers", default=",".join(LEVERS), help=f"comma-separated subset of {sorted(LEVERS)}")
    parser.add_argument("--seeds", default="0,1", help="comma-separated model seeds")
    parser.add_argument("--steps", type=int, default=2000, help="model-only Adam steps per lever and seed")
    parser.add_argument("--train_share", type=float, default=0.8, help="share of the replay that trains")
    parser.add_argument("--out", default=None, help="JSON file (default: RUN_DIR/model_levers.json)")
    args = parser.parse_args(argv)
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")
    seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    result = screen(args.run, [s.strip() for s in args.levers.split(",") if s.strip()], seeds, args.steps,
                    args.train_share)
    print(table(result))
    out = Path(args.out) if args.out else Path(args.run) / "model_levers.json"
    out.write_text(json.dumps(result, indent=2))
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
