"""The rig's bird-eye image: the semantic mask of roads, markings, route, signals and vehicles.

Each class has its own colour (``mask_metrics.py`` reads the classes back from them); the other
vehicles' boxes keep ``history_frames - 1`` fading past frames, older ones darker.
"""

from __future__ import annotations

import collections

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.envs.drawing import (FIXED_SHIFT, boxes_on_canvas, canvas_sizes, draw_polylines, fixed,
                                           line_thickness)
from jax_interp_drive.envs.world_map import LABEL_MARKING, LABEL_MARKING_MARGIN, LABEL_OFFROAD, LABEL_ROAD

# Bird-eye mask colours (RGB).
BIRDEYE_OFFROAD_RGB = (0, 0, 0)
BIRDEYE_ROAD_RGB = (110, 110, 110)
BIRDEYE_MARKING_RGB = (255, 255, 255)
BIRDEYE_ROUTE_RGB = (0, 0, 255)
BIRDEYE_VEHICLE_RGB = (0, 255, 0)  # current frame; history frames are darker greens
BIRDEYE_EGO_RGB = (255, 0, 0)
# Stop-line colour per signal state: 0 green (cyan), 1 yellow, 2 red (magenta). Pure green and
# red are taken by the vehicles and the ego.
STOP_LINE_RGB = ((0, 255, 255), (255, 255, 0), (255, 0, 255))


class BirdEye:
    """Draws the bird-eye image and keeps the other vehicles' past boxes."""

    def __init__(self, config: ml_collections.ConfigDict):
        self.config = c = config
        self.size, self.fine_size, self.fine_ppm = canvas_sizes(config)
        # past frames' shrunk world corners of the other vehicles, (N, 4, 2) each, oldest first
        self._history = collections.deque(maxlen=c.history_frames - 1)
        self._history_greens = [  # oldest first, the current frame (255) excluded
            round(255 * (c.history_frames - age) / c.history_frames)
            for age in range(c.history_frames - 1, 0, -1)
        ]
        self._palette = np.zeros((256, 1, 3), np.uint8)  # cv2.LUT table, label -> RGB
        for label, rgb in ((LABEL_OFFROAD, BIRDEYE_OFFROAD_RGB), (LABEL_ROAD, BIRDEYE_ROAD_RGB),
                           (LABEL_MARKING, BIRDEYE_MARKING_RGB), (LABEL_MARKING_MARGIN, BIRDEYE_MARKING_RGB)):
            self._palette[label, 0] = rgb

    def reset(self) -> None:
        """Forgets the vehicle history."""
        self._history.clear()

    def remember(self, corners: np.ndarray) -> None:
        """Keeps the other vehicles' shrunk world corners (N, 4, 2) as the newest past frame."""
        self._history.append(corners)

    def draw(self, ego_xy, labels, ego_px, boxes_px, route_px, canvas_from_world, stop_lines,
             stop_states) -> np.ndarray:
        """(S, S, 3) image from the canvas labels (Sf, Sf), the ego, vehicle and route pixels
        (fixed point), the world-to-canvas affine and the stop lines with their states."""
        canvas = cv2.LUT(cv2.cvtColor(labels, cv2.COLOR_GRAY2RGB), self._palette)
        if route_px is not None:  # canvas: (Sf, Sf, 3)
            draw_polylines(canvas, [route_px], BIRDEYE_ROUTE_RGB, self.config.route_width_m * self.fine_ppm)
        near = np.hypot(*(stop_lines.mean(axis=1) - ego_xy).T) <= self.config.view_m
        stop_lines, stop_states = stop_lines[near], stop_states[near]
        line_px = stop_lines @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2]  # (m, 2, 2)
        thickness = line_thickness(self.config.stop_line_width_m * self.fine_ppm)
        for segment, state in zip(fixed(line_px).tolist(), stop_states.tolist()):
            cv2.line(canvas, segment[0], segment[1], STOP_LINE_RGB[state], thickness,
                     cv2.LINE_8, FIXED_SHIFT)
        for past, green in zip(self._history, self._history_greens[-len(self._history):]):
            for polygon in boxes_on_canvas(past, canvas_from_world, self.fine_size):  # oldest first
                cv2.fillConvexPoly(canvas, polygon, (0, green, 0), cv2.LINE_8, FIXED_SHIFT)
        for polygon in boxes_px:
            cv2.fillConvexPoly(canvas, polygon, BIRDEYE_VEHICLE_RGB, cv2.LINE_8, FIXED_SHIFT)
        cv2.fillConvexPoly(canvas, ego_px, BIRDEYE_EGO_RGB, cv2.LINE_8, FIXED_SHIFT)
        return cv2.resize(canvas, (self.size, self.size), interpolation=cv2.INTER_AREA)
