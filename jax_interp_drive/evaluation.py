"""Evaluation episodes, their metrics, and the interpretability metric e.

The paper evaluates every simulator tick (no action repeat) with the same stochastic policy as in
training; `deterministic=True` takes the mean action instead. The mask error of the paper is

    e = mean over frames of sum(|decoded_mask - true_mask|) / (W * H * C)

with both masks scaled to [0, 1].
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from collections.abc import Mapping

import jax
import numpy as np

from jax_interp_drive import acting, envs, mask_metrics, viz
from jax_interp_drive.config import write_atomic
from jax_interp_drive.envs import scenarios
from jax_interp_drive.envs.sensors import SENSOR_NAMES
from jax_interp_drive.envs.urban import COLLISION_KINDS, REWARD_TERMS

FIGURE_PANEL_PX = 128   # frames are enlarged to at least this many pixels across in figures
RED_LIGHT_WINDOW_S = 4.0   # a collision this soon after crossing a red stop line follows from it

MASK = "birdeye"


def mask_error(decoded: np.ndarray, true: np.ndarray) -> np.ndarray:
    """Per-frame mask error: sum |decoded - true| / (W·H·C).

    Args:
      decoded: (..., H, W, C) float in [0, 1] (clipped here) or uint8.
      true: (..., H, W, C) uint8 in [0, 255] or float in [0, 1].
    Returns:
      (...,) float64 errors in [0, 1].
    """
    if decoded.shape != true.shape:
        raise ValueError(f"mask shapes differ: decoded {decoded.shape} vs true {true.shape}")
    return np.abs(_unit(decoded) - _unit(true)).mean(axis=(-3, -2, -1))


def _unit(image: np.ndarray) -> np.ndarray:
    """Images as float64 in [0, 1]: uint8 divided by 255, floats clipped."""
    if image.dtype == np.uint8:
        return image.astype(np.float64) / 255.0
    return np.clip(image.astype(np.float64), 0.0, 1.0)


@dataclasses.dataclass
class Episode:
    """What one evaluation episode recorded (frames only where asked for)."""

    ret: float
    discounted_return: float
    length: int                                    # policy steps (frames recorded)
    collision: bool
    route_completed: bool
    route_progress: float
    mask_errors: list[float]
    true_frames: dict[str, list[np.ndarray]]       # name -> [(H, W, 3) uint8], all or the last few
    decoded_frames: dict[str, list[np.ndarray]]    # name -> [(H, W, 3) uint8], aligned with them
    latents: list[np.ndarray]                      # [(z,)] filtered latents (recorded episodes)
    actions: list[np.ndarray]                      # [(A,)] action taken after each latent
    # Diagnostics, one entry per step: the critic's Q(z_t, a_t) (agents with ``q_value``), the
    # reward, steering and acceleration actions, speed [m/s] and lateral offset [m] after it.
    q_values: list[float] = dataclasses.field(default_factory=list)
    rewards: list[float] = dataclasses.field(default_factory=list)
    steering: list[float] = dataclasses.field(default_factory=list)
    acceleration: list[float] = dataclasses.field(default_factory=list)
    speeds: list[float] = dataclasses.field(default_factory=list)
    lateral_offsets: list[float] = dataclasses.field(default_factory=list)
    reward_terms: dict[str, float] = dataclasses.field(default_factory=dict)  # episode sums
    out_of_lane: bool = False
    ticks: int = 0
    # Per-class mask metrics (mask_metrics.py): [I, T, D] counts (K, 3) and e's sums per frame; for a
    # collision, per kept frame, whether a true vehicle was in view, decoded and drawn.
    mask_counts: list[np.ndarray] = dataclasses.field(default_factory=list)
    mask_class_errors: list[np.ndarray] = dataclasses.field(default_factory=list)  # (len(CLASSES), 2) per frame
    collision_marks: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
    seed: int = -1                                 # the reset seed (the scenario)
    route_type: str = ""                           # scenarios.route_type of its planned route
    # The episode's tick count after each step in which the ego crossed a red stop line, and
    # whether it collided within RED_LIGHT_WINDOW_S of such a crossing.
    red_light_ticks: list[int] = dataclasses.field(default_factory=list)
    collision_after_red_light: bool = False
    collision_kind: str = ""                       # envs.urban.COLLISION_KINDS entry ("": none)

    def returns_to_go(self, gamma: float) -> np.ndarray:
        """(length,) discounted return from each step to the episode's end."""
        return discounted_returns(np.asarray(self.rewards, np.float64), gamma)


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """(..., T) rewards of sequences that end their episode -> (..., T) float64 returns-to-go,
    G_t = r_t + γ G_{t+1} along the last axis."""
    returns = np.zeros(rewards.shape, np.float64)
    running = np.zeros(rewards.shape[:-1], np.float64)
    for t in range(rewards.shape[-1] - 1, -1, -1):
        running = rewards[..., t] + gamma * running
        returns[..., t] = running
    return returns


