"""OpenCV sensors: front camera, ray-cast lidar and semantic bird-eye mask.

All three images are drawn with OpenCV from road geometry and vehicle states (never pygame).
The static layers of a road network (drivable area, lane markings) are rasterised once into a
label map of the whole network (cached per network); each render is then one warp of that map
plus one ``cv2.fillConvexPoly`` per vehicle box.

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

import collections
import dataclasses
import weakref

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.config import merge_config

SENSOR_NAMES = ("camera", "lidar", "birdeye")  # the rig's images, in display order

# Labels of the static world map.
LABEL_OFFROAD = 0
LABEL_ROAD = 1
LABEL_MARKING = 2  # painted line (camera and bird-eye)
LABEL_MARKING_MARGIN = 3  # widening of a painted line that only the bird-eye shows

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

# Lidar channel intensities: red ground returns, green obstacle returns, blue route.
LIDAR_ON = 255

# Camera colours (RGB).
CAMERA_SKY_RGB = (150, 200, 235)
CAMERA_OFFROAD_RGB = (70, 105, 55)
CAMERA_ROAD_RGB = (85, 85, 90)
CAMERA_MARKING_RGB = (235, 235, 235)
CAMERA_VEHICLE_END_RGB = (40, 70, 160)  # front and rear faces
CAMERA_VEHICLE_SIDE_RGB = (25, 45, 110)
CAMERA_VEHICLE_TOP_RGB = (70, 105, 200)

_FIXED_SHIFT = 8  # sub-pixel bits for OpenCV drawing
_FIXED_SCALE = 1 << _FIXED_SHIFT
_MAX_MAP_SIDE_PX = 32000  # cv2.remap (behind warpAffine/warpPerspective) needs sides < 32767
_CAMERA_NEAR_M = 0.05
# Faces of a 3-D box as indices into its 8 corners (0-3 bottom, 4-7 top; corner order of
# _box_corners): front, right, rear, left, top; and their camera colours.
_BOX_FACES = np.array([[0, 1, 5, 4], [1, 2, 6, 5], [2, 3, 7, 6], [3, 0, 4, 7], [4, 5, 6, 7]])
_BOX_FACE_RGB = (
    CAMERA_VEHICLE_END_RGB, CAMERA_VEHICLE_SIDE_RGB, CAMERA_VEHICLE_END_RGB,
    CAMERA_VEHICLE_SIDE_RGB, CAMERA_VEHICLE_TOP_RGB,
)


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


# ----------------------------------------------------------------------------- world map


@dataclasses.dataclass(frozen=True)
class WorldMap:
    """Static label map of a road network: ``labels[row, col]`` for world ``(x, y)``."""

    labels: np.ndarray  # (H, W) uint8, LABEL_*
    origin: np.ndarray  # (2,) world (x, y) of the map's top-left corner
    pixels_per_m: float

    def map_from_world(self) -> np.ndarray:
        """(3, 3) affine: world (x, y, 1) -> OpenCV map coordinates (col, row, 1)."""
        p = self.pixels_per_m
        return np.array(
            [[p, 0.0, -p * self.origin[0] - 0.5], [0.0, p, -p * self.origin[1] - 0.5], [0, 0, 1]]
        )


_MAP_CACHE: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _lane_samples(lane, step_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Longitudinal samples (n,), left boundary (n, 2) and right boundary (n, 2) of a lane."""
    count = max(2, int(np.ceil(lane.length / step_m)) + 1)
    longitudinal = np.linspace(0.0, lane.length, count)
    half_widths = [lane.width_at(s) / 2 for s in longitudinal]
    left = np.array([lane.position(s, -w) for s, w in zip(longitudinal, half_widths)])
    right = np.array([lane.position(s, w) for s, w in zip(longitudinal, half_widths)])
    return longitudinal, left, right


def _network_lanes(road_network) -> list:
    """Every lane of a RoadNetwork; raises TypeError for anything else."""
    if not hasattr(road_network, "graph") or not isinstance(road_network.graph, dict):
        raise TypeError(
            f"road_network must be a highway_env RoadNetwork, got {type(road_network).__name__}"
        )
    return [lane for roads in road_network.graph.values() for lanes in roads.values() for lane in lanes]


