"""Pictures for people: frame grids, MP4s, failure and prediction strips, learning curves.

Host-side numpy/imageio/matplotlib only (no jax). Frame inputs are dicts ``name -> (N, H, W, 3)``
arrays, either uint8 or float in [0, 1] (decoder outputs; values outside are clipped for display,
NaN raises). All panels of one picture share ``(H, W)``. Panels are separated by ``pad`` pixels and
groups of panels by ``GROUP_GAP_FACTOR * pad`` pixels, both of colour ``BACKGROUND`` (white).

Given a ``title`` (and ``times``, one label per frame), the pictures are labelled for people:
white margins with black text (OpenCV) name each row (true / decoded / predicted), each column
(camera / lidar / mask, or the time of the frame) and the whole picture (e.g. the training step);
the panels themselves are left untouched. Without a title the layout is the bare one documented.
"""

from __future__ import annotations

import warnings
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import imageio.v2 as imageio
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from jax_interp_drive.envs.sensors import SENSOR_NAMES

DISPLAY_NAMES = {"birdeye": "mask"}      # column labels: the bird-eye image is the semantic mask
BACKGROUND = 255
GROUP_GAP_FACTOR = 3
LABEL_BAND = 14          # [px] height of a text band
LABEL_SCALE = 0.38       # cv2.FONT_HERSHEY_SIMPLEX scale (about 8 px tall)


def frame_grid(
    true_frames: Mapping[str, np.ndarray],
    decoded_frames: Mapping[str, np.ndarray],
    names: Sequence[str] = SENSOR_NAMES,
    blocks_per_row: int = 4,
    pad: int = 2,
    title: str | None = None,
    times: Sequence[str] | None = None,
) -> np.ndarray:
    """The paper's figure: per sampled frame a block with the true row above the decoded row.

    Each block is ``2 x len(names)`` panels (left to right in ``names`` order); blocks are laid
    out ``blocks_per_row`` to a row, frame 0 at the top left. With ``title``, each block is
    labelled (rows true / decoded, columns by name, ``times[i]`` above it) and the title heads the
    picture; the bare layout's shape is:

    Returns:
      uint8 ``(rows*(2H+pad) + (rows-1)*gap, cols*(K*W+(K-1)*pad) + (cols-1)*gap, 3)`` with
      ``K = len(names)``, ``cols = min(N, blocks_per_row)``, ``rows = ceil(N / cols)``,
      ``gap = GROUP_GAP_FACTOR * pad``.
    """
    true, decoded = _paired_frames(true_frames, decoded_frames, names)
    if blocks_per_row < 1:
        raise ValueError(f"blocks_per_row must be positive, got {blocks_per_row}")
    num_frames = true[0].shape[0]
    times = _frame_labels(times, num_frames)
    blocks = [  # (2H+pad, K*W+(K-1)*pad, 3) each, bare
        _tile([[frames[i] for frames in true], [frames[i] for frames in decoded]], pad)
        for i in range(num_frames)
    ]
    if title is not None:
        blocks = [_labelled(block, pad, ["true", "decoded"], _display(names), times[i])
                  for i, block in enumerate(blocks)]
    columns = min(num_frames, blocks_per_row)
    blank = np.full_like(blocks[0], BACKGROUND)
    blocks += [blank] * (-num_frames % columns)
    rows = [blocks[start : start + columns] for start in range(0, len(blocks), columns)]
    grid = _tile(rows, GROUP_GAP_FACTOR * pad)
    return grid if title is None else _titled(grid, title)


def side_by_side(
    true_frames: Mapping[str, np.ndarray],
    decoded_frames: Mapping[str, np.ndarray],
    names: Sequence[str] = SENSOR_NAMES,
    pad: int = 2,
    title: str | None = None,
    times: Sequence[str] | None = None,
) -> np.ndarray:
    """Video frames: true panels (``names`` order) on the left, decoded panels on the right.

    With ``title``, each group is headed "true" / "decoded" and its columns by name, and each
    frame by ``f"{title} | {times[i]}"``. Bare:

    Returns:
      uint8 ``(N, H, 2*(K*W + (K-1)*pad) + gap, 3)``, ``gap = GROUP_GAP_FACTOR * pad``.
    """
    true, decoded = _paired_frames(true_frames, decoded_frames, names)
    times = _frame_labels(times, true[0].shape[0])
    frames_out = []
    for i in range(true[0].shape[0]):
        # true and decoded groups, each (H, K*W + (K-1)*pad, 3)
        groups = [_tile([[frames[i] for frames in group]], pad) for group in (true, decoded)]
        if title is None:
            frames_out.append(_tile([groups], GROUP_GAP_FACTOR * pad))
            continue
        groups = [_labelled(group, pad, None, _display(names), label)
                  for group, label in zip(groups, ("true", "decoded"), strict=True)]
        frames_out.append(_titled(_tile([groups], GROUP_GAP_FACTOR * pad), f"{title} | {times[i]}"))
    return np.stack(frames_out)


