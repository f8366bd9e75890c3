"""Fast highway-env road and vehicle subclasses, and the town's NPC traffic.

Stock highway-env spends almost all of a tick in four places (the town with 100 vehicles ran at
0.8 ticks/s on one core with the stock classes); the subclasses here remove them without
changing a single trajectory:

- :class:`FastRoadNetwork` answers ``get_closest_lane_index`` from a grid index: each 10 m cell
  lists only the lanes that can be the closest one for a point in it (a provable bound, below),
  the distances to those are computed vectorised, and the stock per-lane computation runs only
  to break near-ties, so the answer is always the stock one.
- :class:`FastRegulatedRoad` predicts every vehicle's route-following trajectory once per
  regulation step, vectorised (stock: twice per pair of vehicles), and decides highway-env's
  conflict test (centres within a length, then ``rotated_rectangles_intersect``) for all pairs
  and times at once; the stock test, on the stock predictions, runs only for a pair whose outcome
  is within ``1e-6`` of flipping.
- Its ``neighbour_vehicles`` uses a table, built once per ``act`` phase, of which vehicles may be
  on which lane (vectorised on-lane test over the lane-index cells), so a query visits only those
  vehicles; its collision step runs the stock collision test only on pairs that the vectorised
  bounding-circle and separating-axis tests cannot rule out.
- :class:`FastVehicle` predicts its constant-steering trajectory without the stock ``deepcopy`` of
  the vehicle (which copies the whole road with it), integrating the same model on its state.
- :class:`FastIDMVehicle`'s two controllers use ``min``/``max`` instead of ``np.clip`` on scalars.

Every vectorised pre-filter keeps a case whenever its figure is within ``1e-6`` of the stock
threshold, and the stock scalar code decides it; lane assignment is deferred to one batched
query after all vehicles have moved (nothing reads it in between). ``tests/test_traffic.py``
checks that trajectories are bit-identical to the stock classes.

The town's vehicles add behaviour on top of those exact classes (and are tested on their own):
:class:`NPCVehicle` (a :class:`FastIDMVehicle`) stops at red and yellow signals and never
reverses, and :class:`EgoVehicle` (a :class:`FastVehicle`) never reverses.
"""

from __future__ import annotations

import collections
import threading

import numpy as np
from highway_env import utils
from highway_env.road.lane import AbstractLane, CircularLane, SineLane, StraightLane
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from jax_interp_drive.envs import town as town_lib

_TOL = 1e-6  # [m] slack of every vectorised pre-filter over the stock threshold
_CELL = 10.0  # [m] side of a lane-index cell
_BUILD_LOCK = threading.Lock()  # serialises the first build of a shared network's lane arrays


def _clip(x, lo, hi):
    """``np.clip`` of a scalar (same value, 50x faster)."""
    return min(max(x, lo), hi)


def _wrap_to_pi(x: np.ndarray) -> np.ndarray:
    return ((x + np.pi) % (2 * np.pi)) - np.pi


class _LaneArrays:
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


def _separated(pos, heading, size, travel, i, j) -> np.ndarray:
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
    return (gap > _TOL).any(axis=1)


def _rectangles_intersect(c1, h1, size1, c2, h2, size2) -> tuple[np.ndarray, np.ndarray]:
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
        return (margin > _TOL).any(-1), (margin < -_TOL).all(-1)

    yes_12, no_12 = corner_inside(c1, h1, size1, c2, h2, size2)
    yes_21, no_21 = corner_inside(c2, h2, size2, c1, h1, size1)
    return yes_12 | yes_21, no_12 & no_21


