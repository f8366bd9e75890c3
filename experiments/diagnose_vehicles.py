"""Where does the latent model lose the other vehicles?
`python -m experiments.diagnose_vehicles --run RUN_DIR [--episodes N] [--out FILE]`.

Drives the run's policy (``load_policy``, deterministic, at the train action repeat) on held-out
scenarios: reset seeds ``--first_seed`` + i (7 000 000 on: outside the train, validation and test
ranges of ``envs/scenarios.py``, so no training or evaluation saw them). At every step it keeps
(a) the filtered latent z, (b) the encoder features, (c) z1's posterior mean before sampling, the
true and decoded masks, and from the simulator the nearest vehicle ahead in view (forward
distance u and lateral offset v of the closest other vehicle with 0 < u <= view_m - ego_offset_m,
|v| <= view_m / 2). Then it measures:

- linear probes (ridge on standardised inputs, fitted on the first 70 % of episodes, scored on
  the rest): vehicle present (accuracy, balanced accuracy, against always guessing the majority),
  and on frames with one, its distance and lateral offset (held-out R²);
- how often windows of ``seq_len`` frames (the model's training windows) show a vehicle
  (>= ``--min_pixels`` vehicle pixels in the true mask), in the checkpoint's replay and in the
  collected episodes;
- the vehicle pixels' share of the mask's squared error (the Gaussian log-likelihood's data term)
  and of the mask's pixels;
- whether the decoder can draw vehicles at all: the bird-eye decoder alone, from the frozen
  filtered latents, fitted ``--fit_steps`` Adam steps on the training episodes' frames that show a
  vehicle; vehicle IoU and recall (``mask_metrics``) before and after, on those frames and on the
  held-out ones.

Prints a table and writes the figures as JSON (default ``RUN_DIR/diagnosis_vehicles.json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

from jax_interp_drive import envs, latent, load_policy, mask_metrics
from jax_interp_drive.checkpoint import Checkpointer

FIRST_SEED = 7_000_000
TRAIN_SHARE = 0.7           # of the episodes, for fitting the probes and the decoder
RIDGE = 1.0                 # ridge penalty on standardised inputs


def nearest_vehicle_ahead(env) -> tuple[bool, float, float]:
    """(present, forward u [m], lateral v [m]) of the closest other vehicle in view ahead."""
    urban, view = env.unwrapped, env.unwrapped.config.sensors
    ego = urban.ego
    forward = np.array([np.cos(ego.heading), np.sin(ego.heading)])
    right = np.array([-np.sin(ego.heading), np.cos(ego.heading)])
    best = (False, 0.0, 0.0)
    for vehicle in urban.traffic.road.vehicles:
        if vehicle is ego:
            continue
        offset = np.asarray(vehicle.position) - np.asarray(ego.position)
        u, v = float(offset @ forward), float(offset @ right)
        if 0 < u <= view.view_m - view.ego_offset_m and abs(v) <= view.view_m / 2 and (
                not best[0] or np.hypot(u, v) < np.hypot(best[1], best[2])):
            best = (True, u, v)
    return best


def collect(policy, episodes: int, first_seed: int, action_repeat: int) -> dict[str, np.ndarray]:
    """Per agent step of ``episodes`` episodes: episode index, latent (z), feature (F), z1
    posterior mean, true mask uint8, decoded mask float32, and the nearest vehicle ahead."""
    config, params = policy.agent_state.config, policy.agent_state.model.params
    names = tuple(config.inputs) + tuple(config.measurements)

    @jax.jit
    def representations(prev_latent, prev_action, observation, is_first):
        feature = latent.encode(params, config, observation)  # (F,)
        _, stats = latent.filter_step(params, config, prev_latent, prev_action, feature, is_first,
                                      jax.random.key(0))  # the mean does not depend on the key
        return feature, stats["post_mean"]

    env = policy.make_env(action_repeat)
    rows = {k: [] for k in ("episode", "latent", "feature", "post_mean", "true", "decoded", "present",
                            "distance", "lateral")}
    for episode in range(episodes):
        obs, _ = env.reset(seed=first_seed + episode)
        state, done = None, False
        while not done:
            prev_latent = policy.initial_state().filter.latent if state is None else state.filter.latent
            prev_action = np.zeros(policy.action_dim, np.float32) if state is None else state.prev_action
            inputs = {name: obs[name] for name in names}
            feature, post_mean = jax.device_get(representations(prev_latent, prev_action, inputs, state is None))
            action, state = policy.predict(obs, state, deterministic=True)
            present, u, v = nearest_vehicle_ahead(env)
            for key, value in (("episode", episode), ("latent", np.asarray(state.filter.latent)),
                               ("feature", feature), ("post_mean", post_mean), ("true", obs[mask_metrics.MASK]),
                               ("decoded", policy.decode(state)[mask_metrics.MASK]), ("present", present),
                               ("distance", u), ("lateral", v)):
                rows[key].append(value)
            obs, _, terminated, truncated, _ = env.step(action)
            done = terminated or truncated
    return {key: np.stack(values) for key, values in rows.items()}


def ridge(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray) -> np.ndarray:
    """Predictions on ``x_test`` of a ridge fit (inputs standardised on the training rows)."""
    mean, std = x_train.mean(0), x_train.std(0) + 1e-6
    a, b = (x_train - mean) / std, (x_test - mean) / std
    a, b = np.c_[a, np.ones(len(a))], np.c_[b, np.ones(len(b))]
    penalty = RIDGE * np.eye(a.shape[1])
    penalty[-1, -1] = 0.0  # no penalty on the intercept
    return b @ np.linalg.solve(a.T @ a + penalty, a.T @ y_train)


def r_squared(y: np.ndarray, prediction: np.ndarray) -> float:
    return float(1.0 - np.sum((y - prediction) ** 2) / max(np.sum((y - y.mean()) ** 2), 1e-12))


def probes(data: dict[str, np.ndarray], train: np.ndarray) -> dict[str, dict[str, float]]:
    """The vehicle-ahead probes of each representation, scored on the held-out frames."""
    test, present = ~train, data["present"]
    results = {}
    for name in ("latent", "feature", "post_mean"):
        x = data[name].astype(np.float64)
        guess = ridge(x[train], present[train].astype(np.float64), x[test]) > 0.5
        truth = present[test]
        recall = [np.mean(guess[truth == c] == c) for c in (True, False) if np.any(truth == c)]
        row = {"dim": float(x.shape[1]), "accuracy": float(np.mean(guess == truth)),
               "balanced_accuracy": float(np.mean(recall)),
               "majority_accuracy": float(max(np.mean(truth), 1 - np.mean(truth)))}
        fit, held = train & present, test & present
        if fit.sum() > 2 and held.sum() > 2:
            for target in ("distance", "lateral"):
                row[f"{target}_r2"] = r_squared(data[target][held], ridge(x[fit], data[target][fit], x[held]))
        results[name] = row
    return results


def vehicle_pixels(masks: np.ndarray, view) -> np.ndarray:
    """(N,) vehicle pixel counts of (N, S, S, 3) masks."""
    return np.sum(mask_metrics.mask_classes(masks, view) == mask_metrics.VEHICLE, axis=(-2, -1))


def window_share(pixels: np.ndarray, episodes: np.ndarray, seq_len: int, min_pixels: int) -> float:
    """Share of windows of ``seq_len`` consecutive frames of one episode with a vehicle in view."""
    shown = pixels >= min_pixels
    hits = [np.any(shown[start:start + seq_len]) for start in range(len(shown) - seq_len + 1)
            if episodes[start] == episodes[start + seq_len - 1]]
    return float(np.mean(hits)) if hits else float("nan")


def replay_windows(run_dir: Path, step: int, template, view, seq_len: int, min_pixels: int) -> dict[str, float]:
    """Vehicle frequency in the checkpoint's replay (inline runs): frames and windows."""
    with Checkpointer(run_dir / "checkpoints", read_only=True) as checkpointer:
        _, _, host = checkpointer.restore(lambda info: template, step)
    data = host["replay"]["data"]
    pixels = np.concatenate([vehicle_pixels(chunk, view) for chunk in np.array_split(
        np.asarray(data[mask_metrics.MASK]), max(1, len(data[mask_metrics.MASK]) // 2048))])
    episodes = np.cumsum(np.asarray(data["is_first"]))  # replay order; wrap-around ignored
    return {"replay_frames": float(len(pixels)), "replay_frame_share": float(np.mean(pixels >= min_pixels)),
            "replay_window_share": window_share(pixels, episodes, seq_len, min_pixels)}


def vehicle_metrics(decoded: np.ndarray, true_classes: np.ndarray, view) -> dict[str, float]:
    """Vehicle IoU and recall of decoded masks against true labels (frames with a vehicle)."""
    counts = mask_metrics.frame_counts(true_classes, mask_metrics.mask_classes(decoded, view),
                                       mask_metrics.ahead_region(view))
    metrics = mask_metrics.class_metrics(counts)
    return {k.split("/")[0]: metrics[k] for k in ("mask_iou/vehicle", "mask_recall/vehicle") if k in metrics}


def decoder_fit(policy, data: dict[str, np.ndarray], fit: np.ndarray, held: np.ndarray, view,
                steps: int, learning_rate: float) -> dict[str, dict[str, float]]:
    """The bird-eye decoder alone refitted on frozen latents of the ``fit`` frames: vehicle IoU
    and recall before / after on the ``fit`` and ``held`` frames."""
    config = policy.agent_state.config
    decoder = latent.modules(config).decoder
    params = policy.agent_state.model.params["decoders"][mask_metrics.MASK]
    z, target = jnp.asarray(data["latent"][fit]), jnp.asarray(data["true"][fit].astype(np.float32) / 255.0)
    optimizer = optax.adam(learning_rate)

    @jax.jit
    def update(params, opt_state):
        def loss(p):
            return -jnp.mean(latent.normal_log_likelihood(target, decoder.apply(p, z), config.likelihood_std))
        value, grads = jax.value_and_grad(loss)(params)
        updates, opt_state = optimizer.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), opt_state, value

    def scores(p):
        decode = jax.jit(lambda latents: jnp.clip(decoder.apply(p, latents), 0.0, 1.0))
        return {name: vehicle_metrics(np.asarray(decode(jnp.asarray(data["latent"][rows]))),
                                      mask_metrics.mask_classes(data["true"][rows], view), view)
                for name, rows in (("fit_frames", fit), ("held_out_frames", held)) if rows.any()}

    before, opt_state, losses = scores(params), optimizer.init(params), []
    for _ in range(steps if fit.any() else 0):
        params, opt_state, value = update(params, opt_state)
        losses.append(float(value))
    return {"before": before, "after": scores(params), "fit_frames": float(fit.sum()),
            "held_out_frames": float(held.sum()), "loss_first": losses[0] if losses else float("nan"),
            "loss_last": losses[-1] if losses else float("nan")}


def diagnose(run_dir: str | Path, episodes: int = 10, first_seed: int = FIRST_SEED, fit_steps: int = 300,
             learning_rate: float = 1e-3, min_pixels: int = 5, num_vehicles: int | None = None) -> dict:
    """Every figure of the module docstring for the run in ``run_dir``, as a dict (``num_vehicles``:
    the traffic of the collected episodes, default the run's)."""
    run_dir = Path(run_dir)
    policy = load_policy(run_dir)
    if num_vehicles is not None:
        policy.config.env.num_vehicles = num_vehicles
        envs.validate_config(policy.config.env)
    if "decode" not in policy.capabilities or mask_metrics.MASK not in policy.agent_state.config.reconstruct:
        raise ValueError(f"agent '{policy.agent}' of {run_dir} does not decode the bird-eye mask")
    if episodes < 2:
        raise ValueError(f"--episodes must be >= 2 (probes are scored on held-out episodes), got {episodes}")
    view, seq_len = policy.config.env.sensors, policy.agent_state.config.seq_len
    data = collect(policy, episodes, first_seed, policy.config.train.action_repeat)
    train = data["episode"] < max(1, int(round(TRAIN_SHARE * episodes)))
    true_classes = mask_metrics.mask_classes(data["true"], view)
    vehicle = true_classes == mask_metrics.VEHICLE  # (N, S, S)
    pixels = vehicle.sum(axis=(-2, -1))
    squared = np.sum((mask_metrics.unit_mask(data["decoded"]) - mask_metrics.unit_mask(data["true"])) ** 2, -1)
    shown = pixels >= min_pixels
    result = {
        "run": str(run_dir), "step": policy.step, "episodes": episodes, "first_seed": first_seed,
        "num_vehicles": policy.config.env.num_vehicles,
        "frames": float(len(pixels)), "frames_with_vehicle_ahead": float(data["present"].sum()),
        "frames_with_vehicle_pixels": float(shown.sum()),
        "probes": probes(data, train),
        "windows": {"seq_len": float(seq_len), "min_pixels": float(min_pixels),
                    "episode_frame_share": float(np.mean(shown)),
                    "episode_window_share": window_share(pixels, data["episode"], seq_len, min_pixels)},
        "likelihood": {"vehicle_pixel_share": float(vehicle.mean()),
                       "vehicle_squared_error_share": float(squared[vehicle].sum() / max(squared.sum(), 1e-12)),
                       "vehicle_squared_error_share_on_vehicle_frames":
                           float(squared[shown][vehicle[shown]].sum() / max(squared[shown].sum(), 1e-12))},
        "decoder_fit": decoder_fit(policy, data, train & shown, ~train & shown, view, fit_steps, learning_rate),
    }
    if policy.config.train.actors.backend == "inline":
        template = jax.eval_shape(lambda: policy.agent_state)
        result["windows"].update(replay_windows(run_dir, policy.step, template, view, seq_len, min_pixels))
    return result


def table(result: dict) -> str:
    """The figures as text, one line each."""
    lines = [f"{result['run']} at step {result['step']}: {result['episodes']} episodes among "
             f"{result['num_vehicles']} vehicles from seed "
             f"{result['first_seed']}, {result['frames']:.0f} frames, {result['frames_with_vehicle_ahead']:.0f} "
             f"with a vehicle ahead in view, {result['frames_with_vehicle_pixels']:.0f} with vehicle pixels",
             f"{'probe (held out)':<18}{'dim':>6}{'acc':>7}{'bal.acc':>9}{'majority':>10}{'dist R2':>9}{'lat R2':>8}"]
    for name, row in result["probes"].items():
        lines.append(f"{name:<18}{row['dim']:>6.0f}{row['accuracy']:>7.2f}{row['balanced_accuracy']:>9.2f}"
                     f"{row['majority_accuracy']:>10.2f}{row.get('distance_r2', float('nan')):>9.2f}"
                     f"{row.get('lateral_r2', float('nan')):>8.2f}")
    lines += [f"{key}: {value:.3f}" for group in ("windows", "likelihood") for key, value in result[group].items()]
    fit = result["decoder_fit"]
    lines.append(f"decoder refit on {fit['fit_frames']:.0f} frames with vehicles (loss {fit['loss_first']:.1f} -> "
                 f"{fit['loss_last']:.1f}), {fit['held_out_frames']:.0f} held out:")
    for when in ("before", "after"):
        for frames, row in fit[when].items():
            lines.append(f"  {when:<7}{frames:<16} vehicle IoU {row.get('mask_iou', float('nan')):.2f}  "
                         f"recall {row.get('mask_recall', float('nan')):.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--run", required=True, help="run directory")
    parser.add_argument("--episodes", type=int, default=10, help="held-out episodes (>= 2)")
    parser.add_argument("--first_seed", type=int, default=FIRST_SEED, help="reset seed of the first episode")
    parser.add_argument("--fit_steps", type=int, default=300, help="Adam steps of the decoder refit")
    parser.add_argument("--learning_rate", type=float, default=1e-3, help="of the decoder refit")
    parser.add_argument("--min_pixels", type=int, default=5, help="vehicle pixels for a frame to show a vehicle")
    parser.add_argument("--num_vehicles", type=int, default=None,
                        help="vehicles in the town (default: the run's env.num_vehicles)")
    parser.add_argument("--out", default=None, help="JSON file (default: RUN_DIR/diagnosis_vehicles.json)")
    args = parser.parse_args(argv)
    try:
        result = diagnose(args.run, args.episodes, args.first_seed, args.fit_steps, args.learning_rate,
                          args.min_pixels, args.num_vehicles)
    except (ValueError, OSError) as error:
        sys.exit(f"error: {error}")
    out = Path(args.out) if args.out else Path(args.run) / "diagnosis_vehicles.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(table(result))
    print(f"written: {out}")
    return result


if __name__ == "__main__":
    main()