def prediction_strip(
    actual_seq: Mapping[str, np.ndarray],
    predicted_seq: Mapping[str, np.ndarray],
    names: Sequence[str] = SENSOR_NAMES,
    pad: int = 2,
    title: str | None = None,
    times: Sequence[str] | None = None,
    bottom_label: str = "predicted",
) -> np.ndarray:
    """Open-loop imagination beside reality: time runs left to right.

    For each name (top to bottom) a pair of rows: what happened, then the decoded prior
    prediction for the same steps. With ``title``, rows are labelled "<name> true" /
    "<name> <bottom_label>", columns by ``times`` and the picture by the title. Bare:

    Returns:
      uint8 ``(K*(2H+pad) + (K-1)*gap, T*W + (T-1)*pad, 3)``.
    """
    actual, predicted = _paired_frames(actual_seq, predicted_seq, names)
    pairs = [_tile([list(top), list(bottom)], pad) for top, bottom in zip(actual, predicted, strict=True)]
    if title is None:
        return _tile([[pair] for pair in pairs], GROUP_GAP_FACTOR * pad)
    times = _frame_labels(times, actual[0].shape[0])
    rows = [[f"{name} true", f"{name} {bottom_label}"] for name in _display(names)]
    width = max(_text_width(label) for labels in rows for label in labels) + 6
    pairs = [_labelled(pair, pad, labels, times, None, width) for pair, labels in zip(pairs, rows, strict=True)]
    return _titled(_tile([[pair] for pair in pairs], GROUP_GAP_FACTOR * pad), title)


def failure_strip(
    true_seq: Mapping[str, np.ndarray],
    decoded_seq: Mapping[str, np.ndarray],
    last_k: int,
    names: Sequence[str] = SENSOR_NAMES,
    pad: int = 2,
    title: str | None = None,
    times: Sequence[str] | None = None,
    marks: Sequence[str] | None = None,
) -> np.ndarray:
    """The last ``last_k`` frames before a collision (all if the episode is shorter), true vs decoded.

    Same layout as :func:`prediction_strip`: per name a true row above a decoded row; ``times``
    label every frame of the sequences (the kept last ones are shown), ``marks`` (e.g.
    :func:`vehicle_marks`) are added to those labels.
    """
    if last_k < 1:
        raise ValueError(f"last_k must be positive, got {last_k}")
    if marks is not None:
        if times is None or len(marks) != len(times):
            raise ValueError(f"marks need one time label each, got {len(marks)} marks for "
                             f"{None if times is None else len(times)} times")
        times = [f"{t} {m}" for t, m in zip(times, marks)]
    return prediction_strip(
        {name: np.asarray(true_seq[name])[-last_k:] for name in names if name in true_seq},
        {name: np.asarray(decoded_seq[name])[-last_k:] for name in names if name in decoded_seq},
        names,
        pad,
        title=title,
        times=None if times is None else list(times)[-last_k:],
        bottom_label="decoded",
    )


