"""OpenCV sensors: front camera, ray-cast lidar and semantic bird-eye mask.

All three images are drawn with OpenCV from road geometry and vehicle states (never pygame).
The static layers of a road network (drivable area, lane markings) are rasterised once into a
label map of the whole network (cached per network); each render is then one warp of that map
plus one ``cv2.fillConvexPoly`` per vehicle box. The map is ``world_map.py``'s; each image has
its own module (``birdeye.py``, ``lidar.py``, ``camera.py``), and this one composes them.

Coordinate convention (handedness). highway-env's world has x to the right and y *down* on its
pygame screen, and that screen is the top view: a lane's positive lateral offset is the driver's
right (highway-env calls side 0, lateral ``-w/2``, "left"). For an ego at ``(x, y)`` with heading
``h`` the forward axis is ``f = (cos h, sin h)`` and the driver's right is ``r = (-sin h, cos h)``.
Every image is ego-centred and rotated so that ``f`` points up (row 0 is the farthest ahead) and
``r`` points to the image's right (last column), exactly as highway-env's own renderer shows the
scene after rotating it heading-up: a vehicle on the ego's left is on the left in the bird-eye,
lidar and camera images. A world point at forward distance ``u`` and rightward distance ``v`` from
the ego centre lies at continuous image coordinates ``col = S/2 + v/res``,
``row = S - ego_offset_m/res - u/res`` with ``res = view_m / S`` metres per pixel; pixel ``(i, j)``
covers ``[i, i+1) x [j, j+1)``. Heights for the camera and lidar are metres above the ground.

Images (uint8 RGB, ``(S, S, 3)``):
  * ``birdeye``: off-road black, drivable area grey, lane markings white (striped or continuous
    per highway-env line type), the route as a thick blue polyline, stop lines coloured by signal
    state, other vehicles' boxes green with fading history frames (older = darker), ego box red.
  * ``lidar``: ``lidar_rays`` rays cast from the ego over an obstacle raster (off-road counts as
    kerb/buildings, plus the vehicle boxes): one ``cv2.remap`` through a precomputed table of
    ray samples, first hit by ``argmax``. Green channel: the first obstacle hit of each ray;
    red channel: ground returns, where the downward beams of a ``lidar_channels``-beam sensor at
    ``lidar_height_m`` meet the ground (rings) before that hit; blue channel: the route.
    Obstacles are treated as taller than the sensor (no beam passes over a car).
  * ``camera``: a pinhole camera on the ego looking forward: the ground (road, painted lines,
    stop lines, grass) through one ``cv2.warpPerspective`` of the label map (the ground-plane
    homography composed with the map transform), sky above the horizon, vehicles as shaded 3-D
    boxes (back faces culled, clipped at the near plane) drawn far-to-near.
"""

from __future__ import annotations

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.config import merge_config
from jax_interp_drive.envs.birdeye import (BIRDEYE_EGO_RGB, BIRDEYE_MARKING_RGB, BIRDEYE_OFFROAD_RGB,
                                           BIRDEYE_ROAD_RGB, BIRDEYE_ROUTE_RGB, BIRDEYE_VEHICLE_RGB,
                                           STOP_LINE_RGB, BirdEye)
from jax_interp_drive.envs.camera import (CAMERA_MARKING_RGB, CAMERA_OFFROAD_RGB, CAMERA_ROAD_RGB,
                                          CAMERA_SKY_RGB, CAMERA_VEHICLE_END_RGB, CAMERA_VEHICLE_SIDE_RGB,
                                          CAMERA_VEHICLE_TOP_RGB, Camera)
from jax_interp_drive.envs.drawing import (box_corners, boxes_on_canvas, canvas_from_ego, canvas_sizes,
                                           ego_from_world, fixed)
from jax_interp_drive.envs.lidar import Lidar
from jax_interp_drive.envs.world_map import LABEL_OFFROAD, cached_world_map

# The images' colours are importable from here with the rig that draws them.
__all__ = ["BIRDEYE_EGO_RGB", "BIRDEYE_MARKING_RGB", "BIRDEYE_OFFROAD_RGB", "BIRDEYE_ROAD_RGB",
           "BIRDEYE_ROUTE_RGB", "BIRDEYE_VEHICLE_RGB", "CAMERA_MARKING_RGB", "CAMERA_OFFROAD_RGB",
           "CAMERA_ROAD_RGB", "CAMERA_SKY_RGB", "CAMERA_VEHICLE_END_RGB", "CAMERA_VEHICLE_SIDE_RGB",
           "CAMERA_VEHICLE_TOP_RGB", "LABEL_OFFROAD", "SENSOR_NAMES", "STOP_LINE_RGB", "SensorRig",
           "default_config"]

SENSOR_NAMES = ("camera", "lidar", "birdeye")  # the rig's images, in display order


