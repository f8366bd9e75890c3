"""A highway-env ``RoadNetwork`` whose lane queries use a grid index (the stock answers).

:class:`FastRoadNetwork` answers ``get_closest_lane_index`` from a grid index: each 10 m cell
lists only the lanes that can be the closest one for a point in it (a provable bound, in the
class docstring), the distances to those are computed vectorised, and the stock per-lane
computation runs only to break near-ties, so the answer is always the stock one. The cells also
list the lanes a point may be on, for the neighbour search of ``roads.py``.
"""

from __future__ import annotations

import threading

import numpy as np
from highway_env.road.lane import AbstractLane
from highway_env.road.road import LaneIndex, RoadNetwork

from jax_interp_drive.envs.geometry import TOL, LaneArrays

_CELL = 10.0  # [m] side of a lane-index cell
_BUILD_LOCK = threading.Lock()  # serialises the first build of a shared network's lane arrays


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
        self._arrays: LaneArrays | None = None
        self._search_lanes: dict = {}

    def add_lane(self, _from: str, _to: str, lane) -> None:
        super().add_lane(_from, _to, lane)
        self._arrays = None
        self._search_lanes = {}

    @property
    def arrays(self) -> LaneArrays:
        """The lane arrays, built on first use; the grid is complete before they are published.

        Environments in threads of one process share the cached town, so the first use is
        serialised (a module-level lock: the network must stay picklable).
        """
        if self._arrays is None:
            with _BUILD_LOCK:
                if self._arrays is None:
                    arrays = LaneArrays(self)
                    self._build_grid(arrays)
                    self._arrays = arrays
        return self._arrays

    def _build_grid(self, a: LaneArrays) -> None:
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
        keep = lower <= upper[:, None] + TOL
        width = keep.sum(axis=1).max()
        # Padded candidate table, candidates in lane order (stock tie order), -1 past the end.
        order = np.argsort(~keep, axis=1, kind="stable")[:, :width]
        self._cells = np.where(np.take_along_axis(keep, order, 1), order, -1)
        # Lanes a point of the cell may be "on" (stock on_lane, margin 1 m): |r| <= w / 2 + 1 and
        # -5 m <= s < length + 5 m put it within w / 2 + 1 + 5 m of the lane's curve.
        reach = (a.width / 2 + 1 + AbstractLane.VEHICLE_LENGTH) * a.lipschitz
        near = lower <= reach[None] + TOL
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
        inside = (np.abs(r) < half - TOL) & (s > lo + TOL) & (s < hi - TOL)
        maybe = ambiguous | ((np.abs(r) <= half + TOL) & (s >= lo - TOL) & (s < hi + TOL))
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
        near = dist <= best[:, None] + TOL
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
