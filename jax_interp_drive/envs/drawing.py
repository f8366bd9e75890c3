"""Fixed-point OpenCV drawing and the ego frame, shared by the world map and the sensors.

OpenCV draws at sub-pixel precision from int32 points scaled by ``FIXED_SCALE``; the frames
(world, ego, canvas) follow the convention in ``sensors.py``'s docstring.
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

FIXED_SHIFT = 8  # sub-pixel bits for OpenCV drawing
FIXED_SCALE = 1 << FIXED_SHIFT


def canvas_sizes(config: ml_collections.ConfigDict) -> tuple[int, int, float]:
    """``(S, Sf, canvas pixels per metre)``: output side, supersampled drawing canvas side."""
    fine_size = config.image_size * config.supersample
    return config.image_size, fine_size, fine_size / config.view_m


def canvas_from_ego(size: int, view_m: float, ego_offset_m: float) -> np.ndarray:
    """(3, 3) affine: ego frame (u, v, 1) -> OpenCV coordinates (col, row, 1) of a
    ``size``-pixel view ``view_m`` across, the ego ``ego_offset_m`` above its bottom edge."""
    p = size / view_m
    row0 = size - ego_offset_m * p - 0.5
    return np.array([[0.0, p, size / 2 - 0.5], [-p, 0.0, row0], [0.0, 0.0, 1.0]])


def box_corners(boxes: np.ndarray, shrink: float = 0.0) -> np.ndarray:
    """(N, 5) [x, y, heading, length, width] -> (N, 4, 2) world corners.

    Order: front-left, front-right, rear-right, rear-left (left = negative lateral). ``shrink``
    (metres) is taken off the length and width (OpenCV fills both boundary pixels).
    """
    cos, sin = np.cos(boxes[:, 2]), np.sin(boxes[:, 2])
    half_length = np.maximum(boxes[:, 3] - shrink, 1e-3) / 2
    half_width = np.maximum(boxes[:, 4] - shrink, 1e-3) / 2
    along = np.array([1.0, 1.0, -1.0, -1.0])[None, :] * half_length[:, None]  # (N, 4)
    across = np.array([-1.0, 1.0, 1.0, -1.0])[None, :] * half_width[:, None]  # (N, 4)
    x = boxes[:, 0:1] + along * cos[:, None] - across * sin[:, None]
    y = boxes[:, 1:2] + along * sin[:, None] + across * cos[:, None]
    return np.stack([x, y], axis=-1)


def ego_from_world(ego: np.ndarray) -> np.ndarray:
    """(3, 3) affine: world (x, y, 1) -> ego frame (forward u, right v, 1)."""
    cos, sin = np.cos(ego[2]), np.sin(ego[2])
    x, y = ego[0], ego[1]
    return np.array([[cos, sin, -cos * x - sin * y], [-sin, cos, sin * x - cos * y], [0.0, 0.0, 1.0]])


def line_thickness(width_px: float) -> int:
    """OpenCV ``thickness`` for a line about ``width_px`` wide: sub-pixel lines come out
    ``2k + 1`` pixels wide for thickness ``2k`` (and 1 for thickness 1); ties round up."""
    half = int(np.floor((width_px - 1) / 2 + 0.5))
    return 1 if half <= 0 else 2 * half


def fixed(points: np.ndarray) -> np.ndarray:
    """Points (..., 2) -> int32 fixed-point points for OpenCV's ``shift`` argument."""
    return np.round(points * FIXED_SCALE).astype(np.int32)


def draw_polylines(canvas: np.ndarray, polylines: list, colour, width_px: float) -> None:
    """Draws open fixed-point polylines, each (K, 2) int32, about ``width_px`` pixels wide."""
    cv2.polylines(canvas, polylines, False, colour, line_thickness(width_px), cv2.LINE_8, FIXED_SHIFT)


def boxes_on_canvas(corners: np.ndarray, canvas_from_world: np.ndarray, size: int) -> np.ndarray:
    """World box corners (N, 4, 2) -> fixed-point canvas corners (n, 4, 2) of the boxes
    that overlap a ``size``-pixel canvas."""
    pixels = corners @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2]
    overlaps = np.all(pixels.max(axis=1) >= -1, axis=1) & np.all(
        pixels.min(axis=1) <= size, axis=1
    )
    return fixed(pixels[overlaps])
