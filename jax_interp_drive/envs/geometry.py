"""Vectorised highway-env lane and box geometry, for the fast road classes.

:class:`LaneArrays` holds a road network's lanes as arrays and computes lane coordinates,
headings and the stock ``distance_with_heading`` for many points at once; :func:`boxes_separated`
and :func:`rectangles_intersect` decide highway-env's box tests for many pairs at once. Each
vectorised test reports a case as certain only when its figure is more than ``TOL`` from the
stock threshold; the callers (``road_network.py``, ``roads.py``) leave the others to the stock
scalar code.
"""

from __future__ import annotations

import numpy as np
from highway_env.road.lane import CircularLane, SineLane, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

from jax_interp_drive.envs import town as town_lib

TOL = 1e-6  # [m] slack of every vectorised pre-filter over the stock threshold


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class LaneArrays:
    """The network's lanes as arrays, in ``RoadNetwork`` iteration order (the stock tie order)."""

    def __init__(self, network: RoadNetwork):
        items = list(network.lanes_dict().items())
        self.indices: list[LaneIndex] = [index for index, _ in items]
        self.lanes = [lane for _, lane in items]
        self.ids = {index: k for k, index in enumerate(self.indices)}
        n = len(self.lanes)
        self.circular = np.zeros(n, dtype=bool)
        self.origin = np.zeros((n, 2))  # straight: start; circular: centre
        self.direction = np.zeros((n, 2))
        self.lateral = np.zeros((n, 2))
        self.heading = np.zeros(n)
        self.length = np.zeros(n)
        self.width = np.zeros(n)
        self.amplitude = np.zeros(n)  # sine lanes (0 for straight ones)
        self.pulsation = np.zeros(n)
        self.phase = np.zeros(n)
        self.radius = np.ones(n)  # circular lanes
        self.start_phase = np.zeros(n)
        self.turn = np.ones(n)  # circular lanes: +1 clockwise, -1 otherwise
        self.lipschitz = np.ones(n)  # distance(p) >= euclidean distance to the lane / lipschitz
        for k, lane in enumerate(self.lanes):
            self.length[k], self.width[k] = lane.length, lane.width_at(0.0)
            if isinstance(lane, CircularLane):
                self.circular[k] = True
                self.origin[k] = lane.center
                self.radius[k], self.start_phase[k], self.turn[k] = (
                    lane.radius, lane.start_phase, lane.direction)
            elif isinstance(lane, StraightLane):
                self.origin[k], self.direction[k] = lane.start, lane.direction
                self.lateral[k], self.heading[k] = lane.direction_lateral, lane.heading
                if isinstance(lane, SineLane):
                    self.amplitude[k], self.pulsation[k], self.phase[k] = (
                        lane.amplitude, lane.pulsation, lane.phase)
                    self.lipschitz[k] = 1.0 + abs(lane.amplitude * lane.pulsation)
            else:
                raise TypeError(f"FastRoadNetwork does not index {type(lane).__name__} lanes")
        points = [town_lib.lane_points(lane, step=0.5) for lane in self.lanes]
        sag = 0.5**2 / (8 * np.maximum(self.radius, 1.0)) + 1e-3  # chord-to-arc error, margin
        self.box_lo = np.array([p.min(axis=0) for p in points]) - sag[:, None]
        self.box_hi = np.array([p.max(axis=0) for p in points]) + sag[:, None]

    def local(self, ids: np.ndarray, positions: np.ndarray) -> tuple[np.ndarray, ...]:
        """Lane coordinates of ``positions[i]`` on lane ``ids[i]``, vectorised.

        Returns ``(s, r, ambiguous)``: longitudinal and lateral coordinates as the stock
        ``local_coordinates`` computes them, and where a circular lane's angle sits on its wrap
        discontinuity (where the vectorised and stock ``s`` may differ by a full turn).
        """
        delta = positions - self.origin[ids]
        s = np.einsum("ij,ij->i", delta, self.direction[ids])
        r = np.einsum("ij,ij->i", delta, self.lateral[ids])
        r = r - self.amplitude[ids] * np.sin(self.pulsation[ids] * s + self.phase[ids])
        circ = self.circular[ids]
        ambiguous = np.zeros(len(ids), dtype=bool)
        if circ.any():
            d, c = delta[circ], ids[circ]
            rel = _wrap_to_pi(np.arctan2(d[:, 1], d[:, 0]) - self.start_phase[c])
            s[circ] = self.turn[c] * rel * self.radius[c]
            r[circ] = self.turn[c] * (self.radius[c] - np.hypot(d[:, 0], d[:, 1]))
            ambiguous[circ] = np.abs(rel) > np.pi - 1e-6
        return s, r, ambiguous

    def heading_at(self, ids: np.ndarray, s: np.ndarray) -> np.ndarray:
        heading = self.heading[ids] + np.arctan(
            self.amplitude[ids] * self.pulsation[ids] * np.cos(self.pulsation[ids] * s + self.phase[ids]))
        circ = self.circular[ids]
        c = ids[circ]
        heading[circ] = (self.turn[c] * s[circ] / self.radius[c] + self.start_phase[c]
                         + np.pi / 2 * self.turn[c])
        return heading

    def distance(self, ids: np.ndarray, positions: np.ndarray, headings: np.ndarray | None):
        """Stock ``distance_with_heading`` of ``positions[i]`` to lane ``ids[i]``, vectorised."""
        s, r, _ = self.local(ids, positions)
        length = self.length[ids]
        dist = np.abs(r) + np.maximum(s - length, 0) + np.maximum(-s, 0)
        if headings is not None:
            dist = dist + np.abs(_wrap_to_pi(headings - self.heading_at(ids, s)))
        return dist