def default_config() -> ml_collections.ConfigDict:
    """The sensor defaults: gym-carla's view (32 m across, ego 12 m from the bottom, 64 px)."""
    return ml_collections.ConfigDict(
        dict(
            image_size=64,  # S: output images are (S, S, 3)
            view_m=32.0,  # metres across the bird-eye and lidar images
            ego_offset_m=12.0,  # ego centre above the bottom edge
            history_frames=4,  # bird-eye frames per vehicle, the current one included
            route_width_m=2.5,
            supersample=2,  # draw at S * supersample, then area-average down to S
            map_resolution_m=0.25,  # metres per pixel of the cached world label map
            map_margin_m=5.0,  # map border around the outermost lane points
            lane_sample_m=0.5,  # spacing of the points sampled along each lane
            marking_width_m=0.75,  # bird-eye: wider than paint, so that it survives at 0.5 m/px
            camera_marking_width_m=0.25,  # painted width the camera sees
            stripe_length_m=3.0,
            stripe_spacing_m=4.33,  # start-to-start distance of striped markings
            stop_line_width_m=1.0,
            lidar_range_m=32.0,
            lidar_rays=720,
            lidar_height_m=2.0,
            lidar_channels=32,  # beams, evenly spread over the vertical field of view
            lidar_upper_fov_deg=10.0,
            lidar_lower_fov_deg=-30.0,
            camera_fov_deg=90.0,  # horizontal and vertical (square pixels, square image)
            camera_height_m=1.6,
            camera_pitch_deg=5.0,  # downward tilt
            camera_forward_m=0.5,  # camera ahead of the ego centre
            camera_max_distance_m=80.0,  # vehicles farther than this are not drawn
            vehicle_height_m=1.5,
        )
    )


def _validate_config(config: ml_collections.ConfigDict) -> None:
    positive = [
        "image_size", "view_m", "history_frames", "route_width_m", "supersample",
        "map_resolution_m", "lane_sample_m", "marking_width_m", "camera_marking_width_m",
        "stripe_length_m",
        "stripe_spacing_m", "stop_line_width_m", "lidar_range_m", "lidar_rays", "lidar_height_m",
        "lidar_channels", "camera_fov_deg", "camera_height_m", "camera_max_distance_m",
        "vehicle_height_m",
    ]
    for key in positive:
        if not config[key] > 0:
            raise ValueError(f"env.sensors.{key} must be positive, got {config[key]}")
    if not 0.0 <= config.ego_offset_m < config.view_m:
        raise ValueError(
            f"env.sensors.ego_offset_m must lie in [0, view_m={config.view_m}), "
            f"got {config.ego_offset_m}"
        )
    if not config.camera_fov_deg < 170.0:
        raise ValueError(f"env.sensors.camera_fov_deg must be < 170, got {config.camera_fov_deg}")
    if not config.lidar_lower_fov_deg < config.lidar_upper_fov_deg:
        raise ValueError("env.sensors.lidar_lower_fov_deg must be below lidar_upper_fov_deg")
    if config.map_margin_m < 0:
        raise ValueError(f"env.sensors.map_margin_m must be >= 0, got {config.map_margin_m}")


def _as_array(value, name: str, shape: tuple) -> np.ndarray:
    """Float64 array checked against ``shape`` (-1 = any length) and for finite values."""
    array = np.asarray(value, dtype=np.float64)
    if array.ndim != len(shape) or any(s != -1 and s != a for s, a in zip(shape, array.shape)):
        wanted = "(" + ", ".join("N" if s == -1 else str(s) for s in shape) + ")"
        raise ValueError(f"{name} must have shape {wanted}, got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{name} contains non-finite values")
    return array


def _checked_inputs(ego, others, route, stop_lines, stop_states):
    """``SensorRig.render``'s arguments as float arrays, with shapes and values checked."""

    def rows(value, name, shape):  # an empty list or array of any shape is accepted as 0 rows
        return _as_array(np.reshape(value, (-1, *shape[1:])) if np.size(value) == 0 else value,
                         name, shape)

    ego = _as_array(ego, "ego", (5,))
    others = rows(others, "others", (-1, 5))
    route = rows(route, "route", (-1, 2))
    for name, boxes in (("ego", ego[None]), ("others", others)):
        if np.any(boxes[:, 3:] <= 0):
            raise ValueError(f"{name} length and width must be positive")
    if (stop_lines is None) != (stop_states is None):
        raise ValueError("stop_lines and stop_states must be given together")
    if stop_lines is None:
        stop_lines, stop_states = np.zeros((0, 2, 2)), np.zeros((0,), np.int8)
    stop_lines = rows(stop_lines, "stop_lines", (-1, 2, 2))
    stop_states = np.asarray(stop_states)
    if stop_states.shape != (len(stop_lines),):
        raise ValueError(
            f"stop_states must have shape ({len(stop_lines)},) to match stop_lines, "
            f"got {stop_states.shape}"
        )
    if stop_states.size and (
        not np.issubdtype(stop_states.dtype, np.integer)
        or stop_states.min() < 0 or stop_states.max() > 2
    ):
        raise ValueError(f"stop_states must be integers in {{0, 1, 2}}, got {stop_states}")
    return ego, others, route, stop_lines, stop_states