class FastRoadNetwork(RoadNetwork):
    """A ``RoadNetwork`` whose closest-lane queries use a grid index (same answers as stock).

    Index: the plane is cut into 10 m cells. For a cell with centre ``c``, any point ``p`` in it
    has a closest-lane distance of at most ``UB = min_j d_j(c) + √2·h + π`` over the straight
    lanes ``j`` (a straight lane's distance is √2-Lipschitz, ``h`` is the cell's half diagonal,
    the heading term is at most π), and lane ``i`` is at distance at least
    ``dist(cell, box_i) / k_i`` (its distance bounds the Euclidean distance to its curve from
    above, up to ``k_i = 1 + |A·ω|`` for a sine lane). The cell lists the lanes whose lower bound
    is at most ``UB``; a query point outside the grid falls back to every lane.
    """

    def __init__(self):
        super().__init__()
        self._arrays: _LaneArrays | None = None
        self._search_lanes: dict = {}

    def add_lane(self, _from: str, _to: str, lane) -> None:
        super().add_lane(_from, _to, lane)
        self._arrays = None
        self._search_lanes = {}

    @property
    def arrays(self) -> _LaneArrays:
        """The lane arrays, built on first use; the grid is complete before they are published.

        Environments in threads of one process share the cached town, so the first use is
        serialised (a module-level lock: the network must stay picklable).
        """
        if self._arrays is None:
            with _BUILD_LOCK:
                if self._arrays is None:
                    arrays = _LaneArrays(self)
                    self._build_grid(arrays)
                    self._arrays = arrays
        return self._arrays

    def _build_grid(self, a: _LaneArrays) -> None:
        lo = a.box_lo.min(axis=0) - 2 * _CELL
        shape = np.ceil((a.box_hi.max(axis=0) + 2 * _CELL - lo) / _CELL).astype(int)
        cell_lo = lo + np.stack(np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij"), -1).reshape(-1, 2) * _CELL
        centres = cell_lo + _CELL / 2
        straight = np.flatnonzero(~a.circular & (a.amplitude == 0))
        n_cells = len(centres)
        ids = np.repeat(straight[None], n_cells, 0).ravel()
        d = a.distance(ids, np.repeat(centres, len(straight), 0), None).reshape(n_cells, -1)
        upper = d.min(axis=1) + _CELL + np.pi  # √2·h = cell side
        gap = np.maximum(0, np.maximum(a.box_lo[None] - (cell_lo + _CELL)[:, None], cell_lo[:, None] - a.box_hi[None]))
        lower = np.linalg.norm(gap, axis=-1) / a.lipschitz[None]  # (cells, lanes)
        keep = lower <= upper[:, None] + _TOL
        width = keep.sum(axis=1).max()
        # Padded candidate table, candidates in lane order (stock tie order), -1 past the end.
        order = np.argsort(~keep, axis=1, kind="stable")[:, :width]
        self._cells = np.where(np.take_along_axis(keep, order, 1), order, -1)
        # Lanes a point of the cell may be "on" (stock on_lane, margin 1 m): |r| <= w / 2 + 1 and
        # -5 m <= s < length + 5 m put it within w / 2 + 1 + 5 m of the lane's curve.
        reach = (a.width / 2 + 1 + AbstractLane.VEHICLE_LENGTH) * a.lipschitz
        near = lower <= reach[None] + _TOL
        order = np.argsort(~near, axis=1, kind="stable")[:, : near.sum(axis=1).max()]
        self._near_cells = np.where(np.take_along_axis(near, order, 1), order, -1)
        self._grid_lo, self._grid_shape = lo, shape

    def _candidates(self, positions: np.ndarray, table: str = "_cells") -> np.ndarray:
        """``(N, C)`` candidate lane ids per position (-1 padding); every lane outside the grid.

        ``table``: ``"_cells"`` (lanes that may be the closest) or ``"_near_cells"`` (lanes the
        position may be on).
        """
        a = self.arrays
        cell = np.floor((positions - self._grid_lo) / _CELL).astype(int)
        inside = np.all((cell >= 0) & (cell < self._grid_shape), axis=1)
        flat = cell[:, 0] * self._grid_shape[1] + cell[:, 1]
        cand = getattr(self, table)[np.where(inside, flat, 0)]
        if not inside.all():
            n = len(a.lanes)
            full = np.full((len(positions), max(n, cand.shape[1])), -1)
            full[:, : cand.shape[1]] = cand
            full[~inside, :n] = np.arange(n)
            cand = full
        return cand

    def vehicles_on_lanes(self, positions: np.ndarray) -> dict[int, dict[int, tuple[float, bool]]]:
        """Which positions may be on which lane (stock ``on_lane`` with a 1 m margin).

        Returns lane id -> {row: (s, sure)}, rows ascending: the positions that may be on the
        lane, their vectorised longitudinal coordinate on it, and whether the vectorised test is
        more than ``1e-6`` from every threshold (else the stock test must decide).
        """
        a = self.arrays
        cand = self._candidates(positions, "_near_cells")
        rows, cols = np.nonzero(cand >= 0)
        ids = cand[rows, cols]
        s, r, ambiguous = a.local(ids, positions[rows])
        half, hi = a.width[ids] / 2 + 1, a.length[ids] + AbstractLane.VEHICLE_LENGTH
        lo = -AbstractLane.VEHICLE_LENGTH
        inside = (np.abs(r) < half - _TOL) & (s > lo + _TOL) & (s < hi - _TOL)
        maybe = ambiguous | ((np.abs(r) <= half + _TOL) & (s >= lo - _TOL) & (s < hi + _TOL))
        sure = inside & ~ambiguous
        rows, ids, s, sure = rows[maybe], ids[maybe], s[maybe], sure[maybe]
        order = np.lexsort((rows, ids))
        table: dict[int, dict[int, tuple[float, bool]]] = {}
        for row, lane_id, s_k, sure_k in zip(rows[order].tolist(), ids[order].tolist(), s[order].tolist(),
                                             sure[order].tolist(), strict=True):
            table.setdefault(lane_id, {})[row] = (s_k, sure_k)
        return table

    def search_lanes(self, lane_index: LaneIndex, connected: bool) -> list[tuple[int, float]]:
        """The lanes ``Road.neighbour_vehicles`` searches, in its order: ``(lane id, offset)``.

        The lane itself (offset 0); with ``connected``, also the same-id (else first) lane of
        every next road (offset: this lane's length) and of every previous road (offset: minus
        that lane's length), as the stock search builds them.
        """
        key = (lane_index, connected)
        if key not in self._search_lanes:
            ids = self.arrays.ids
            lane = self.get_lane(lane_index)
            out = [(ids[lane_index], 0)]
            if connected:
                _from, _to, _id = lane_index
                for to, lanes in self.graph.get(_to, {}).items():
                    if lanes:
                        out.append((ids[(_to, to, _id if _id < len(lanes) else 0)], lane.length))
                for from_, to_dict in self.graph.items():
                    if to_dict.get(_from):
                        k = _id if _id < len(to_dict[_from]) else 0
                        out.append((ids[(from_, _from, k)], -to_dict[_from][k].length))
            self._search_lanes[key] = out
        return self._search_lanes[key]

    def closest_lane_indices(self, positions: np.ndarray, headings: np.ndarray) -> list[LaneIndex]:
        """Batched ``get_closest_lane_index``: ``positions (N, 2)``, ``headings (N,)``."""
        positions = np.asarray(positions, dtype=np.float64).reshape(-1, 2)
        headings = np.asarray(headings, dtype=np.float64).reshape(-1)
        a = self.arrays
        cand = self._candidates(positions)
        valid = cand >= 0
        n, c = cand.shape
        dist = np.full((n, c), np.inf)
        rows = np.repeat(np.arange(n), c).reshape(n, c)[valid]
        dist[valid] = a.distance(cand[valid], positions[rows], headings[rows])
        best = dist.min(axis=1)
        near = dist <= best[:, None] + _TOL
        out = []
        for i in range(n):
            ids = cand[i, near[i]]
            if len(ids) > 1:  # a near-tie: let the stock computation decide, in stock order
                exact = [a.lanes[k].distance_with_heading(positions[i], headings[i]) for k in ids]
                ids = ids[[int(np.argmin(exact))]]
            out.append(a.indices[ids[0]])
        return out

    def get_closest_lane_index(self, position: np.ndarray, heading: float | None = None) -> LaneIndex:
        if heading is None:
            return super().get_closest_lane_index(position, heading)
        return self.closest_lane_indices(position[None], np.array([heading]))[0]


class _CachedPrediction:
    """Stands in for a vehicle in ``RegulatedRoad.is_conflict_possible``, with its prediction."""

    def __init__(self, vehicle: Vehicle, prediction):
        self.LENGTH, self.WIDTH, self._prediction = vehicle.LENGTH, vehicle.WIDTH, prediction

    def predict_trajectory_constant_speed(self, times):
        return self._prediction


class FastRoadMixin(Road):
    """Vectorised neighbour search, batched lane update and collision pre-filter for a ``Road``."""

    _neighbours: tuple | None = None
    deferring_lane_updates: bool = False

    def _neighbour_table(self) -> tuple[list, dict]:
        """The stock search's candidates (``vehicles + objects``, no landmarks) and which lanes
        each may be on (``FastRoadNetwork.vehicles_on_lanes``)."""
        others = [v for v in self.vehicles + self.objects if not isinstance(v, Landmark)]
        positions = np.array([v.position for v in others], dtype=np.float64).reshape(-1, 2)
        return others, self.network.vehicles_on_lanes(positions)

    def act(self) -> None:
        if isinstance(self.network, FastRoadNetwork):
            self._neighbours = self._neighbour_table()  # positions stay put while vehicles act
        try:
            super().act()
        finally:
            self._neighbours = None

    def neighbour_vehicles(self, vehicle: Vehicle, lane_index: LaneIndex = None):
        network = self.network
        if not isinstance(network, FastRoadNetwork):
            return super().neighbour_vehicles(vehicle, lane_index)
        lane_index = lane_index or vehicle.lane_index
        if not lane_index:
            return None, None
        s = network.get_lane(lane_index).local_coordinates(vehicle.position)[0]
        others, table = self._neighbours or self._neighbour_table()
        search = [(network.arrays.lanes[k], offset, table.get(k, {}))
                  for k, offset in network.search_lanes(lane_index, self.neighbour_vehicles_connected_lanes)]
        rows = sorted({row for *_, entries in search for row in entries}) if len(search) > 1 else list(search[0][2])
        # The stock loop over the vehicles that may be on a searched lane: each one's coordinate
        # (plus offset) on the first searched lane it is on, vectorised, with its exact value
        # computed when the stock on-lane test is needed or a comparison is too close to call.
        found = []  # (vehicle, approximate s, lane, offset)
        exact: dict[int, float] = {}
        for row in rows:
            v = others[row]
            if v is vehicle:
                continue
            for search_lane, offset, entries in search:
                entry = entries.get(row)
                if entry is None:
                    continue
                if not entry[1]:
                    s_v, lat_v = search_lane.local_coordinates(v.position)
                    if not search_lane.on_lane(v.position, s_v, lat_v, margin=1):
                        continue
                    exact[len(found)] = s_v + offset
                found.append((v, entry[0] + offset, search_lane, offset))
                break

        def value(k: int) -> float:  # the stock coordinate of found[k] (-1: the vehicle's own)
            if k < 0:
                return s
            if k not in exact:
                v, _, search_lane, offset = found[k]
                exact[k] = search_lane.local_coordinates(v.position)[0] + offset
            return exact[k]

        def le(i: int, j: int) -> bool:  # value(i) <= value(j), vectorised unless too close to call
            a_i, a_j = (s if i < 0 else found[i][1]), (s if j < 0 else found[j][1])
            return a_i <= a_j if abs(a_i - a_j) > _TOL else value(i) <= value(j)

        front = rear = None
        for k in range(len(found)):
            ahead = le(-1, k)
            if ahead and (front is None or le(k, front)):
                front = k
            if not ahead and (rear is None or not le(k, rear)):
                rear = k
        return (None if front is None else found[front][0], None if rear is None else found[rear][0])

    def step(self, dt: float) -> None:
        self.deferring_lane_updates = True
        try:
            for vehicle in self.vehicles:
                vehicle.step(dt)
        finally:
            self.deferring_lane_updates = False
        self.update_lanes(self.vehicles)
        vehicles = self.vehicles
        n = len(vehicles)
        pos = np.array([v.position for v in vehicles]).reshape(-1, 2)
        diag = np.array([v.diagonal for v in vehicles])
        speed = np.array([v.speed for v in vehicles], dtype=np.float64)
        # The stock loop, over the pairs within the stock bounding-circle test's distance whose
        # boxes the separating-axis test (stock are_polygons_intersecting) cannot rule out.
        dist = np.linalg.norm(pos[None] - pos[:, None], axis=-1)  # (N, N)
        near = np.triu(dist <= (diag[None] + diag[:, None]) / 2 + speed[:, None] * dt + _TOL, 1)
        if near.any():
            i, j = np.nonzero(near)
            heading = np.array([v.heading for v in vehicles], dtype=np.float64)
            size = np.array([[v.LENGTH, v.WIDTH] for v in vehicles], dtype=np.float64)
            near[i, j] = ~_separated(pos, heading, size, speed * dt, i, j)
        for a in range(n):
            for b in np.flatnonzero(near[a]):
                vehicles[a].handle_collisions(vehicles[b], dt)
            for other in self.objects:
                vehicles[a].handle_collisions(other, dt)

    def update_lanes(self, vehicles: list[Vehicle]) -> None:
        """Sets every vehicle's closest lane in one batched query (stock ``on_state_update``)."""
        if not vehicles:
            return
        positions = np.array([v.position for v in vehicles])
        headings = np.array([v.heading for v in vehicles], dtype=np.float64)
        if isinstance(self.network, FastRoadNetwork):
            indices = self.network.closest_lane_indices(positions, headings)
        else:
            indices = [self.network.get_closest_lane_index(p, h) for p, h in zip(positions, headings, strict=True)]
        for v, index in zip(vehicles, indices, strict=True):
            v.lane_index = index
            v.lane = self.network.get_lane(index)
            if self.record_history:
                v.history.appendleft(v.create_from(v))


class FastRegulatedRoad(RegulatedRoad, FastRoadMixin):
    """highway-env's ``RegulatedRoad`` with one trajectory prediction per vehicle per check.

    Also carries the signal states its :class:`NPCVehicle` s obey: ``stop_lane_ids`` (lane
    index -> stop line) and ``stop_states`` (``(M,)`` int8, 0 green 1 yellow 2 red), or ``None``.
    """

    stop_lane_ids: dict[LaneIndex, int] | None = None
    stop_states: np.ndarray | None = None

    def enforce_road_rules(self) -> None:
        # Unfreeze previous yielding vehicles (as stock).
        for v in self.vehicles:
            if getattr(v, "is_yielding", False):
                if v.yield_timer >= self.YIELD_DURATION * self.REGULATION_FREQUENCY:
                    v.target_speed = v.lane.speed_limit
                    delattr(v, "color")
                    v.is_yielding = False
                else:
                    v.yield_timer += 1
        n = len(self.vehicles)
        if n < 2:
            return
        # is_conflict_possible's defaults: horizon 3 s, step 0.25 s.
        times = np.arange(0.25, 3, 0.25)
        predictions: dict[int, tuple] = {}
        pos, heading = self._predicted_poses(times, predictions)  # (N, T, 2), (N, T)
        size = np.array([[v.LENGTH, v.WIDTH] for v in self.vehicles], dtype=np.float64)
        i, j = np.triu_indices(n, 1)
        dist = np.linalg.norm(pos[j] - pos[i], axis=-1)  # (P, T)
        near = (dist <= size[i, :1] + _TOL).any(axis=1)
        i, j, dist = i[near], j[near], dist[near]
        # is_conflict_possible's test per predicted time, vectorised: centres within v1.LENGTH
        # and rotated_rectangles_intersect of the 1.5 L x 0.9 W boxes; a pair is decided here
        # when every time's outcome is more than 1e-6 from flipping, else by the stock test.
        scale = np.array([1.5, 0.9])
        inter_true, inter_false = _rectangles_intersect(
            pos[i], heading[i], size[i, None] * scale, pos[j], heading[j], size[j, None] * scale)
        conflict = ((dist <= size[i, :1] - _TOL) & inter_true).any(axis=1)
        no_conflict = ((dist > size[i, :1] + _TOL) | inter_false).all(axis=1)
        for a, b, sure_yes, sure_no in zip(i, j, conflict, no_conflict, strict=True):
            v1, v2 = self.vehicles[a], self.vehicles[b]
            if not (sure_yes or sure_no):
                for k, v in ((a, v1), (b, v2)):
                    if k not in predictions:
                        predictions[k] = v.predict_trajectory_constant_speed(times)
                sure_yes = self.is_conflict_possible(
                    _CachedPrediction(v1, predictions[a]), _CachedPrediction(v2, predictions[b]))
            if sure_yes:
                yielding = self.respect_priorities(v1, v2)
                if (yielding is not None and isinstance(yielding, ControlledVehicle)
                        and not isinstance(yielding, MDPVehicle)):
                    yielding.color = self.YIELDING_COLOR
                    yielding.target_speed = 0
                    yielding.is_yielding = True
                    yielding.yield_timer = 0


    def _predicted_poses(self, times: np.ndarray, predictions: dict[int, tuple]) -> tuple[np.ndarray, np.ndarray]:
        """``(N, T, 2)`` positions and ``(N, T)`` headings of ``predict_trajectory_constant_speed``.

        For a stock ``ControlledVehicle`` prediction (constant speed along the route), the same
        walk along the route as ``position_heading_along_route``, vectorised over times and
        vehicles (equal to the stock positions up to rounding); any other vehicle's exact
        prediction is computed and stored in ``predictions`` (vehicle row -> prediction).
        """
        a = self.network.arrays
        n_t = len(times)
        lane_ids = np.zeros((len(self.vehicles), n_t), dtype=int)
        longs = np.zeros((len(self.vehicles), n_t))
        exact_rows = []
        for k, v in enumerate(self.vehicles):
            if type(v).predict_trajectory_constant_speed is not ControlledVehicle.predict_trajectory_constant_speed:
                predictions[k] = v.predict_trajectory_constant_speed(times)
                exact_rows.append(k)
                continue
            route = v.route or [v.lane_index]
            long = v.lane.local_coordinates(v.position)[0] + v.speed * times
            ids, ends, total = [], [], 0.0
            for index in route:  # position_heading_along_route's lane ids and lane ends
                if index[2] is None:
                    current = v.lane_index
                    n_lanes = len(self.network.graph[current[0]][current[1]])
                    index = (index[0], index[1], current[2] if current[2] < n_lanes else 0)
                ids.append(a.ids[index])
                total += a.length[ids[-1]]
                ends.append(total)
                if total >= long[-1]:
                    break
            step = np.minimum(np.searchsorted(np.array(ends), long, side="left"), len(route) - 1)
            step = np.minimum(step, len(ids) - 1)
            lane_ids[k] = np.array(ids)[step]
            longs[k] = long - np.concatenate(([0.0], ends))[step]
        ids, s = lane_ids.ravel(), longs.ravel()
        pos = a.origin[ids] + s[:, None] * a.direction[ids] + (
            a.amplitude[ids] * np.sin(a.pulsation[ids] * s + a.phase[ids]))[:, None] * a.lateral[ids]
        circ = a.circular[ids]
        c = ids[circ]
        phi = a.turn[c] * s[circ] / a.radius[c] + a.start_phase[c]
        pos[circ] = a.origin[c] + a.radius[c, None] * np.stack([np.cos(phi), np.sin(phi)], -1)
        heading = a.heading_at(ids, s)
        pos, heading = pos.reshape(len(self.vehicles), n_t, 2), heading.reshape(len(self.vehicles), n_t)
        for k in exact_rows:
            pos[k] = np.array(predictions[k][0], dtype=np.float64)
            heading[k] = np.array(predictions[k][1], dtype=np.float64)
        return pos, heading


class _DeferredLaneMixin(Vehicle):
    """Skips the per-vehicle closest-lane search while the road batches it (see ``step``)."""

    def on_state_update(self) -> None:
        if getattr(self.road, "deferring_lane_updates", False):
            return
        super().on_state_update()


class _StopLine:
    """A stopped virtual obstacle placed so that IDM halts a vehicle's front at a stop line."""

    def __init__(self, position: np.ndarray):
        self.position, self.velocity = position, np.zeros(2)


class FastIDMVehicle(_DeferredLaneMixin, IDMVehicle):
    """highway-env's IDM/MOBIL vehicle, sped up only (same trajectories), parameters pinned.

    The parameters are the stock ``IDMVehicle`` defaults, set on this class so that other
    highway-env environments that overwrite ``IDMVehicle``'s class attributes (``intersection-v1``
    does) cannot change this traffic.
    """

    ACC_MAX = 6.0
    COMFORT_ACC_MAX = 3.0
    COMFORT_ACC_MIN = -5.0
    DISTANCE_WANTED = 5.0 + ControlledVehicle.LENGTH
    TIME_WANTED = 1.5
    DELTA = 4.0

    # The two stock controllers below with np.clip (~10 µs on a scalar) replaced by min/max,
    # which return the same float; every other operation is the stock one, in the stock order.
    def steering_control(self, target_lane_index: LaneIndex) -> float:
        target_lane = self.road.network.get_lane(target_lane_index)
        lane_coords = target_lane.local_coordinates(self.position)
        lane_next_coords = lane_coords[0] + self.speed * self.TAU_PURSUIT
        lane_future_heading = target_lane.heading_at(lane_next_coords)
        lateral_speed_command = -self.KP_LATERAL * lane_coords[1]
        heading_command = np.arcsin(_clip(lateral_speed_command / utils.not_zero(self.speed), -1, 1))
        heading_ref = lane_future_heading + _clip(heading_command, -np.pi / 4, np.pi / 4)
        heading_rate_command = self.KP_HEADING * utils.wrap_to_pi(heading_ref - self.heading)
        slip_angle = np.arcsin(_clip(self.LENGTH / 2 / utils.not_zero(self.speed) * heading_rate_command, -1, 1))
        steering_angle = np.arctan(2 * np.tan(slip_angle))
        return float(_clip(steering_angle, -self.MAX_STEERING_ANGLE, self.MAX_STEERING_ANGLE))

    def acceleration(self, ego_vehicle, front_vehicle=None, rear_vehicle=None) -> float:
        if not ego_vehicle or not isinstance(ego_vehicle, Vehicle):
            return 0
        ego_target_speed = getattr(ego_vehicle, "target_speed", 0)
        if ego_vehicle.lane and ego_vehicle.lane.speed_limit is not None:
            ego_target_speed = _clip(ego_target_speed, 0, ego_vehicle.lane.speed_limit)
        acceleration = self.COMFORT_ACC_MAX * (
            1 - np.power(max(ego_vehicle.speed, 0) / abs(utils.not_zero(ego_target_speed)), self.DELTA))
        if front_vehicle:
            d = ego_vehicle.lane_distance_to(front_vehicle)
            acceleration -= self.COMFORT_ACC_MAX * np.power(
                self.desired_gap(ego_vehicle, front_vehicle) / utils.not_zero(d), 2)
        return acceleration


class NPCVehicle(FastIDMVehicle):
    """The town's NPC: :class:`FastIDMVehicle` that obeys signals and never reverses.

    On a lane that ends at a red stop line, or a yellow one it can still stop before at a
    comfortable deceleration, it brakes as IDM would behind a stopped vehicle whose jam distance
    ends 1 m before the line. Stock IDM brakes a stopping vehicle into reverse (to -3 m/s when it
    yields inside a junction), which caused most NPC crashes in the town; its speed is clamped at 0.
    """

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:
            self.speed = 0.0

    def act(self, action=None) -> None:
        super().act(action)
        states, ids = getattr(self.road, "stop_states", None), getattr(self.road, "stop_lane_ids", None)
        if self.crashed or states is None or ids is None:
            return
        k = ids.get(self.lane_index)
        if k is None or states[k] == town_lib.GREEN:
            return
        s = self.lane.local_coordinates(self.position)[0]
        to_line = self.lane.length - s - self.LENGTH / 2  # front bumper to the stop line
        if to_line < 0 or (states[k] == town_lib.YELLOW and to_line < self.speed**2 / (2 * self.COMFORT_ACC_MAX)):
            return
        obstacle = _StopLine(self.lane.position(s + to_line - 1.0 + self.DISTANCE_WANTED, 0.0))
        stop = self.acceleration(ego_vehicle=self, front_vehicle=obstacle)
        self.action["acceleration"] = float(np.clip(min(self.action["acceleration"], stop), -self.ACC_MAX, self.ACC_MAX))


class FastVehicle(_DeferredLaneMixin, Vehicle):
    """highway-env's kinematic bicycle ``Vehicle``, predicted without a deepcopy (same results)."""

    def predict_trajectory_constant_speed(self, times: np.ndarray):
        """The stock prediction (``Vehicle.step`` under constant steering) on a copy of the state."""
        if self.prediction_type == "zero_steering":
            steering = 0.0
        elif self.prediction_type == "constant_steering":
            steering = self.action["steering"]
        else:
            raise ValueError("Unknown predition type")
        position, heading, speed = self.position.copy(), self.heading, self.speed
        crashed, impact = self.crashed, self.impact
        positions, headings = [], []
        for dt in np.diff(np.concatenate(([0.0], times))):
            # Vehicle.clip_actions, then Vehicle.step, operation for operation.
            acceleration = -1.0 * speed if crashed else 0.0
            steer = float(0 if crashed else steering)
            acceleration = float(acceleration)
            if speed > self.MAX_SPEED:
                acceleration = min(acceleration, 1.0 * (self.MAX_SPEED - speed))
            elif speed < self.MIN_SPEED:
                acceleration = max(acceleration, 1.0 * (self.MIN_SPEED - speed))
            beta = np.arctan(1 / 2 * np.tan(steer))
            v = speed * np.array([np.cos(heading + beta), np.sin(heading + beta)])
            position += v * dt
            if impact is not None:
                position += impact
                crashed, impact = True, None
            heading += speed * np.sin(beta) / (self.LENGTH / 2) * dt
            speed += acceleration * dt
            positions.append(position.copy())
            headings.append(heading)
        return positions, headings


class EgoVehicle(FastVehicle):
    """The ego: :class:`FastVehicle` that never reverses (braking stops it; speed clamped at 0)."""

    def step(self, dt: float) -> None:
        super().step(dt)
        if self.speed < 0:
            self.speed = 0.0


class Traffic:
    """The NPC traffic of one town: spawning, random routes, signals, removal and respawn.

    NPCs drive random routes (a random walk over the road graph, extended as they go; a walk
    that reaches the town border ends there). After each tick, an NPC that crashed, left the
    town, strayed more than a lane width from every lane, or stood still for ``STUCK_S`` while
    not waiting at a signal is removed, and new NPCs are spawned on random road lanes (at least
    ``SPAWN_GAP`` from every vehicle and ``EGO_GAP`` from the ego) until the count is back.

    Args:
      town: the town (its network's class decides whether the fast lane index is used).
      num_vehicles: NPCs to keep on the road.
      dt: tick length [s].
      traffic_lights: whether NPCs obey the town's signals (needs ``fast``).
      fast: the subclasses of this module (``FastRegulatedRoad``, ``NPCVehicle``); ``False``
        gives the stock ``RegulatedRoad`` and ``IDMVehicle``.
      npc_cls: overrides the NPC class (e.g. ``FastIDMVehicle``, to compare with stock).
    """

    STUCK_S = 15.0  # [s]
    STUCK_SPEED = 0.5  # [m/s]
    SPAWN_GAP = 15.0  # [m]
    EGO_GAP = 30.0  # [m]
    SPAWN_TRIES = 20
    ROUTE_AHEAD = 4  # extend a route when it has fewer lanes left than this

    def __init__(self, town: town_lib.Town, num_vehicles: int, dt: float = 0.1,
                 traffic_lights: bool = True, fast: bool = True, npc_cls: type[IDMVehicle] | None = None):
        if traffic_lights and not issubclass(npc_cls or (NPCVehicle if fast else IDMVehicle), NPCVehicle):
            raise ValueError("traffic_lights needs NPCVehicle NPCs (stock IDMVehicle ignores signals)")
        self.town, self.num_vehicles, self.dt = town, num_vehicles, dt
        self.traffic_lights = traffic_lights
        self.road_cls = FastRegulatedRoad if fast else RegulatedRoad
        self.npc_cls = npc_cls or (NPCVehicle if fast else IDMVehicle)
        self.spawn_lanes = tuple(i for i in town.road_lanes if i[1] not in town.sinks)
        self.road: RegulatedRoad | None = None
        self.ego: Vehicle | None = None
        self.signals: town_lib.SignalPlan | None = None
        self.rng: np.random.Generator | None = None
        self.time = 0.0
        self.removed: collections.Counter = collections.Counter()

    # --- episode ---------------------------------------------------------------------------
    def reset(self, rng: np.random.Generator) -> RegulatedRoad:
        """A new empty road (add the ego, then call :meth:`populate`)."""
        self.rng, self.time, self.ego = rng, 0.0, None
        self.removed = collections.Counter()  # NPCs removed this episode, by reason
        # highway-env's connected-lane neighbour search: a vehicle sees the leader beyond its
        # lane's end (without it, queues spilling into a junction were rear-ended).
        self.road = self.road_cls(network=self.town.network, np_random=rng, neighbour_vehicles_connected_lanes=True)
        if self.traffic_lights:
            self.signals = town_lib.SignalPlan(
                self.town, rng.uniform(0.0, town_lib.CYCLE_S, len(self.town.signalised)))
            self.road.stop_lane_ids = self.town.stop_lane_ids
        else:
            self.signals = None
        self._update_signals()
        return self.road

    def populate(self, tries: int | None = None) -> None:
        """Spawns NPCs up to ``num_vehicles`` (as many as fit in ``tries`` attempts each)."""
        for _ in range(self.num_vehicles - self.npc_count):
            self.spawn_npc(tries)

    @property
    def npc_crashes(self) -> int:
        """NPCs removed this episode because they crashed."""
        return self.removed["crashed"]

    @property
    def npc_count(self) -> int:
        return sum(v is not self.ego for v in self.road.vehicles)

    @property
    def stop_states(self) -> np.ndarray | None:
        """``(M,)`` int8 state of every stop line now (0 green, 1 yellow, 2 red), or ``None``."""
        return None if self.road is None else getattr(self.road, "stop_states", None)

    def tick(self) -> int:
        """One simulation tick (the ego's action must already be set); returns NPCs crashed."""
        self.road.act()
        self.road.step(self.dt)
        self.time += self.dt
        self._update_signals()
        return self._maintain()

    def _update_signals(self) -> None:
        if self.signals is not None:
            self.road.stop_states = self.signals.states(self.time)

    # --- spawning ----------------------------------------------------------------------------
    def free_position(self, gap: float, ego_gap: float = 0.0, tries: int | None = None) -> tuple[LaneIndex, float] | None:
        """A random ``(lane index, longitudinal)`` on a road lane at least ``gap`` from every
        vehicle (``ego_gap`` from the ego); ``None`` after ``tries`` (``SPAWN_TRIES``) failures."""
        lanes = self.spawn_lanes
        positions = np.array([v.position for v in self.road.vehicles]).reshape(-1, 2)
        for _ in range(tries or self.SPAWN_TRIES):
            lane_index = lanes[self.rng.integers(len(lanes))]
            lane = self.town.network.get_lane(lane_index)
            s = self.rng.uniform(Vehicle.LENGTH, lane.length - 2 * Vehicle.LENGTH)
            p = lane.position(s, 0.0)
            if len(positions) and np.min(np.linalg.norm(positions - p, axis=1)) < gap:
                continue
            if self.ego is not None and np.linalg.norm(self.ego.position - p) < ego_gap:
                continue
            return lane_index, s
        return None

    def capacity(self) -> int:
        """How many NPCs the town holds under the spawn rule: the places ``SPAWN_GAP`` apart that a
        sweep along the spawn lanes (1 m steps, the spawn range of each lane) finds. Random
        spawning fills fewer (about 3/4 of them); a larger ``num_vehicles`` can never be reached."""
        places = np.zeros((0, 2))
        for lane_index in self.spawn_lanes:
            lane = self.town.network.get_lane(lane_index)
            for s in np.arange(Vehicle.LENGTH, lane.length - 2 * Vehicle.LENGTH, 1.0):
                p = lane.position(s, 0.0)
                if not len(places) or np.min(np.linalg.norm(places - p, axis=1)) >= self.SPAWN_GAP:
                    places = np.vstack([places, p])
        return len(places)

    def random_route(self, node: str, n: int) -> list[LaneIndex]:
        """A random walk of up to ``n`` lanes from graph node ``node``."""
        route = []
        for _ in range(n):
            successors = self.town.successors.get(node)
            if not successors:
                break
            lane_index = successors[self.rng.integers(len(successors))]
            route.append(lane_index)
            node = lane_index[1]
        return route

    def spawn_npc(self, tries: int | None = None) -> Vehicle | None:
        place = self.free_position(self.SPAWN_GAP, self.EGO_GAP, tries)
        if place is None:
            return None
        lane_index, s = place
        lane = self.town.network.get_lane(lane_index)
        route = [lane_index, *self.random_route(lane_index[1], 8)]
        vehicle = self.npc_cls(
            self.road, lane.position(s, 0.0), lane.heading_at(s),
            speed=self.rng.uniform(0.5, 0.8) * lane.speed_limit,
            target_lane_index=lane_index, target_speed=lane.speed_limit, route=route,
        )
        vehicle.randomize_behavior()
        vehicle.stuck_time = 0.0
        self.road.vehicles.append(vehicle)
        return vehicle

    # --- removal -------------------------------------------------------------------------------
    def _removal(self, v: Vehicle) -> str | None:
        """Why NPC ``v`` must go (``crashed``, ``exited``, ``lost``, ``stuck``), or ``None``."""
        if v.crashed:
            return "crashed"
        s, r = v.lane.local_coordinates(v.position)
        if v.lane_index[1] in self.town.sinks and s >= v.lane.length - v.LENGTH:
            return "exited"
        if abs(r) > town_lib.LANE_WIDTH:
            return "lost"
        states, k = self.stop_states, self.town.stop_lane_ids.get(v.lane_index)
        waiting = states is not None and k is not None and states[k] != town_lib.GREEN
        v.stuck_time = v.stuck_time + self.dt if v.speed < self.STUCK_SPEED and not waiting else 0.0
        return "stuck" if v.stuck_time > self.STUCK_S else None

    def _maintain(self) -> int:
        crashes = self.npc_crashes
        kept = []
        for v in self.road.vehicles:
            reason = None if v is self.ego else self._removal(v)
            if reason is not None:
                self.removed[reason] += 1
                continue
            if v is not self.ego and len(v.route) < self.ROUTE_AHEAD and v.route[-1][1] not in self.town.sinks:
                v.route.extend(self.random_route(v.route[-1][1], 8))
            kept.append(v)
        self.road.vehicles = kept
        self.populate()
        return self.npc_crashes - crashes
