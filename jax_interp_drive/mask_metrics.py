"""Per-class metrics of the bird-eye mask: which pixels show road, markings, route, vehicles, ego
and stop lines, and how many of them a decoded mask gets right.

Classes are read from colours, as ``envs/birdeye.py`` draws them (later layers cover earlier
ones, so each pixel shows one class): off-road black, road grey, markings white, route blue, stop
lines cyan / yellow / magenta (by signal state), other vehicles green with their history frames in
darker greens (a vehicle's trail counts as vehicle), ego red. The mask is drawn supersampled and
area-averaged, so edge pixels are mixtures: every pixel, true or decoded, takes the class of the
**nearest palette colour** (squared RGB distance, images in [0, 1], decoded values clipped), which
splits a two-colour mixture at half way. The same rule serves true and decoded masks.

Per class ``c`` and frame: ``I`` = pixels of class c in both masks, ``T`` in the true one, ``D`` in
the decoded one. Over the frames where the true mask shows the class (``T > 0``), pooled:
IoU = ΣI / Σ(T + D − I), recall = ΣI / ΣT. ``vehicle_ahead`` is the vehicle class restricted to the
region ``0 < u <= ahead_m`` ahead of the ego centre and ``|v| <= half_width_m`` beside it (metres,
the sensors' view geometry). e per class is the mean |decoded − true| over the pixels of that class
in the true mask (e itself is the same over every pixel).
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from jax_interp_drive.envs import birdeye

MASK = "birdeye"  # the observation that is the mask
CLASSES = ("offroad", "road", "marking", "route", "vehicle", "ego", "stop_line")  # label order
REPORTED = CLASSES[1:] + ("vehicle_ahead",)  # the classes with metrics (off-road is background)
VEHICLE, EGO = CLASSES.index("vehicle"), CLASSES.index("ego")
COLLISION_FRAMES = 4  # frames before impact in which the colliding vehicle may have been decoded
DRAWN_IOU = 0.25      # the colliding vehicle counts as drawn where its local IoU reaches this ...
DRAWN_MARGIN = 3      # ... within its bounding box grown by this many pixels on every side


def palette(history_frames: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """The bird-eye colours (P, 3) float in [0, 1] and their class labels (P,) int."""
    greens = [round(255 * (history_frames - age) / history_frames) for age in range(1, history_frames)]
    entries = [(birdeye.BIRDEYE_OFFROAD_RGB, "offroad"), (birdeye.BIRDEYE_ROAD_RGB, "road"),
               (birdeye.BIRDEYE_MARKING_RGB, "marking"), (birdeye.BIRDEYE_ROUTE_RGB, "route"),
               (birdeye.BIRDEYE_VEHICLE_RGB, "vehicle"), (birdeye.BIRDEYE_EGO_RGB, "ego")]
    entries += [((0, green, 0), "vehicle") for green in greens]
    entries += [(rgb, "stop_line") for rgb in birdeye.STOP_LINE_RGB]
    colours = np.array([rgb for rgb, _ in entries], np.float32) / 255.0
    return colours, np.array([CLASSES.index(name) for _, name in entries], np.int32)


def unit_mask(mask: np.ndarray) -> np.ndarray:
    """A mask as float32 in [0, 1]: uint8 divided by 255, floats clipped."""
    mask = np.asarray(mask)
    if mask.dtype == np.uint8:
        return mask.astype(np.float32) / 255.0
    return np.clip(mask.astype(np.float32), 0.0, 1.0)


def pixel_classes(mask01, history_frames: int = 4, xp=np):
    """Nearest-colour class labels: mask (..., H, W, 3) in [0, 1] -> (..., H, W) int32 indices of
    ``CLASSES``. ``xp`` is ``numpy`` or ``jax.numpy`` (the same rule inside a jitted loss).

    A pixel is a vehicle only where it is green: its green channel exceeds red and blue by at least
    half the darkest trail green. Without that rule the grey of a road edge blended with the black
    off-road ((55, 55, 55) where the two meet), or a blurred grey of a decoded mask, lies nearest
    the darkest trail green (0, 64, 0) and counts as a vehicle."""
    if mask01.shape[-1] != 3:
        raise ValueError(f"a bird-eye mask has 3 channels, got shape {tuple(mask01.shape)}")
    colours, labels = palette(history_frames)
    # |m - p|² = |m|² - 2 m·p + |p|², without a (..., P, 3) intermediate
    distance = (xp.sum(mask01 * mask01, -1, keepdims=True) - 2.0 * (mask01 @ colours.T)
                + xp.sum(colours * colours, -1))  # (..., H, W, P)
    is_vehicle_colour = labels == VEHICLE  # (P,)
    min_green = 0.5 * float(colours[is_vehicle_colour, 1].min())
    green = mask01[..., 1] - xp.maximum(mask01[..., 0], mask01[..., 2])  # (..., H, W)
    refused = (green < min_green)[..., None] & xp.asarray(is_vehicle_colour)  # (..., H, W, P)
    distance = xp.where(refused, xp.inf, distance)
    return xp.asarray(labels)[xp.argmin(distance, -1)]


def mask_classes(mask: np.ndarray, sensors_config) -> np.ndarray:
    """Class labels (..., H, W) of a uint8 or [0, 1] float mask drawn with ``sensors_config``."""
    return pixel_classes(unit_mask(mask), sensors_config.history_frames)


def ahead_region(sensors_config, ahead_m: float = 10.0, half_width_m: float = 4.0) -> np.ndarray:
    """(S, S) bool: pixels whose centre lies 0 < u <= ahead_m ahead of the ego centre and
    |v| <= half_width_m beside it (heading up, ``sensors.py``'s view geometry)."""
    size, res = sensors_config.image_size, sensors_config.view_m / sensors_config.image_size
    centres = np.arange(size) + 0.5
    forward = sensors_config.view_m - sensors_config.ego_offset_m - centres * res  # (S,) u per row
    lateral = (centres - size / 2) * res  # (S,) v of each column's centre
    return ((forward > 0) & (forward <= ahead_m))[:, None] & (np.abs(lateral) <= half_width_m)[None, :]


def frame_counts(true_classes: np.ndarray, decoded_classes: np.ndarray, ahead: np.ndarray) -> np.ndarray:
    """Per frame and reported class, [I, T, D] pixel counts: (..., H, W) labels -> (..., K, 3)
    int64, K = len(REPORTED)."""
    if true_classes.shape != decoded_classes.shape:
        raise ValueError(f"mask shapes differ: true {true_classes.shape} vs decoded {decoded_classes.shape}")
    counts = []
    for name in REPORTED:
        label, region = (VEHICLE, ahead) if name == "vehicle_ahead" else (CLASSES.index(name), True)
        true, decoded = (true_classes == label) & region, (decoded_classes == label) & region
        counts.append(np.stack([np.sum(true & decoded, (-2, -1)), np.sum(true, (-2, -1)),
                                np.sum(decoded, (-2, -1))], -1))
    return np.stack(counts, -2).astype(np.int64)


def class_error_sums(true_classes: np.ndarray, true_mask: np.ndarray, decoded_mask: np.ndarray) -> np.ndarray:
    """Per frame and class of ``CLASSES`` (true labels), [Σ over the class's pixels of the channel
    mean of |decoded − true|, pixel count]: (..., H, W) labels and (..., H, W, 3) masks (uint8 or
    [0, 1] floats) -> (..., len(CLASSES), 2) float64. Summed over classes they give e's numerator
    and denominator (``evaluation.mask_error``)."""
    if true_mask.shape != decoded_mask.shape or true_mask.shape[:-1] != true_classes.shape:
        raise ValueError(f"shapes differ: labels {true_classes.shape}, true mask {true_mask.shape}, "
                         f"decoded mask {decoded_mask.shape}")
    error = np.abs(unit_mask(decoded_mask).astype(np.float64) - unit_mask(true_mask)).mean(-1)  # (..., H, W)
    one_hot = true_classes[..., None] == np.arange(len(CLASSES))  # (..., H, W, K)
    sums = np.einsum("...hw,...hwk->...k", error, one_hot)  # (..., K)
    return np.stack([sums, one_hot.sum((-3, -2)).astype(np.float64)], -1)


def class_error_metrics(sums: np.ndarray) -> dict[str, float]:
    """e per class, pooled over the pixels of every frame (N, K, 2) where the true mask shows it:
    {"mask_error/<class>"} for each class of ``CLASSES`` with pixels."""
    total = np.asarray(sums).reshape(-1, len(CLASSES), 2).sum(0)  # (K, 2)
    return {f"mask_error/{name}": float(total[k, 0] / total[k, 1])
            for k, name in enumerate(CLASSES) if total[k, 1] > 0}


def class_metrics(counts: np.ndarray) -> dict[str, float]:
    """Pooled IoU and recall per reported class over the frames (N, K, 3) where it is present:
    {"mask_iou/<class>", "mask_recall/<class>", "mask_frames/<class>"}; a class never present
    gets only its frame count (0)."""
    counts = np.asarray(counts).reshape(-1, len(REPORTED), 3)
    metrics = {}
    for k, name in enumerate(REPORTED):
        present = counts[:, k][counts[:, k, 1] > 0]  # (n, 3)
        metrics[f"mask_frames/{name}"] = float(len(present))
        if len(present):
            inter, true, decoded = present.sum(0)
            metrics[f"mask_iou/{name}"] = float(inter / (true + decoded - inter))
            metrics[f"mask_recall/{name}"] = float(inter / true)
    return metrics


def nearest_vehicle(true_classes: np.ndarray, ego_pixel: tuple[float, float]) -> np.ndarray | None:
    """(H, W) bool pixels of the true vehicle blob (8-connected) nearest the ego pixel (row, col),
    or None when no vehicle is in view."""
    count, blobs = cv2.connectedComponents((true_classes == VEHICLE).astype(np.uint8), connectivity=8)
    if count < 2:
        return None
    rows, cols = np.nonzero(blobs)
    distance = np.hypot(rows + 0.5 - ego_pixel[0], cols + 0.5 - ego_pixel[1])
    return blobs == blobs[rows[np.argmin(distance)], cols[np.argmin(distance)]]


def ego_pixel(sensors_config) -> tuple[float, float]:
    """The ego centre's continuous (row, col) in the mask."""
    size, res = sensors_config.image_size, sensors_config.view_m / sensors_config.image_size
    return size - sensors_config.ego_offset_m / res, size / 2


def collision_frames(true_classes: np.ndarray, decoded_classes: np.ndarray,
                     sensors_config) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per frame (N, H, W) labels, each (N,) bool, of the true vehicle nearest the ego: whether
    one is in view; whether the decoded mask shows it (any of its pixels decoded as vehicle); and
    whether it is drawn there, not only hazed over: the IoU of its pixels with the decoded vehicle
    pixels inside its bounding box grown by ``DRAWN_MARGIN`` pixels is at least ``DRAWN_IOU``."""
    in_view, decoded, drawn = (np.zeros(len(true_classes), bool) for _ in range(3))
    for i, (true, guess) in enumerate(zip(true_classes, decoded_classes)):
        blob = nearest_vehicle(true, ego_pixel(sensors_config))
        if blob is not None:
            rows, cols = np.nonzero(blob)
            window = (slice(max(rows.min() - DRAWN_MARGIN, 0), rows.max() + DRAWN_MARGIN + 1),
                      slice(max(cols.min() - DRAWN_MARGIN, 0), cols.max() + DRAWN_MARGIN + 1))
            near = guess[window] == VEHICLE
            overlap = np.sum(blob[window] & near)
            in_view[i], decoded[i] = True, bool(np.any(blob & (guess == VEHICLE)))
            drawn[i] = overlap >= DRAWN_IOU * np.sum(blob[window] | near)
    return in_view, decoded, drawn


def collision_metrics(marks: Sequence[tuple[np.ndarray, ...]]) -> dict[str, float]:
    """Over collisions (one :func:`collision_frames` triple each, frames up to the impact): the
    share whose true mask showed a vehicle in any of the last ``COLLISION_FRAMES`` frames, the
    share whose decoded mask showed that (nearest) vehicle in any of them, and the share where it
    was drawn (its local IoU at least ``DRAWN_IOU``) in any of them; and the mean number of
    frames, ending at the impact, in which a vehicle was in view without a break (capped by the
    frames kept: the warning the policy had)."""
    if not len(marks):
        return {}
    rates = [np.mean([bool(np.any(mark[k][-COLLISION_FRAMES:])) for mark in marks]) for k in range(3)]
    view_frames = [len(mark[0]) - (np.flatnonzero(~mark[0])[-1] + 1 if not np.all(mark[0]) else 0)
                   for mark in marks]
    return {"collision_vehicle_in_view_rate": float(rates[0]),
            "collision_vehicle_decoded_rate": float(rates[1]),
            "collision_vehicle_drawn_rate": float(rates[2]), "collisions": float(len(marks)),
            "collision_vehicle_view_frames": float(np.mean(view_frames))}