def build_world_map(road_network, config: ml_collections.ConfigDict) -> WorldMap:
    """Rasterises every lane of ``road_network``: drivable area, then lane markings.

    Striped lines follow highway-env's pattern (``stripe_length_m`` on, every
    ``stripe_spacing_m``); CONTINUOUS and CONTINUOUS_LINE sides are solid; NONE is not drawn.
    """
    from highway_env.road.lane import LineType

    sampled = [(lane, *_lane_samples(lane, config.lane_sample_m)) for lane in _network_lanes(road_network)]
    if not sampled:
        raise ValueError("road_network has no lanes to draw")
    points = np.concatenate([np.concatenate([left, right]) for _, _, left, right in sampled])
    origin = points.min(axis=0) - config.map_margin_m
    extent = points.max(axis=0) + config.map_margin_m - origin
    pixels_per_m = 1.0 / config.map_resolution_m
    width, height = np.ceil(extent * pixels_per_m).astype(int) + 1
    if max(width, height) > _MAX_MAP_SIDE_PX:
        raise ValueError(
            f"world map would be {width}x{height} px (limit {_MAX_MAP_SIDE_PX}); raise "
            f"env.sensors.map_resolution_m (now {config.map_resolution_m}) for this network"
        )
    world_map = WorldMap(np.zeros((height, width), np.uint8), origin, pixels_per_m)
    transform = world_map.map_from_world()[:2]

    def fixed(world_points):  # (n, 2) world -> (n, 2) int32 fixed-point map coordinates
        pixels = world_points @ transform[:, :2].T + transform[:, 2]
        return np.round(pixels * _FIXED_SCALE).astype(np.int32)

    for _, _, left, right in sampled:  # one polygon per call: overlapping lanes must not cancel
        outline = fixed(np.concatenate([left, right[::-1]]))
        cv2.fillPoly(world_map.labels, [outline], LABEL_ROAD, cv2.LINE_8, _FIXED_SHIFT)

    pieces = []  # fixed-point polylines of every painted line
    for lane, longitudinal, left, right in sampled:
        for side, boundary in enumerate((left, right)):
            line_type = lane.line_types[side] if lane.line_types else LineType.NONE
            if line_type in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                pieces.append(fixed(boundary))
            elif line_type == LineType.STRIPED:
                phase = np.mod(longitudinal, config.stripe_spacing_m) < config.stripe_length_m
                starts = np.flatnonzero(phase & ~np.r_[False, phase[:-1]])
                ends = np.flatnonzero(phase & ~np.r_[phase[1:], False])
                # each stripe runs from its first sample to the sample after its last one
                pieces += [fixed(boundary[a : b + 2]) for a, b in zip(starts, ends) if b + 1 < len(boundary)]
    # The wide band the bird-eye shows first, then the painted core the camera shows on top.
    for label, width_m in ((LABEL_MARKING_MARGIN, config.marking_width_m),
                           (LABEL_MARKING, config.camera_marking_width_m)):
        if pieces:
            cv2.polylines(world_map.labels, pieces, False, label,
                          _line_thickness(width_m * pixels_per_m), cv2.LINE_8, _FIXED_SHIFT)
    return world_map


def cached_world_map(road_network, config: ml_collections.ConfigDict) -> WorldMap:
    """``build_world_map`` memoised per network object and drawing parameters."""
    _network_lanes(road_network)  # type check before taking a weak reference
    key = tuple(
        config[k]
        for k in ("map_resolution_m", "map_margin_m", "lane_sample_m", "marking_width_m",
                  "camera_marking_width_m", "stripe_length_m", "stripe_spacing_m")
    )
    per_network = _MAP_CACHE.setdefault(road_network, {})
    if key not in per_network:
        per_network[key] = build_world_map(road_network, config)
    return per_network[key]


# ----------------------------------------------------------------------------- geometry


def _box_corners(boxes: np.ndarray, shrink: float = 0.0) -> np.ndarray:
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


def _ego_from_world(ego: np.ndarray) -> np.ndarray:
    """(3, 3) affine: world (x, y, 1) -> ego frame (forward u, right v, 1)."""
    cos, sin = np.cos(ego[2]), np.sin(ego[2])
    x, y = ego[0], ego[1]
    return np.array([[cos, sin, -cos * x - sin * y], [-sin, cos, sin * x - cos * y], [0.0, 0.0, 1.0]])


def _line_thickness(width_px: float) -> int:
    """OpenCV ``thickness`` for a line about ``width_px`` wide: sub-pixel lines come out
    ``2k + 1`` pixels wide for thickness ``2k`` (and 1 for thickness 1); ties round up."""
    half = int(np.floor((width_px - 1) / 2 + 0.5))
    return 1 if half <= 0 else 2 * half