def run_episode(algo, state, env, key: jax.Array, seed: int, *,
                deterministic: bool = False, gamma: float = 0.99,
                record: bool = False, keep_last: int = 8) -> Episode:
    """Runs one episode of `algo` (a module with the agent protocol) with online filtering,
    stepped by the episode stepper (``acting.EpisodeStepper``) from a reset with `seed`.

    Every frame is decoded when the agent can (its capability "decode"), and the critic's Q
    recorded when it has "q_value". With `record` every frame (true and decoded), latent and
    action is kept for figures and videos; otherwise only the last `keep_last` frames are, so a
    collision can still be shown.
    """
    stepper = acting.EpisodeStepper(algo, env, algo.initial_filter_state(state))
    stepper.reset(seed)
    has_decoder = "decode" in algo.CAPABILITIES
    view = env.unwrapped.config.sensors                 # the mask's geometry and colours
    ahead = mask_metrics.ahead_region(view)
    q_value = algo.q_value if "q_value" in algo.CAPABILITIES else None
    ep = Episode(0.0, 0.0, 0, False, False, 0.0, [], {}, {}, [], [], seed=seed,
                 route_type=env.unwrapped.route_type)
    discount = 1.0
    while True:
        key, act_key = jax.random.split(key)
        step = stepper.step(state, act_key, deterministic=deterministic)
        obs, action, info, reward = step.observation, step.action, step.info, step.reward
        decoded = {}
        if has_decoder:
            decoded = jax.device_get(algo.decode(state, step.filter_state.latent))
            decoded = {name: np.asarray(image) for name, image in decoded.items()}
        if MASK in decoded:
            ep.mask_errors.append(float(mask_error(decoded[MASK], obs[MASK])))
            true_classes = mask_metrics.mask_classes(obs[MASK], view)  # (H, W)
            ep.mask_counts.append(mask_metrics.frame_counts(
                true_classes, mask_metrics.mask_classes(decoded[MASK], view), ahead))
            ep.mask_class_errors.append(mask_metrics.class_error_sums(true_classes, obs[MASK], decoded[MASK]))
        true_images = {name: image for name, image in obs.items() if np.ndim(image) == 3}  # not vectors
        for frames, images in ((ep.true_frames, true_images), (ep.decoded_frames, decoded)):
            for name, image in images.items():
                kept = frames.setdefault(name, [])
                kept.append(viz.to_uint8(name, image))
                if not record and len(kept) > keep_last:
                    kept.pop(0)
        if record and has_decoder:
            ep.latents.append(np.asarray(step.filter_state.latent))
            ep.actions.append(action)
        if q_value is not None:
            ep.q_values.append(float(q_value(state, step.filter_state, action)))
        ep.rewards.append(reward)
        ep.acceleration.append(float(action[0]))
        ep.steering.append(float(action[-1]))
        ep.speeds.append(float(info.get("speed", 0.0)))
        ep.lateral_offsets.append(float(info.get("lateral_offset", 0.0)))
        ep.ticks += int(info.get("ticks", 1))
        if info.get("ran_red_light", False):
            ep.red_light_ticks.append(ep.ticks)
        for name in REWARD_TERMS:    # summed over the step's ticks by ActionRepeat
            ep.reward_terms[name] = ep.reward_terms.get(name, 0.0) + float(info.get(name, 0.0))
        ep.out_of_lane |= bool(info.get("out_of_lane", False))
        ep.ret += reward
        ep.discounted_return += discount * reward
        discount *= gamma
        ep.length += 1
        ep.collision |= bool(info.get("collision", False))
        if info.get("collision", False):
            ep.collision_kind = str(info.get("collision_kind", "other"))
        ep.route_completed |= bool(info.get("route_completed", False))
        ep.route_progress = float(info.get("route_progress", 0.0))
        if step.episode is not None:
            ep.collision_after_red_light = collided_after_red_light(
                ep, RED_LIGHT_WINDOW_S / env.unwrapped.config.dt)
            if ep.collision and MASK in ep.decoded_frames:
                ep.collision_marks = mask_metrics.collision_frames(
                    *(mask_metrics.mask_classes(np.stack(f[MASK]), view) for f in (ep.true_frames, ep.decoded_frames)),
                    view)
            return ep


