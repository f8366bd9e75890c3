"""The static world map: a road network's drivable area and lane markings as one label raster.

Rasterised once per network and drawing parameters (``cached_world_map``); every sensor image
is then a warp of it.
"""

from __future__ import annotations

import dataclasses
import weakref

import cv2
import ml_collections
import numpy as np

from jax_interp_drive.envs.drawing import FIXED_SHIFT, draw_polylines, fixed

# Labels of the static world map.
LABEL_OFFROAD = 0
LABEL_ROAD = 1
LABEL_MARKING = 2  # painted line (camera and bird-eye)
LABEL_MARKING_MARGIN = 3  # widening of a painted line that only the bird-eye shows

_MAX_MAP_SIDE_PX = 32000  # cv2.remap (behind warpAffine/warpPerspective) needs sides < 32767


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

    def world_from_map(self) -> np.ndarray:
        """(3, 3) affine: OpenCV map coordinates (col, row, 1) -> world (x, y, 1)."""
        return np.linalg.inv(self.map_from_world())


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

    def to_map(world_points):  # (n, 2) world -> (n, 2) int32 fixed-point map coordinates
        return fixed(world_points @ transform[:, :2].T + transform[:, 2])

    for _, _, left, right in sampled:  # one polygon per call: overlapping lanes must not cancel
        outline = to_map(np.concatenate([left, right[::-1]]))
        cv2.fillPoly(world_map.labels, [outline], LABEL_ROAD, cv2.LINE_8, FIXED_SHIFT)

    pieces = []  # fixed-point polylines of every painted line
    for lane, longitudinal, left, right in sampled:
        for side, boundary in enumerate((left, right)):
            line_type = lane.line_types[side] if lane.line_types else LineType.NONE
            if line_type in (LineType.CONTINUOUS, LineType.CONTINUOUS_LINE):
                pieces.append(to_map(boundary))
            elif line_type == LineType.STRIPED:
                phase = np.mod(longitudinal, config.stripe_spacing_m) < config.stripe_length_m
                starts = np.flatnonzero(phase & ~np.r_[False, phase[:-1]])
                ends = np.flatnonzero(phase & ~np.r_[phase[1:], False])
                # each stripe runs from its first sample to the sample after its last one
                pieces += [to_map(boundary[a : b + 2]) for a, b in zip(starts, ends) if b + 1 < len(boundary)]
    # The wide band the bird-eye shows first, then the painted core the camera shows on top.
    for label, width_m in ((LABEL_MARKING_MARGIN, config.marking_width_m),
                           (LABEL_MARKING, config.camera_marking_width_m)):
        if pieces:
            draw_polylines(world_map.labels, pieces, label, width_m * pixels_per_m)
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
