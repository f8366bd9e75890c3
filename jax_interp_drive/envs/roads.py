"""Fast highway-env roads: the stock dynamics with their hot loops vectorised.

- :class:`FastRegulatedRoad` predicts every vehicle's route-following trajectory once per
  regulation step, vectorised (stock: twice per pair of vehicles), and decides highway-env's
  conflict test (centres within a length, then ``rotated_rectangles_intersect``) for all pairs
  and times at once; the stock test, on the stock predictions, runs only for a pair whose outcome
  is within ``1e-6`` of flipping.
- Its ``neighbour_vehicles`` uses a table, built once per ``act`` phase, of which vehicles may be
  on which lane (vectorised on-lane test over the lane-index cells), so a query visits only those
  vehicles; its collision step runs the stock collision test only on pairs that the vectorised
  bounding-circle and separating-axis tests cannot rule out.
- Lane assignment is deferred to one batched query after all vehicles have moved (nothing reads
  it in between).
"""

from __future__ import annotations

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex, Road
from highway_env.vehicle.controller import ControlledVehicle, MDPVehicle
from highway_env.vehicle.kinematics import Vehicle
from highway_env.vehicle.objects import Landmark

from jax_interp_drive.envs.geometry import TOL, boxes_separated, rectangles_intersect
from jax_interp_drive.envs.road_network import FastRoadNetwork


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
            return a_i <= a_j if abs(a_i - a_j) > TOL else value(i) <= value(j)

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
        near = np.triu(dist <= (diag[None] + diag[:, None]) / 2 + speed[:, None] * dt + TOL, 1)
        if near.any():
            i, j = np.nonzero(near)
            heading = np.array([v.heading for v in vehicles], dtype=np.float64)
            size = np.array([[v.LENGTH, v.WIDTH] for v in vehicles], dtype=np.float64)
            near[i, j] = ~boxes_separated(pos, heading, size, speed * dt, i, j)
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
        near = (dist <= size[i, :1] + TOL).any(axis=1)
        i, j, dist = i[near], j[near], dist[near]
        # is_conflict_possible's test per predicted time, vectorised: centres within v1.LENGTH
        # and rotated_rectangles_intersect of the 1.5 L x 0.9 W boxes; a pair is decided here
        # when every time's outcome is more than 1e-6 from flipping, else by the stock test.
        scale = np.array([1.5, 0.9])
        inter_true, inter_false = rectangles_intersect(
            pos[i], heading[i], size[i, None] * scale, pos[j], heading[j], size[j, None] * scale)
        conflict = ((dist <= size[i, :1] - TOL) & inter_true).any(axis=1)
        no_conflict = ((dist > size[i, :1] + TOL) | inter_false).all(axis=1)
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