def collided_after_red_light(ep: Episode, window_ticks: float) -> bool:
    """Whether the episode ended in a collision at most ``window_ticks`` ticks after the end of a
    step in which the ego crossed a red stop line (``ep.ticks``: the tick of the impact)."""
    return bool(ep.collision) and any(ep.ticks - tick <= window_ticks for tick in ep.red_light_ticks)


def summarize(episodes: list[Episode], gamma: float = 0.99) -> dict[str, float]:
    """Average return, episode length, completion and collision rates, e over all frames, the
    completion, collision rate and route progress of each route type present (``completion/left``,
    ``collision/left``, ``route_progress/left``, ``episodes/left``, ...), and diagnostics:
    termination by leaving the lane, final |lateral offset|, steering, reward terms, and the
    critic's Q against the discounted return-to-go (γ per agent step)."""
    errors = [e for ep in episodes for e in ep.mask_errors]
    summary = {
        "return": float(np.mean([ep.ret for ep in episodes])),
        "return_std": float(np.std([ep.ret for ep in episodes])),
        "discounted_return": float(np.mean([ep.discounted_return for ep in episodes])),
        "length_ticks": float(np.mean([ep.ticks for ep in episodes])),
        "route_completion_rate": float(np.mean([ep.route_completed for ep in episodes])),
        "route_progress": float(np.mean([ep.route_progress for ep in episodes])),
        "collision_rate": float(np.mean([ep.collision for ep in episodes])),
        "episodes": float(len(episodes)),
        # Traffic signals: episodes whose ego crossed a red stop line.
        "red_light_rate": float(np.mean([bool(ep.red_light_ticks) for ep in episodes])),
    }
    collisions = [ep for ep in episodes if ep.collision]
    if collisions:   # the share of them within RED_LIGHT_WINDOW_S of crossing a red stop line, and by kind
        summary["collision_after_red_light_share"] = float(np.mean([ep.collision_after_red_light
                                                                    for ep in collisions]))
        for kind in COLLISION_KINDS:
            summary[f"collision_kind/{kind}"] = float(np.mean([ep.collision_kind == kind for ep in collisions]))
    if errors:
        summary["mask_error_e"] = float(np.mean(errors))
        summary["mask_error_frames"] = float(len(errors))
    counts = [c for ep in episodes for c in ep.mask_counts]
    if counts:
        summary.update(mask_metrics.class_metrics(np.stack(counts)))
        summary.update(mask_metrics.collision_metrics(
            [ep.collision_marks for ep in episodes if ep.collision_marks is not None]))
    class_errors = [c for ep in episodes for c in ep.mask_class_errors]
    if class_errors:
        summary.update(mask_metrics.class_error_metrics(np.stack(class_errors)))
    for kind in scenarios.ROUTE_TYPES:
        of_kind = [ep for ep in episodes if ep.route_type == kind]
        if of_kind:
            summary[f"completion/{kind}"] = float(np.mean([ep.route_completed for ep in of_kind]))
            summary[f"collision/{kind}"] = float(np.mean([ep.collision for ep in of_kind]))
            summary[f"route_progress/{kind}"] = float(np.mean([ep.route_progress for ep in of_kind]))
            summary[f"episodes/{kind}"] = float(len(of_kind))
    if not all(ep.steering for ep in episodes):       # no per-step diagnostics recorded
        return summary
    summary.update({   # diagnostics: how episodes end, how the policy steers
        "out_of_lane_rate": float(np.mean([ep.out_of_lane for ep in episodes])),
        "final_lateral_offset_abs": float(np.mean([abs(ep.lateral_offsets[-1]) for ep in episodes])),
        "steer_abs_mean": float(np.mean(np.abs(np.concatenate([ep.steering for ep in episodes])))),
        "steer_change_abs_mean": float(np.mean(np.concatenate(
            [np.abs(np.diff(ep.steering, prepend=0.0)) for ep in episodes]))),
        "speed_mean": float(np.mean(np.concatenate([ep.speeds for ep in episodes]))),
    })
    for name in REWARD_TERMS:
        summary[f"reward/{name}"] = float(np.mean([ep.reward_terms.get(name, 0.0) for ep in episodes]))
    summary.update(approach_metrics(episodes, gamma))
    if all(ep.q_values for ep in episodes):   # critic's estimate vs what the policy then got
        q = np.concatenate([ep.q_values for ep in episodes])
        returns = np.concatenate([ep.returns_to_go(gamma) for ep in episodes])
        summary["q_mean"] = float(np.mean(q))
        summary["return_to_go_mean"] = float(np.mean(returns))
        summary["q_bias"] = float(np.mean(q - returns))
        summary["q_first"] = float(np.mean([ep.q_values[0] for ep in episodes]))
        summary["return_to_go_first"] = float(np.mean([ep.returns_to_go(gamma)[0] for ep in episodes]))
    return summary


