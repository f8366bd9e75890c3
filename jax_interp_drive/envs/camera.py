"""The rig's front camera: a pinhole camera over the world map's ground and 3-D vehicle boxes.

The ground (road, painted lines, grass) is one ``cv2.warpPerspective`` of the world map through
the ground-plane homography; stop lines are drawn on the ground in the bird-eye's signal colours;
vehicles are shaded boxes, back faces culled and clipped at the near plane, drawn far to near.
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.envs.birdeye import STOP_LINE_RGB
from jax_interp_drive.envs.drawing import FIXED_SCALE, FIXED_SHIFT, box_corners, canvas_sizes, ego_from_world, fixed
from jax_interp_drive.envs.world_map import (LABEL_MARKING, LABEL_MARKING_MARGIN, LABEL_OFFROAD, LABEL_ROAD,
                                             WorldMap)

# Camera colours (RGB).
CAMERA_SKY_RGB = (150, 200, 235)
CAMERA_OFFROAD_RGB = (70, 105, 55)
CAMERA_ROAD_RGB = (85, 85, 90)
CAMERA_MARKING_RGB = (235, 235, 235)
CAMERA_VEHICLE_END_RGB = (40, 70, 160)  # front and rear faces
CAMERA_VEHICLE_SIDE_RGB = (25, 45, 110)
CAMERA_VEHICLE_TOP_RGB = (70, 105, 200)

_CAMERA_NEAR_M = 0.05
# Faces of a 3-D box as indices into its 8 corners (0-3 bottom, 4-7 top; corner order of
# box_corners): front, right, rear, left, top; and their camera colours.
_BOX_FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
_BOX_FACE_RGB = (
    CAMERA_VEHICLE_END_RGB, CAMERA_VEHICLE_SIDE_RGB, CAMERA_VEHICLE_END_RGB,
    CAMERA_VEHICLE_SIDE_RGB, CAMERA_VEHICLE_TOP_RGB,
)


def _clip_near(points: np.ndarray, near: float) -> np.ndarray:
    """Clips a planar polygon (k, 3) in camera coordinates to ``z >= near`` (Sutherland-Hodgman)."""
    depth = points[:, 2].tolist()
    kept = []
    for k, current in enumerate(points):
        following = (k + 1) % len(points)
        if depth[k] >= near:
            kept.append(current)
        if (depth[k] >= near) != (depth[following] >= near):
            t = (near - depth[k]) / (depth[following] - depth[k])
            kept.append(current + t * (points[following] - current))
    return np.array(kept).reshape(-1, 3)


class Camera:
    """Draws the camera image of one world map."""

    def __init__(self, config: ml_collections.ConfigDict, world_map: WorldMap):
        self.config, self.world_map = config, world_map
        self.size, self.fine_size, self.fine_ppm = canvas_sizes(config)
        self._world_from_map = world_map.world_from_map()  # (3, 3)
        self._palette = np.zeros((256, 1, 3), np.uint8)  # cv2.LUT table, label -> RGB
        for label, rgb in ((LABEL_OFFROAD, CAMERA_OFFROAD_RGB), (LABEL_ROAD, CAMERA_ROAD_RGB),
                           (LABEL_MARKING, CAMERA_MARKING_RGB), (LABEL_MARKING_MARGIN, CAMERA_ROAD_RGB)):
            self._palette[label, 0] = rgb
        c = self.config
        self._focal = (self.fine_size / 2) / np.tan(np.deg2rad(c.camera_fov_deg) / 2)
        self._principal = self.fine_size / 2 - 0.5
        pitch = np.deg2rad(c.camera_pitch_deg)
        # rows: the camera's right, down and viewing axes in the camera-ground frame (u', v, w)
        self._camera_axes = np.array(
            [[0.0, 1.0, 0.0], [-np.sin(pitch), 0.0, -np.cos(pitch)], [np.cos(pitch), 0.0, -np.sin(pitch)]]
        )
        self._camera_position = np.array([0.0, 0.0, c.camera_height_m])
        f, p, h = self._focal, self._principal, c.camera_height_m
        # camera-ground (u', v, 1) on the road plane -> homogeneous canvas pixel (col, row, 1)
        self._cam_from_ground = np.array(
            [
                [p * np.cos(pitch), f, p * h * np.sin(pitch)],
                [p * np.cos(pitch) - f * np.sin(pitch), 0.0, (f * np.cos(pitch) + p * np.sin(pitch)) * h],
                [np.cos(pitch), 0.0, h * np.sin(pitch)],
            ]
        )
        rows = (np.arange(self.fine_size) - p) / f
        self._sky_rows = int(np.sum(rows <= -np.tan(pitch)))  # top rows at or above the horizon

    def draw(self, ego, others, stop_lines, stop_states) -> np.ndarray:
        """(S, S, 3) image of the ego (5,), the others (N, 5), stop lines (M, 2, 2) and states (M,)."""
        c = self.config
        ground_from_world = ego_from_world(ego)  # camera-ground frame: (u - camera_forward_m, v)
        ground_from_world[0, 2] -= c.camera_forward_m
        homography = self._cam_from_ground @ ground_from_world @ self._world_from_map
        labels = cv2.warpPerspective(
            self.world_map.labels, homography, (self.fine_size, self.fine_size),
            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=LABEL_OFFROAD,
        )  # (Sf, Sf)
        canvas = cv2.LUT(cv2.cvtColor(labels, cv2.COLOR_GRAY2RGB), self._palette)
        canvas[: self._sky_rows] = CAMERA_SKY_RGB  # canvas: (Sf, Sf, 3)
        to_ground = ground_from_world[:2]

        near = np.hypot(*(stop_lines.mean(axis=1) - ego[:2]).T) <= c.camera_max_distance_m
        stop_lines, stop_states = stop_lines[near], stop_states[near]
        if len(stop_lines):
            along = stop_lines[:, 1] - stop_lines[:, 0]  # (M, 2)
            normal = np.stack([-along[:, 1], along[:, 0]], -1)
            half = normal / np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-6)
            half *= c.stop_line_width_m / 2
            quads = np.stack(  # (M, 4, 2) world
                [stop_lines[:, 0] - half, stop_lines[:, 1] - half,
                 stop_lines[:, 1] + half, stop_lines[:, 0] + half], 1
            )
            quads = quads @ to_ground[:, :2].T + to_ground[:, 2]
            camera = self._to_camera(np.concatenate([quads, np.zeros((*quads.shape[:2], 1))], -1))
            seen = np.any(camera[:, :, 2] >= _CAMERA_NEAR_M, axis=1)  # (m,) not wholly behind
            for quad, state in zip(camera[seen], stop_states[seen].tolist()):
                self._fill_polygon(canvas, quad, STOP_LINE_RGB[state])

        others = others[np.hypot(others[:, 0] - ego[0], others[:, 1] - ego[1])
                        <= c.camera_max_distance_m]
        corners = box_corners(others) @ to_ground[:, :2].T + to_ground[:, 2]  # (n, 4, 2) (u', v)
        corners = corners[np.any(corners[:, :, 0] > 0.0, axis=1)]  # not wholly behind the camera
        if len(corners):
            self._draw_boxes(canvas, corners)
        return cv2.resize(canvas, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _draw_boxes(self, canvas: np.ndarray, corners: np.ndarray) -> None:
        """Draws vehicle boxes, ground corners (n, 4, 2) in the camera-ground frame, far to near."""
        c = self.config
        points = np.zeros((len(corners), 8, 3))  # bottom corners, then top ones (u', v, w)
        points[:, :4, :2] = points[:, 4:, :2] = corners
        points[:, 4:, 2] = c.vehicle_height_m
        camera = self._to_camera(points)  # (n, 8, 3)
        in_front = camera[..., 2] >= _CAMERA_NEAR_M  # (n, 8)
        pixels = self._focal * camera[..., :2] / np.maximum(camera[..., 2:], _CAMERA_NEAR_M)
        pixels = fixed(np.clip(pixels + self._principal, -(2.0**20), 2.0**20))  # (n, 8, 2)
        cols = pixels[..., 0] / FIXED_SCALE
        off_image = in_front.all(1) & ((cols < -1).all(1) | (cols > self.fine_size).all(1))
        drawn = in_front.any(1) & ~off_image  # (n,)
        centres = corners.mean(axis=1)  # (n, 2)
        middles = (corners + corners[:, [1, 2, 3, 0]]) / 2  # (n, 4, 2) side-face centres
        facing = np.einsum("nkd,nkd->nk", -middles, middles - centres[:, None]) > 0  # (n, 4)
        facing = np.concatenate(
            [facing, np.full((len(corners), 1), c.camera_height_m > c.vehicle_height_m)], 1
        )  # (n, 5): side faces towards the camera, and the top when seen from above
        face_in_front = in_front[:, _BOX_FACES]  # (n, 5, 4)
        whole = (facing & face_in_front.all(-1)).tolist()  # drawn directly
        partial = (facing & face_in_front.any(-1) & ~face_in_front.all(-1)).tolist()  # clipped
        order = np.argsort(-np.hypot(centres[:, 0], centres[:, 1]))  # far to near
        for n in order[drawn[order]].tolist():
            for face in range(5):
                if whole[n][face]:
                    cv2.fillConvexPoly(canvas, pixels[n, _BOX_FACES[face]], _BOX_FACE_RGB[face],
                                       cv2.LINE_8, FIXED_SHIFT)
                elif partial[n][face]:
                    self._fill_polygon(canvas, camera[n, _BOX_FACES[face]],
                                              _BOX_FACE_RGB[face])

    def _to_camera(self, ground_points: np.ndarray) -> np.ndarray:
        """(..., 3) camera-ground (u', v, height) -> (..., 3) camera (x right, y down, z depth)."""
        return (ground_points - self._camera_position) @ self._camera_axes.T

    def _fill_polygon(self, canvas, camera_points, colour) -> None:
        """Fills a planar convex polygon (k, 3) in camera coordinates, clipped at the near plane."""
        clipped = _clip_near(camera_points, _CAMERA_NEAR_M)
        if len(clipped) < 3:
            return
        pixels = self._focal * clipped[:, :2] / clipped[:, 2:] + self._principal
        polygon = fixed(np.clip(pixels, -(2.0**20), 2.0**20))  # int32 overflow guard
        cv2.fillConvexPoly(canvas, polygon, colour, cv2.LINE_8, FIXED_SHIFT)