def vehicle_marks(in_view: Sequence[bool], decoded: Sequence[bool], drawn: Sequence[bool]) -> list[str]:
    """Per frame, of the true vehicle nearest the ego (``mask_metrics.collision_frames``' flags):
    "no car" (none in view), "car drawn" (decoded at its place), "car hazed" (some of its pixels
    decoded as vehicle, not drawn) or "car MISSED"."""
    return ["car drawn" if w else "car hazed" if d else "car MISSED" if v else "no car"
            for v, d, w in zip(in_view, decoded, drawn, strict=True)]


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Writes a uint8 ``(H, W, 3)`` or ``(H, W)`` image as PNG (parent folders created)."""
    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim not in (2, 3) or (image.ndim == 3 and image.shape[-1] != 3):
        raise ValueError(
            f"save_png needs a uint8 (H, W, 3) or (H, W) image, got {image.dtype}{list(image.shape)}"
        )
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(path, image, format="PNG")
    return path


def write_mp4(path: str | Path, frames: np.ndarray, fps: float) -> Path:
    """Encodes uint8 ``(N, H, W, 3)`` frames as H.264 MP4 (yuv420p).

    Odd heights/widths are padded by one black row/column at the bottom/right (yuv420p needs
    even sizes) instead of being resampled.
    """
    frames = np.asarray(frames)
    if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
        raise ValueError(
            f"write_mp4 needs uint8 (N>=1, H, W, 3) frames, got {frames.dtype}{list(frames.shape)}"
        )
    if not fps > 0:
        raise ValueError(f"fps must be positive, got {fps}")
    _, height, width, _ = frames.shape
    frames = np.pad(frames, ((0, 0), (0, height % 2), (0, width % 2), (0, 0)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        # imageio-ffmpeg starts ffmpeg with preexec_fn=os.setpgrp (so that Ctrl-C reaches only the
        # training loop, which checkpoints), which fires JAX's at-fork warning; the child only
        # calls setpgrp and then execs ffmpeg, so no JAX thread state is used after the fork.
        warnings.filterwarnings("ignore", message=r"os\.fork\(\) was called", category=RuntimeWarning)
        with imageio.get_writer(
            path, format="FFMPEG", fps=fps, codec="libx264", pixelformat="yuv420p", quality=8,
            macro_block_size=2, ffmpeg_log_level="error",
        ) as writer:
            for frame in frames:
                writer.append_data(frame)
    return path


def plot_learning_curves(
    curves: Mapping[str, tuple[np.ndarray, np.ndarray]],
    path: str | Path,
    title: str = "",
    ylabel: str = "average return",
) -> Figure:
    """Mean over seeds with a shaded ±1 std band, one line per method; writes PNG and SVG.

    Args:
      curves: method -> (steps ``(S,)``, returns ``(seeds, S)``), all finite.
      path: output path; its suffix is replaced by ``.png`` and ``.svg``.

    Returns:
      The matplotlib Figure (its axes hold one line per method, in ``curves`` order).
    """
    if not curves:
        raise ValueError("plot_learning_curves needs at least one method")
    figure = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(figure)
    axes = figure.add_subplot()
    for method, (steps, returns) in curves.items():
        steps, returns = np.asarray(steps, np.float64), np.asarray(returns, np.float64)
        if steps.ndim != 1 or returns.ndim != 2 or returns.shape[1] != steps.shape[0] or returns.shape[0] < 1:
            raise ValueError(
                f"curve {method!r}: need steps (S,) and returns (seeds, S), got {list(steps.shape)} and "
                f"{list(returns.shape)}"
            )
        if not (np.all(np.isfinite(steps)) and np.all(np.isfinite(returns))):
            raise ValueError(f"curve {method!r} has non-finite steps or returns")
        mean, std = returns.mean(axis=0), returns.std(axis=0)  # (S,)
        (line,) = axes.plot(steps, mean, label=f"{method} (n={returns.shape[0]})")
        axes.fill_between(steps, mean - std, mean + std, color=line.get_color(), alpha=0.25, linewidth=0)
    axes.set_xlabel("environment steps")
    axes.set_ylabel(ylabel)
    if title:
        axes.set_title(title)
    axes.grid(alpha=0.3)
    axes.legend()
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    for suffix in (".png", ".svg"):
        figure.savefig(path.with_suffix(suffix))
    return figure


def upscale(frames: np.ndarray, factor: int) -> np.ndarray:
    """Nearest-neighbour enlargement of (..., H, W, C) frames to (..., factor·H, factor·W, C)."""
    if factor < 1:
        raise ValueError(f"upscale factor must be >= 1, got {factor}")
    return np.repeat(np.repeat(frames, factor, axis=-3), factor, axis=-2)


def to_uint8(name: str, frames: np.ndarray) -> np.ndarray:
    """uint8 frames unchanged; float frames in [0, 1] clipped and rounded to uint8."""
    frames = np.asarray(frames)
    if frames.dtype == np.uint8:
        return frames
    if frames.dtype.kind != "f":
        raise ValueError(f"frames '{name}' must be uint8 or float in [0, 1], got {frames.dtype}")
    if not np.all(np.isfinite(frames)):
        raise ValueError(f"frames '{name}' contain NaN or inf")
    return np.round(np.clip(frames, 0.0, 1.0) * 255.0).astype(np.uint8)


def _paired_frames(
    top: Mapping[str, np.ndarray], bottom: Mapping[str, np.ndarray], names: Sequence[str]
) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """Validated uint8 frame stacks ``[(N, H, W, 3)] * K`` for both inputs, in ``names`` order."""
    if not names:
        raise ValueError("names must list at least one image")
    stacks = []
    for label, frames in (("true", top), ("decoded", bottom)):
        missing = [name for name in names if name not in frames]
        if missing:
            raise ValueError(f"{label} frames lack {missing} (have {sorted(frames)})")
        stacks.append([to_uint8(name, frames[name]) for name in names])
    shape = stacks[0][0].shape
    for label, group in zip(("true", "decoded"), stacks, strict=True):
        for name, frames in zip(names, group, strict=True):
            if frames.ndim != 4 or frames.shape[-1] != 3 or frames.shape[0] < 1:
                raise ValueError(f"{label} frames '{name}' must be (N>=1, H, W, 3), got {list(frames.shape)}")
            if frames.shape != shape:
                raise ValueError(
                    f"{label} frames '{name}' have shape {list(frames.shape)}, "
                    f"but {names[0]} has {list(shape)}; all must match"
                )
    return stacks[0], stacks[1]


def _display(names: Sequence[str]) -> list[str]:
    return [DISPLAY_NAMES.get(name, name) for name in names]


def _frame_labels(times: Sequence[str] | None, count: int) -> list[str]:
    """One label per frame: ``times`` as given (checked), else "frame i"."""
    if times is None:
        return [f"frame {i}" for i in range(count)]
    if len(times) != count:
        raise ValueError(f"times must label each of the {count} frames, got {len(times)} labels")
    return [str(t) for t in times]


def _text_width(text: str) -> int:
    return cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, LABEL_SCALE, 1)[0][0]


def _put_text(band: np.ndarray, text: str, left: int, width: int) -> None:
    """Black ``text`` into ``band`` (a white (h, w, 3) strip), centred in ``[left, left+width)``,
    shrunk to fit that width."""
    scale = LABEL_SCALE * min(1.0, (width - 2) / max(_text_width(text), 1))
    (text_w, text_h), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    x = left + max((width - text_w) // 2, 0)
    y = (band.shape[0] + text_h) // 2
    cv2.putText(band, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)


def _titled(image: np.ndarray, title: str) -> np.ndarray:
    """``image`` under a text band holding ``title``."""
    band = np.full((LABEL_BAND, image.shape[1], 3), BACKGROUND, np.uint8)
    _put_text(band, title, 0, image.shape[1])
    return np.concatenate([band, image])


def _labelled(body: np.ndarray, pad: int, row_labels: Sequence[str] | None,
              column_labels: Sequence[str], title: str | None, side_width: int = 0) -> np.ndarray:
    """A tiled ``body`` of ``len(row_labels or [0])`` rows x ``len(column_labels)`` equal panels
    (``pad`` apart) with a label band above each column, beside each row (at least
    ``side_width`` wide) and the title on top."""
    rows, columns = len(row_labels) if row_labels else 1, len(column_labels)
    panel_h, panel_w = (body.shape[0] + pad) // rows - pad, (body.shape[1] + pad) // columns - pad
    header = np.full((LABEL_BAND, body.shape[1], 3), BACKGROUND, np.uint8)
    for c, label in enumerate(column_labels):
        _put_text(header, label, c * (panel_w + pad), panel_w)
    image = np.concatenate([header, body])
    if row_labels:
        width = max(side_width, max(_text_width(label) for label in row_labels) + 6)
        side = np.full((image.shape[0], width, 3), BACKGROUND, np.uint8)
        for r, label in enumerate(row_labels):
            top = LABEL_BAND + r * (panel_h + pad) + (panel_h - LABEL_BAND) // 2
            _put_text(side[max(top, 0):max(top, 0) + LABEL_BAND], label, 0, width)
        image = np.concatenate([side, image], axis=1)
    return image if title is None else _titled(image, title)


def _tile(rows: list[list[np.ndarray]], pad: int) -> np.ndarray:
    """Places equally sized ``(h, w, 3)`` panels in a grid, ``pad`` background pixels between them."""
    if pad < 0:
        raise ValueError(f"pad must be non-negative, got {pad}")
    height, width, channels = rows[0][0].shape
    num_columns = max(len(row) for row in rows)
    canvas = np.full(
        (len(rows) * (height + pad) - pad, num_columns * (width + pad) - pad, channels), BACKGROUND, np.uint8
    )
    for r, row in enumerate(rows):
        for c, panel in enumerate(row):
            top, left = r * (height + pad), c * (width + pad)
            canvas[top : top + height, left : left + width] = panel
    return canvas