class SensorRig:
    """Draws the camera, lidar and bird-eye images of one road network."""

    def __init__(self, road_network, config=None):
        self.config = merge_config(default_config(), config, name="env.sensors")
        _validate_config(self.config)
        c = self.config
        self.world_map = cached_world_map(road_network, c)
        # S, Sf (the drawing canvas side) and canvas pixels per metre
        self.size, self.fine_size, self.fine_ppm = canvas_sizes(c)
        self._world_from_map = self.world_map.world_from_map()  # (3, 3)
        self._canvas_from_ego_fine = canvas_from_ego(self.fine_size, c.view_m, c.ego_offset_m)  # (3, 3)
        self.birdeye, self.lidar, self.camera = BirdEye(c), Lidar(c), Camera(c, self.world_map)

    def reset(self) -> None:
        """Forgets the vehicle history (call at the start of an episode)."""
        self.birdeye.reset()

    def render(self, ego, others, route, stop_lines=None, stop_states=None) -> dict[str, np.ndarray]:
        """Draws the three images and appends ``others`` to the bird-eye history.

        Args:
          ego: (5,) [x, y, heading, length, width] in highway-env world coordinates.
          others: (N, 5) the other vehicles, same layout (N may be 0).
          route: (K, 2) world polyline ahead of the ego (K may be 0).
          stop_lines: (M, 2, 2) world segments, or None.
          stop_states: (M,) signal state per stop line: 0 green, 1 yellow, 2 red.
        Returns:
          {"camera", "lidar", "birdeye"}: uint8 (S, S, 3) RGB images.
        """
        ego, others, route, stop_lines, stop_states = _checked_inputs(
            ego, others, route, stop_lines, stop_states
        )
        shrunk = self._shrunk_boxes(ego, others)  # (N + 1, 4, 2), the ego last
        canvas_from_world = self._canvas_from_ego_fine @ ego_from_world(ego)  # (3, 3)
        labels = cv2.warpAffine(
            self.world_map.labels,
            (canvas_from_world @ self._world_from_map)[:2],
            (self.fine_size, self.fine_size), flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT, borderValue=LABEL_OFFROAD,
        )  # (Sf, Sf) uint8
        ego_px = fixed(shrunk[-1] @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2])
        boxes_px = boxes_on_canvas(shrunk[:-1], canvas_from_world, self.fine_size)  # (n, 4, 2) fixed point
        route_px = None
        if len(route):
            route_px = fixed(route @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2])
        images = {
            "birdeye": self.birdeye.draw(ego[:2], labels, ego_px, boxes_px, route_px, canvas_from_world,
                                         stop_lines, stop_states),
            "lidar": self.lidar.draw(labels, boxes_px, route_px),
            "camera": self.camera.draw(ego, others, stop_lines, stop_states),
        }
        self.birdeye.remember(shrunk[:-1])
        return images

    def remember(self, ego, others) -> None:
        """Appends ``others`` to the bird-eye history without drawing (a tick no one observes);
        ``ego`` (5,) and ``others`` (N, 5) as in :meth:`render`."""
        ego, others, *_ = _checked_inputs(ego, others, (), None, None)
        self.birdeye.remember(self._shrunk_boxes(ego, others)[:-1])

    def _shrunk_boxes(self, ego: np.ndarray, others: np.ndarray) -> np.ndarray:
        """(N + 1, 4, 2) world corners of ``others`` and then the ego, one canvas pixel smaller
        (OpenCV fills both boundary pixels)."""
        return box_corners(np.vstack([others, ego[None]]), shrink=1.0 / self.fine_ppm)

    def composite(self, images, scale=4) -> np.ndarray:
        """Side-by-side camera | lidar | bird-eye, upscaled ``scale`` times, with titles."""
        if not isinstance(scale, int) or scale < 1:
            raise ValueError(f"scale must be a positive int, got {scale!r}")
        panels = []
        for name in SENSOR_NAMES:
            if name not in images:
                raise ValueError(f"composite needs images['{name}']; got keys {sorted(images)}")
            image = np.asarray(images[name])
            if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
                raise ValueError(f"images['{name}'] must be uint8 (H, W, 3), got "
                                 f"{image.dtype} {image.shape}")
            big = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
            title = np.full((24, big.shape[1], 3), 255, np.uint8)
            cv2.putText(title, name, (4, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
            panels.append(np.concatenate([title, big], axis=0))
        if len({panel.shape for panel in panels}) != 1:
            raise ValueError("composite needs the three images to have the same size")
        gap = np.full((panels[0].shape[0], 4, 3), 255, np.uint8)
        return np.concatenate([panels[0], gap, panels[1], gap, panels[2]], axis=1)