def _corners(pos: np.ndarray, heading: np.ndarray, size: np.ndarray) -> np.ndarray:
    """``(N, 4, 2)`` corners of boxes (as ``RoadObject.polygon``, without the closing point)."""
    half = size / 2
    local = np.stack([-half, half * [-1, 1], half, half * [1, -1]], axis=1)  # (N, 4, 2)
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    return np.stack([c * local[..., 0] - s * local[..., 1], s * local[..., 0] + c * local[..., 1]], -1) + pos[:, None]


def boxes_separated(pos, heading, size, travel, i, j) -> np.ndarray:
    """Whether boxes ``i`` and ``j`` certainly neither intersect nor will (stock SAT test with
    the displacement ``travel * direction``), by more than ``1e-6`` on some axis."""
    corners = _corners(pos, heading, size)
    direction = np.stack([np.cos(heading), np.sin(heading)], -1)
    disp = travel[:, None] * direction
    axes = np.stack([direction[i], direction[i] @ [[0, 1], [-1, 0]], direction[j], direction[j] @ [[0, 1], [-1, 0]]], 1)
    pa = np.einsum("pkd,pad->pak", corners[i], axes)  # (P, axes, 4)
    pb = np.einsum("pkd,pad->pak", corners[j], axes)
    vp = np.einsum("pd,pad->pa", disp[i] - disp[j], axes)
    min_a, max_a = pa.min(-1) + np.minimum(vp, 0), pa.max(-1) + np.maximum(vp, 0)
    min_b, max_b = pb.min(-1), pb.max(-1)
    gap = np.where(min_a < min_b, min_b - max_a, min_a - max_b)
    return (gap > TOL).any(axis=1)


def rectangles_intersect(c1, h1, size1, c2, h2, size2) -> tuple[np.ndarray, np.ndarray]:
    """Stock ``rotated_rectangles_intersect`` of boxes ``(centre, heading, [length, width])``,
    vectorised over leading axes: ``(certainly True, certainly False)`` (1e-6 from flipping)."""

    def corner_inside(c_a, h_a, size_a, c_b, h_b, size_b):  # stock has_corner_inside(a, b)
        l, w = size_a[..., 0:1] / 2, size_a[..., 1:2] / 2
        zero = np.zeros_like(l)
        # rect_corners(include_midpoints=True, include_center=True): 4 corners, centre, midpoints.
        px = np.concatenate([-l, -l, l, l, zero, -l, l, zero, zero], -1)
        py = np.concatenate([-w, w, w, -w, zero, zero, zero, -w, w], -1)
        ca, sa = np.cos(h_a)[..., None], np.sin(h_a)[..., None]
        dx = ca * px - sa * py + c_a[..., 0:1] - c_b[..., 0:1]
        dy = sa * px + ca * py + c_a[..., 1:2] - c_b[..., 1:2]
        cb, sb = np.cos(h_b)[..., None], np.sin(h_b)[..., None]
        # point_in_rotated_rectangle rotates by +angle, as stock does.
        margin = np.minimum(size_b[..., 0:1] / 2 - np.abs(cb * dx - sb * dy),
                            size_b[..., 1:2] / 2 - np.abs(sb * dx + cb * dy))
        return (margin > TOL).any(-1), (margin < -TOL).all(-1)

    yes_12, no_12 = corner_inside(c1, h1, size1, c2, h2, size2)
    yes_21, no_21 = corner_inside(c2, h2, size2, c1, h1, size1)
    return yes_12 | yes_21, no_12 & no_21