def _fixed(points: np.ndarray) -> np.ndarray:
    return np.round(points * _FIXED_SCALE).astype(np.int32)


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


# ----------------------------------------------------------------------------- the rig


class SensorRig:
    """Draws the camera, lidar and bird-eye images of one road network."""

    def __init__(self, road_network, config=None):
        self.config = merge_config(default_config(), config, name="env.sensors")
        _validate_config(self.config)
        c = self.config
        self.world_map = cached_world_map(road_network, c)
        self.size = c.image_size
        self.fine_size = c.image_size * c.supersample  # Sf: drawing canvas side
        self.fine_ppm = self.fine_size / c.view_m  # canvas pixels per metre
        # past frames' shrunk world corners of the other vehicles, (N, 4, 2) each, oldest first
        self._history = collections.deque(maxlen=c.history_frames - 1)
        self._history_greens = [  # oldest first, the current frame (255) excluded
            round(255 * (c.history_frames - age) / c.history_frames)
            for age in range(c.history_frames - 1, 0, -1)
        ]
        self._birdeye_palette = np.zeros((256, 1, 3), np.uint8)  # cv2.LUT tables, label -> RGB
        self._camera_palette = np.zeros((256, 1, 3), np.uint8)
        for label, bird, cam in (
            (LABEL_OFFROAD, BIRDEYE_OFFROAD_RGB, CAMERA_OFFROAD_RGB),
            (LABEL_ROAD, BIRDEYE_ROAD_RGB, CAMERA_ROAD_RGB),
            (LABEL_MARKING, BIRDEYE_MARKING_RGB, CAMERA_MARKING_RGB),
            (LABEL_MARKING_MARGIN, BIRDEYE_MARKING_RGB, CAMERA_ROAD_RGB),
        ):
            self._birdeye_palette[label, 0], self._camera_palette[label, 0] = bird, cam
        self._world_from_map = np.linalg.inv(self.world_map.map_from_world())  # (3, 3)
        self._canvas_from_ego_fine = self._canvas_from_ego()  # (3, 3)
        self._init_lidar_tables()
        self._init_camera()

    # -- set-up

    def _canvas_from_ego(self, size: int | None = None) -> np.ndarray:
        """(3, 3) affine: ego frame (u, v, 1) -> OpenCV coordinates (col, row, 1) of a
        ``size``-pixel view (default: the supersampled drawing canvas)."""
        s = self.fine_size if size is None else size
        p = s / self.config.view_m
        row0 = s - self.config.ego_offset_m * p - 0.5
        return np.array([[0.0, p, s / 2 - 0.5], [-p, 0.0, row0], [0.0, 0.0, 1.0]])

    def _init_lidar_tables(self) -> None:
        """Pixel tables of every ray sample (canvas and output) and of the ground rings."""
        c = self.config
        azimuth = np.linspace(0.0, 2 * np.pi, c.lidar_rays, endpoint=False)  # (R,)
        step = 1.0 / self.fine_ppm
        distance = np.arange(1, int(c.lidar_range_m / step) + 1) * step  # (L,)
        direction = np.stack([np.cos(azimuth), np.sin(azimuth)], -1)  # (R, 2) in (u, v)
        to_canvas = self._canvas_from_ego()[:2]
        to_output = self._canvas_from_ego(self.size)[:2]
        samples = distance[None, :, None] * direction[:, None, :]  # (R, L, 2) in (u, v)
        _, fine_valid = self._pixel_index(samples, to_canvas, self.fine_size)  # (R, L)
        inside = distance <= np.max(np.where(fine_valid, distance[None], 0.0))
        distance, samples = distance[inside], samples[:, inside]
        canvas_xy = (samples @ to_canvas[:, :2].T + to_canvas[:, 2]).astype(np.float32)
        # cv2.remap table (nearest pixel); samples off the canvas read the border: free space
        self._ray_map, _ = cv2.convertMaps(canvas_xy, None, cv2.CV_16SC2, nninterpolation=True)
        out_index, _ = self._pixel_index(
            distance[None, :, None] * direction[:, None, :], to_output, self.size
        )
        self._ray_out = out_index  # (R, L), only read where the fine sample is valid
        self._ray_distance = distance  # (L,)
        elevations = np.linspace(c.lidar_upper_fov_deg, c.lidar_lower_fov_deg, c.lidar_channels)
        below = np.deg2rad(elevations[elevations < 0])
        rings = c.lidar_height_m / np.tan(-below)
        self._ring_distance = rings[rings <= c.lidar_range_m]  # (K,)
        ring_index, ring_valid = self._pixel_index(
            self._ring_distance[None, :, None] * direction[:, None, :],
            to_output, self.size,
        )
        self._ring_out = ring_index  # (R, K)
        self._ring_valid = ring_valid

    @staticmethod
    def _pixel_index(ego_points, to_canvas, size):
        """Flat pixel indices and in-image flags of ego-frame points (..., 2) on a canvas."""
        pixel = ego_points @ to_canvas[:, :2].T + to_canvas[:, 2]  # (..., 2) OpenCV (col, row)
        col, row = np.floor(pixel[..., 0] + 0.5), np.floor(pixel[..., 1] + 0.5)
        valid = (col >= 0) & (col < size) & (row >= 0) & (row < size)
        return (np.where(valid, row * size + col, 0)).astype(np.int64), valid

    def _init_camera(self) -> None:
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

    def reset(self) -> None:
        """Forgets the vehicle history (call at the start of an episode)."""
        self._history.clear()

    # -- rendering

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
        canvas_from_world = self._canvas_from_ego_fine @ _ego_from_world(ego)  # (3, 3)
        labels = cv2.warpAffine(
            self.world_map.labels,
            (canvas_from_world @ self._world_from_map)[:2],
            (self.fine_size, self.fine_size), flags=cv2.INTER_NEAREST,
            borderMode=cv2.BORDER_CONSTANT, borderValue=LABEL_OFFROAD,
        )  # (Sf, Sf) uint8
        # OpenCV fills both boundary pixels, so boxes are drawn one canvas pixel smaller.
        shrunk = _box_corners(np.vstack([others, ego[None]]), shrink=1.0 / self.fine_ppm)
        ego_px = _fixed(shrunk[-1] @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2])
        boxes_px = self._on_canvas(shrunk[:-1], canvas_from_world)  # (n, 4, 2) fixed point
        route_px = None
        if len(route):
            route_px = _fixed(route @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2])
        images = {
            "birdeye": self._birdeye(ego[:2], labels, ego_px, boxes_px, route_px, canvas_from_world,
                                     stop_lines, stop_states),
            "lidar": self._lidar(labels, boxes_px, route_px),
            "camera": self._camera(ego, others, stop_lines, stop_states),
        }
        self._history.append(shrunk[:-1])
        return images

    def _on_canvas(self, corners: np.ndarray, canvas_from_world: np.ndarray) -> np.ndarray:
        """World box corners (N, 4, 2) -> fixed-point canvas corners (n, 4, 2) of the boxes
        that overlap the canvas."""
        pixels = corners @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2]
        overlaps = np.all(pixels.max(axis=1) >= -1, axis=1) & np.all(
            pixels.min(axis=1) <= self.fine_size, axis=1
        )
        return _fixed(pixels[overlaps])

    def _draw_route(self, canvas, route_px, colour) -> None:
        """Draws the route polyline (fixed-point canvas pixels (K, 2)) ``route_width_m`` wide."""
        thickness = _line_thickness(self.config.route_width_m * self.fine_ppm)
        cv2.polylines(canvas, [route_px], False, colour, thickness, cv2.LINE_8, _FIXED_SHIFT)

    def _birdeye(self, ego_xy, labels, ego_px, boxes_px, route_px, canvas_from_world, stop_lines,
                 stop_states) -> np.ndarray:
        canvas = cv2.LUT(cv2.cvtColor(labels, cv2.COLOR_GRAY2RGB), self._birdeye_palette)
        if route_px is not None:  # canvas: (Sf, Sf, 3)
            self._draw_route(canvas, route_px, BIRDEYE_ROUTE_RGB)
        near = np.hypot(*(stop_lines.mean(axis=1) - ego_xy).T) <= self.config.view_m
        stop_lines, stop_states = stop_lines[near], stop_states[near]
        line_px = stop_lines @ canvas_from_world[:2, :2].T + canvas_from_world[:2, 2]  # (m, 2, 2)
        thickness = _line_thickness(self.config.stop_line_width_m * self.fine_ppm)
        for segment, state in zip(_fixed(line_px).tolist(), stop_states.tolist()):
            cv2.line(canvas, segment[0], segment[1], STOP_LINE_RGB[state], thickness,
                     cv2.LINE_8, _FIXED_SHIFT)
        for past, green in zip(self._history, self._history_greens[-len(self._history):]):
            for polygon in self._on_canvas(past, canvas_from_world):  # oldest first
                cv2.fillConvexPoly(canvas, polygon, (0, green, 0), cv2.LINE_8, _FIXED_SHIFT)
        for polygon in boxes_px:
            cv2.fillConvexPoly(canvas, polygon, BIRDEYE_VEHICLE_RGB, cv2.LINE_8, _FIXED_SHIFT)
        cv2.fillConvexPoly(canvas, ego_px, BIRDEYE_EGO_RGB, cv2.LINE_8, _FIXED_SHIFT)
        return cv2.resize(canvas, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _lidar(self, labels, boxes_px, route_px) -> np.ndarray:
        obstacles = (labels == LABEL_OFFROAD).astype(np.uint8)  # (Sf, Sf) kerb / buildings
        for polygon in boxes_px:
            cv2.fillConvexPoly(obstacles, polygon, 1, cv2.LINE_8, _FIXED_SHIFT)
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
            self._draw_route(route_mask, route_px, LIDAR_ON)
            route = cv2.resize(route_mask, (self.size, self.size), interpolation=cv2.INTER_AREA)
            image[2] = route.ravel()
        return np.ascontiguousarray(image.reshape(3, self.size, self.size).transpose(1, 2, 0))

    def _camera(self, ego, others, stop_lines, stop_states) -> np.ndarray:
        c = self.config
        ground_from_world = _ego_from_world(ego)  # camera-ground frame: (u - camera_forward_m, v)
        ground_from_world[0, 2] -= c.camera_forward_m
        homography = self._cam_from_ground @ ground_from_world @ self._world_from_map
        labels = cv2.warpPerspective(
            self.world_map.labels, homography, (self.fine_size, self.fine_size),
            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=LABEL_OFFROAD,
        )  # (Sf, Sf)
        canvas = cv2.LUT(cv2.cvtColor(labels, cv2.COLOR_GRAY2RGB), self._camera_palette)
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
                self._fill_camera_polygon(canvas, quad, STOP_LINE_RGB[state])

        others = others[np.hypot(others[:, 0] - ego[0], others[:, 1] - ego[1])
                        <= c.camera_max_distance_m]
        corners = _box_corners(others) @ to_ground[:, :2].T + to_ground[:, 2]  # (n, 4, 2) (u', v)
        corners = corners[np.any(corners[:, :, 0] > 0.0, axis=1)]  # not wholly behind the camera
        if len(corners):
            self._draw_camera_boxes(canvas, corners)
        return cv2.resize(canvas, (self.size, self.size), interpolation=cv2.INTER_AREA)

    def _draw_camera_boxes(self, canvas: np.ndarray, corners: np.ndarray) -> None:
        """Draws vehicle boxes, ground corners (n, 4, 2) in the camera-ground frame, far to near."""
        c = self.config
        points = np.zeros((len(corners), 8, 3))  # bottom corners, then top ones (u', v, w)
        points[:, :4, :2] = points[:, 4:, :2] = corners
        points[:, 4:, 2] = c.vehicle_height_m
        camera = self._to_camera(points)  # (n, 8, 3)
        in_front = camera[..., 2] >= _CAMERA_NEAR_M  # (n, 8)
        pixels = self._focal * camera[..., :2] / np.maximum(camera[..., 2:], _CAMERA_NEAR_M)
        pixels = _fixed(np.clip(pixels + self._principal, -(2.0**20), 2.0**20))  # (n, 8, 2)
        cols = pixels[..., 0] / _FIXED_SCALE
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
                                       cv2.LINE_8, _FIXED_SHIFT)
                elif partial[n][face]:
                    self._fill_camera_polygon(canvas, camera[n, _BOX_FACES[face]],
                                              _BOX_FACE_RGB[face])

    def _to_camera(self, ground_points: np.ndarray) -> np.ndarray:
        """(..., 3) camera-ground (u', v, height) -> (..., 3) camera (x right, y down, z depth)."""
        return (ground_points - self._camera_position) @ self._camera_axes.T

    def _fill_camera_polygon(self, canvas, camera_points, colour) -> None:
        """Fills a planar convex polygon (k, 3) in camera coordinates, clipped at the near plane."""
        clipped = _clip_near(camera_points, _CAMERA_NEAR_M)
        if len(clipped) < 3:
            return
        pixels = self._focal * clipped[:, :2] / clipped[:, 2:] + self._principal
        polygon = _fixed(np.clip(pixels, -(2.0**20), 2.0**20))  # int32 overflow guard
        cv2.fillConvexPoly(canvas, polygon, colour, cv2.LINE_8, _FIXED_SHIFT)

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