def approach_metrics(episodes: list[Episode], gamma: float) -> dict[str, float]:
    """What the policy and its critic did in the last ``mask_metrics.COLLISION_FRAMES`` steps
    before each collision, beside all steps: the share of steps that braked (acceleration action
    < 0); the share of collisions with a braking step among them (``collision_braked_rate``); the
    mean acceleration action, over those steps and over all; the mean speed [m/s] at the last
    decision before impact; and, for agents with a critic, its Q minus the discounted
    return-to-go over those steps (near 0: the critic foresaw the impact's cost)."""
    frames = mask_metrics.COLLISION_FRAMES
    collided = [ep for ep in episodes if ep.collision]
    steps = np.concatenate([ep.acceleration for ep in episodes])
    metrics = {"brake_rate": float(np.mean(steps < 0)), "acceleration_mean": float(np.mean(steps))}
    if not collided:
        return metrics
    last = [np.asarray(ep.acceleration[-frames:]) for ep in collided]
    last_steps = np.concatenate(last)
    metrics.update({
        "collision_braked_rate": float(np.mean([np.any(a < 0) for a in last])),
        "collision_brake_rate": float(np.mean(last_steps < 0)),
        "collision_acceleration_mean": float(np.mean(last_steps)),
        "collision_speed_mean": float(np.mean([ep.speeds[-2] if len(ep.speeds) > 1 else ep.speeds[-1]
                                               for ep in collided]))})
    if all(ep.q_values for ep in collided):
        metrics["collision_q_bias"] = float(np.mean(np.concatenate(
            [np.asarray(ep.q_values[-frames:]) - ep.returns_to_go(gamma)[-frames:]
             for ep in collided])))
    return metrics


def episode_rows(episodes: list[Episode]) -> list[dict]:
    """One plain row per episode, for statistics over episodes: its scenario (seed, route type),
    completion, collision, route progress, return, length in ticks, whether it ran a red light
    (and collided after it), the collision's kind and e (None without a mask)."""
    return [{"seed": ep.seed, "route_type": ep.route_type, "route_completed": bool(ep.route_completed),
             "collision": bool(ep.collision), "route_progress": ep.route_progress, "return": ep.ret,
             "length_ticks": ep.ticks, "ran_red_light": bool(ep.red_light_ticks),
             "collision_after_red_light": bool(ep.collision_after_red_light), "collision_kind": ep.collision_kind,
             "mask_error_e": float(np.mean(ep.mask_errors)) if ep.mask_errors else None}
            for ep in episodes]


