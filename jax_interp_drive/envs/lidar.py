"""The rig's lidar image: rays cast over an obstacle raster, the ground rings and the route.

Every ray sample is a precomputed pixel, so a frame is one ``cv2.remap`` of the obstacle raster
(off-road plus the vehicle boxes) and one ``argmax`` per ray for its first hit; ``sensors.py``
describes the channels.
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.envs.drawing import FIXED_SHIFT, canvas_from_ego, canvas_sizes, draw_polylines
from jax_interp_drive.envs.world_map import LABEL_OFFROAD

# Lidar channel intensities: red ground returns, green obstacle returns, blue route.
LIDAR_ON = 255


class Lidar:
    """Draws the lidar image from the rig's drawing canvas."""

    def __init__(self, config: ml_collections.ConfigDict):
        """Pixel tables of every ray sample (canvas and output) and of the ground rings."""
        self.config = config
        self.size, self.fine_size, self.fine_ppm = canvas_sizes(config)
        c = self.config
        azimuth = np.linspace(0.0, 2 * np.pi, c.lidar_rays, endpoint=False)  # (R,)
        step = 1.0 / self.fine_ppm
        distance = np.arange(1, int(c.lidar_range_m / step) + 1) * step  # (L,)
        direction = np.stack([np.cos(azimuth), np.sin(azimuth)], -1)  # (R, 2) in (u, v)
        to_canvas = canvas_from_ego(self.fine_size, c.view_m, c.ego_offset_m)[:2]
        to_output = canvas_from_ego(self.size, c.view_m, c.ego_offset_m)[:2]
        samples = distance[None, :, None] * direction[:, None, :]  # (R, L, 2) in (u, v)
        _, fine_valid = _pixel_index(samples, to_canvas, self.fine_size)  # (R, L)
        inside = distance <= np.max(np.where(fine_valid, distance[None], 0.0))
        distance, samples = distance[inside], samples[:, inside]
        canvas_xy = (samples @ to_canvas[:, :2].T + to_canvas[:, 2]).astype(np.float32)
        # cv2.remap table (nearest pixel); samples off the canvas read the border: free space
        self._ray_map, _ = cv2.convertMaps(canvas_xy, None, cv2.CV_16SC2, nninterpolation=True)
        out_index, _ = _pixel_index(
            distance[None, :, None] * direction[:, None, :], to_output, self.size
        )
        self._ray_out = out_index  # (R, L), only read where the fine sample is valid
        self._ray_distance = distance  # (L,)
        elevations = np.linspace(c.lidar_upper_fov_deg, c.lidar_lower_fov_deg, c.lidar_channels)
        below = np.deg2rad(elevations[elevations < 0])
        rings = c.lidar_height_m / np.tan(-below)
        self._ring_distance = rings[rings <= c.lidar_range_m]  # (K,)
        ring_index, ring_valid = _pixel_index(
            self._ring_distance[None, :, None] * direction[:, None, :],
            to_output, self.size,
        )
        self._ring_out = ring_index  # (R, K)
        self._ring_valid = ring_valid

    def draw(self, labels, boxes_px, route_px) -> np.ndarray:
        """(S, S, 3) image from the canvas labels (Sf, Sf), vehicle and route pixels (fixed point)."""
        obstacles = (labels == LABEL_OFFROAD).astype(np.uint8)  # (Sf, Sf) kerb / buildings
        for polygon in boxes_px:
            cv2.fillConvexPoly(obstacles, polygon, 1, cv2.LINE_8, FIXED_SHIFT)
        hits = cv2.remap(obstacles, self._ray_map, None, cv2.INTER_NEAREST,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=0)  # (R, L) uint8
        first = np.argmax(hits.view(bool), axis=1)  # (R,) first obstacle sample (bool: faster)
        rays = np.arange(len(first))
        did_hit = hits[rays, first] > 0
        hit_distance = np.where(did_hit, self._ray_distance[first], np.inf)  # (R,)
        image = np.zeros((3, self.size * self.size), np.uint8)
        ground = self._ring_valid & (self._ring_distance[None, :] < hit_distance[:, None])
        image[0, self._ring_out[ground]] = LIDAR_ON
        image[1, self._ray_out[rays[did_hit], first[did_hit]]] = LIDAR_ON
        if route_px is not None:
            route_mask = np.zeros((self.fine_size, self.fine_size), np.uint8)
            draw_polylines(route_mask, [route_px], LIDAR_ON, self.config.route_width_m * self.fine_ppm)
            route = cv2.resize(route_mask, (self.size, self.size), interpolation=cv2.INTER_AREA)
            image[2] = route.ravel()
        return np.ascontiguousarray(image.reshape(3, self.size, self.size).transpose(1, 2, 0))


def _pixel_index(ego_points, to_canvas, size):
    """Flat pixel indices and in-image flags of ego-frame points (..., 2) on a canvas."""
    pixel = ego_points @ to_canvas[:, :2].T + to_canvas[:, 2]  # (..., 2) OpenCV (col, row)
    col, row = np.floor(pixel[..., 0] + 0.5), np.floor(pixel[..., 1] + 0.5)
    valid = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    return (np.where(valid, row * size + col, 0)).astype(np.int64), valid