def evaluate(algo, state, env, key: jax.Array, *, episodes: int,
             split: str = "validation", deterministic: bool = False, gamma: float = 0.99,
             record_episodes: int = 0, keep_last: int = 8, min_mask_frames: int = 0, first: int = 0
             ) -> tuple[dict[str, float], list[Episode]]:
    """Runs `episodes` episodes (more if needed to reach `min_mask_frames` frames for e).

    Episode i is scenario ``first + i`` of `split` (``scenarios.split_seeds``: "validation" or
    "test"), so every evaluation sees the same scenarios, the first 5·n of them n of each route
    type. ``first`` (a multiple of the 5 route types, so the block stays stratified) skips the
    scenarios before it: a block of the split that no choice so far has seen.
    Returns the summary and the episodes (frames kept for the first `record_episodes`).
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if isinstance(first, bool) or not isinstance(first, int) or first < 0 or first % len(scenarios.ROUTE_TYPES):
        raise ValueError(f"first scenario must be a non-negative multiple of {len(scenarios.ROUTE_TYPES)} "
                         f"(the route types), got {first!r}")
    results: list[Episode] = []
    index = 0
    seeds = scenarios.split_seeds(split, first + episodes, env.unwrapped.config)
    while index < episodes or (
            results and results[0].mask_errors and
            sum(len(ep.mask_errors) for ep in results) < min_mask_frames):
        key, episode_key = jax.random.split(key)
        if first + index == len(seeds):    # more episodes for e: the split's stream goes on
            seeds = scenarios.split_seeds(split, 2 * (first + index), env.unwrapped.config)
        results.append(run_episode(algo, state, env, episode_key, seeds[first + index],
                                   deterministic=deterministic, gamma=gamma,
                                   record=index < record_episodes, keep_last=keep_last))
        index += 1
    return summarize(results, gamma), results


class Evaluator:
    """A run's evaluations: episodes on an environment of its own (``eval.action_repeat``) with
    keys of their own (evaluating or not never changes the training stream); the figures,
    ``summary.json`` and ``episodes.json`` under ``eval/<step>/``."""

    def __init__(self, algo, config, run_dir: Path):
        self.algo, self.config, self.run_dir = algo, config, Path(run_dir)
        self.env = envs.make_env(config.env, action_repeat=config.eval.action_repeat)

    def __call__(self, state, step: int) -> dict[str, float]:
        """Evaluates ``state`` at environment step ``step``; returns the summary."""
        cfg = self.config.eval
        eval_key, figure_key = jax.random.split(
            jax.random.fold_in(jax.random.key(self.config.seed + 1), step))
        summary, episodes = evaluate(
            self.algo, state, self.env, eval_key, episodes=cfg.episodes, split=cfg.split,
            deterministic=cfg.deterministic, gamma=self.config[self.config.agent].gamma,
            record_episodes=cfg.record_episodes, keep_last=cfg.failure_frames)
        out = self.out_dir(step)
        write_figures(out, self.algo, state, episodes, cfg, figure_key, step=step, dt=self.config.env.dt)
        write_atomic(out / "summary.json", json.dumps(summary, indent=2))
        write_atomic(out / "episodes.json", json.dumps(episode_rows(episodes), indent=2))
        return summary

    def out_dir(self, step: int) -> Path:
        return self.run_dir / "eval" / f"{step:08d}"

    def written(self, step: int) -> dict[str, float]:
        """The summary of the evaluation at ``step`` written before (a resumed run's), else {}."""
        done = self.out_dir(step) / "summary.json"
        return json.loads(done.read_text()) if step and done.exists() else {}


def open_loop_prediction(algo, state, episode: Episode, start: int, horizon: int,
                         key: jax.Array) -> tuple[Mapping[str, np.ndarray], Mapping[str, np.ndarray]]:
    """Decodes the prior rollout from the filtered latent at `start` under the actions actually
    taken, next to what happened.

    Returns (actual, predicted): name -> (H, S, S, 3) uint8, H = min(horizon, frames left).
    """
    horizon = min(horizon, len(episode.latents) - start - 1)
    if horizon < 1:
        raise ValueError(f"no frames after step {start} to predict (episode of {len(episode.latents)})")
    # actions[start + k] led from frame start+k to start+k+1: the inputs of the prior rollout.
    actions = np.stack(episode.actions[start:start + horizon])           # (H, A)
    latents = algo.predict(state, episode.latents[start], actions, key)  # (H, z)
    predicted = jax.device_get(algo.decode(state, latents))
    predicted = {name: viz.to_uint8(name, np.asarray(images)) for name, images in predicted.items()}
    actual = {name: np.stack(frames[start + 1:start + 1 + horizon])
              for name, frames in episode.true_frames.items() if name in predicted}
    return actual, predicted


def write_figures(out_dir, algo, state, episodes: list[Episode], cfg,
                  key: jax.Array, step: int | None = None, dt: float = 0.1) -> list[str]:
    """Writes the figures of an evaluation for people to look at, labelled (rows true / decoded,
    columns camera / lidar / mask or ticks, the training `step` and each frame's tick and time,
    `dt` seconds per tick).

    From the first recorded episode (kept only for algorithms with a decoder):
    - `frames.png`: sampled frames, true row above decoded row (camera | lidar | mask);
    - `episode.mp4`: true and decoded panels side by side, one frame per tick;
    - `prediction.png`: the prior rollout decoded from a filtered latent beside what happened.
    From all recorded episodes:
    - `vehicles.png`: frames whose true mask shows another vehicle, spread evenly over all such
      frames, true above decoded, each with its vehicle IoU.
    From every episode that ended in a collision:
    - `collision_<i>.png`: its last `cfg.failure_frames` frames, true above decoded.
    Returns the paths written.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = []
    title = "evaluation" if step is None else f"step {step}"
    repeat = cfg.get("action_repeat", 1)

    def times(frames):                  # labels of frames (policy steps) by tick and time
        return [f"tick {i * repeat} ({i * repeat * dt:.1f} s)" for i in frames]

    # The images the model reconstructs (e.g. no mask for the sensors-only variant), in panel order.
    names = [name for name in SENSOR_NAMES if any(name in ep.decoded_frames for ep in episodes)]
    for i, ep in enumerate(episodes):
        if ep.collision and ep.decoded_frames:
            true_seq, decoded_seq = _stacked(ep)
            kept = len(next(iter(true_seq.values())))          # the episode's last frames
            strip = viz.failure_strip(
                true_seq, decoded_seq, cfg.failure_frames, names,
                title=f"{title}: last frames before the collision of episode {i}",
                times=times(range(ep.length - kept, ep.length)),
                marks=None if ep.collision_marks is None else viz.vehicle_marks(*ep.collision_marks))
            written.append(viz.save_png(out / f"collision_{i}.png", strip))
    recorded = [ep for ep in episodes if ep.latents]
    if recorded:
        ep = recorded[0]
        true_seq, decoded_seq = _stacked(ep)
        picks = np.sort(np.random.default_rng(0).choice(
            ep.length, size=min(cfg.grid_frames, ep.length), replace=False))
        written.append(viz.save_png(out / "frames.png", viz.frame_grid(
            {n: f[picks] for n, f in true_seq.items()},
            {n: f[picks] for n, f in decoded_seq.items()}, names,
            title=f"{title}: evaluation frames, true above decoded", times=times(picks))))
        written.append(viz.write_mp4(out / "episode.mp4", viz.side_by_side(
            true_seq, decoded_seq, names, title=title, times=times(range(ep.length))),
            fps=cfg.video_fps))
        if ep.length > 1:
            start = max(0, min(ep.length // 2, ep.length - 1 - cfg.prediction_horizon))
            actual, predicted = open_loop_prediction(algo, state, ep, start, cfg.prediction_horizon, key)
            horizon = len(next(iter(actual.values())))
            written.append(viz.save_png(out / "prediction.png", viz.prediction_strip(
                *_enlarged(actual, predicted), names,
                title=f"{title}: open-loop prior prediction from {times([start])[0]}",
                times=times(range(start + 1, start + 1 + horizon)))))
    picks = vehicle_frames(recorded, cfg.grid_frames)
    if picks:
        stacked = {i: _stacked(recorded[i]) for i, _, _ in picks}
        written.append(viz.save_png(out / "vehicles.png", viz.frame_grid(
            *({n: np.stack([stacked[i][side][n][t] for i, t, _ in picks]) for n in names} for side in (0, 1)),
            names, title=f"{title}: frames with another vehicle in view, true above decoded (vehicle IoU)",
            times=[f"{times([t])[0]}, IoU {iou:.2f}" for _, t, iou in picks])))
    return [str(p) for p in written]


def vehicle_frames(episodes: list[Episode], count: int) -> list[tuple[int, int, float]]:
    """(episode index, frame, vehicle IoU) of up to ``count`` frames whose true mask shows another
    vehicle, spread evenly over all such frames of ``episodes`` in order."""
    vehicle = mask_metrics.REPORTED.index("vehicle")
    seen = [(i, t, counts[vehicle]) for i, ep in enumerate(episodes)
            for t, counts in enumerate(ep.mask_counts) if counts[vehicle, 1] > 0]
    if not seen or count < 1:
        return []
    picks = np.linspace(0, len(seen) - 1, min(count, len(seen))).round().astype(int)
    return [(i, t, float(inter / (true + decoded - inter)))
            for i, t, (inter, true, decoded) in (seen[k] for k in picks)]


def _stacked(ep: Episode) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """The episode's kept frames, enlarged for people: name -> (N, H', W', 3) uint8."""
    return _enlarged({n: np.stack(f) for n, f in ep.true_frames.items()},
                     {n: np.stack(f) for n, f in ep.decoded_frames.items()})


def _enlarged(*groups: dict[str, np.ndarray]) -> tuple[dict[str, np.ndarray], ...]:
    """Each group's (N, S, S, 3) frames enlarged to at least FIGURE_PANEL_PX across."""
    size = next(iter(groups[0].values())).shape[-2]
    factor = max(1, FIGURE_PANEL_PX // size)
    return tuple({n: viz.upscale(f, factor) for n, f in group.items()} for group in groups)
