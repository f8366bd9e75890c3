"""The town: a grid of junctions with a roundabout, built from highway-env's own lane classes.

World coordinates are highway-env's: metres, ``x`` to the right and ``y`` *down* the screen
(headings ``atan2(dy, dx)``), so traffic keeps to the right as drawn on screen. Junction ``(i, j)``
is centred at ``((i - (g - 1) / 2) * spacing, (j - (g - 1) / 2) * spacing)``. Each junction has
four arms ``m``: 0 south (+y), 1 west (-x), 2 north (-y), 3 east (+x); arm ``m`` points along
``R_m @ [0, 1]`` with ``R_m`` the rotation by ``90° * m``, exactly as in highway-env's
``IntersectionEnv``. Every road is two-way with one 4 m lane per direction.

Graph nodes (all strings): ``J{i}_{j}:in{m}`` where the lane arriving on arm ``m`` ends (the stop
line at a signalised junction), ``J{i}_{j}:out{m}`` where the lane leaving on arm ``m`` starts,
``J{i}_{j}:re{m}`` / ``J{i}_{j}:rx{m}`` the ring entry / exit of a roundabout, and
``J{i}_{j}:src{m}`` / ``J{i}_{j}:snk{m}`` the open ends of the border arms (vehicles enter at a
``src`` and leave the town at a ``snk``).

Priorities follow highway-env's ``RegulatedRoad``: at an intersection the horizontal road has the
right of way (3 straight and right, 2 left) over the vertical one (1 straight and right, 0 left);
at a roundabout the ring (2) has the right of way over the entries (0). Lanes are
``StraightLane`` and ``CircularLane``; every curve is tangent to what it joins.

Signals (:class:`SignalPlan`): at every intersection (not the roundabout) a fixed cycle gives the
horizontal arms green, then yellow, then all red, then the same for the vertical arms.

The network is built once per process for each shape (:func:`build_town` is cached on the
arguments that shape it) and shared by every environment: lanes are never mutated.
"""

from __future__ import annotations

import dataclasses
import functools
import heapq

import numpy as np
from highway_env.road.lane import AbstractLane, CircularLane, LineType, StraightLane
from highway_env.road.road import LaneIndex, RoadNetwork

LANE_WIDTH = AbstractLane.DEFAULT_WIDTH  # [m]
# The ego's kinematic bicycle turns on a radius of at least (L / 2) / sin(arctan(tan(0.3) / 2))
# = 16.4 m at its 0.3 rad steering limit, so no lane of the town is tighter than 20 m: the
# intersection is highway-env's IntersectionEnv geometry with a 20 m right-turn radius.
RIGHT_TURN_RADIUS = 20.0  # [m]
LEFT_TURN_RADIUS = RIGHT_TURN_RADIUS + LANE_WIDTH  # [m]
INTERSECTION_HALF = RIGHT_TURN_RADIUS + LANE_WIDTH / 2  # [m] centre to stop line
RING_RADIUS = 22.0  # [m] centre line of the one-lane ring
ENTRY_RADIUS = 20.0  # [m] arcs joining an arm to the ring
# Arm end where the entry arc starts, and the half angle between an arm's ring entry and exit.
ROUNDABOUT_HALF = float(np.sqrt((RING_RADIUS + ENTRY_RADIUS) ** 2 - (LANE_WIDTH / 2 + ENTRY_RADIUS) ** 2))
RING_ALPHA = float(np.arctan2(LANE_WIDTH / 2 + ENTRY_RADIUS, ROUNDABOUT_HALF))  # [rad]
BORDER_LENGTH = 50.0  # [m] length of the open arms at the town border
ROAD_SPEED = 10.0  # [m/s] speed limit on roads
JUNCTION_SPEED = 8.0  # [m/s] speed limit inside junctions and on the ring

# Signal cycle [s]: green, yellow, all-red for the horizontal arms, then for the vertical arms.
GREEN_S, YELLOW_S, ALL_RED_S = 12.0, 3.0, 4.0
CYCLE_S = 2 * (GREEN_S + YELLOW_S + ALL_RED_S)
GREEN, YELLOW, RED = 0, 1, 2

_N, _C, _S = LineType.NONE, LineType.CONTINUOUS, LineType.STRIPED


def _rotation(m: int) -> np.ndarray:
    angle = np.radians(90 * m)
    return np.array([[np.cos(angle), -np.sin(angle)], [np.sin(angle), np.cos(angle)]])


def _neighbour(i: int, j: int, m: int) -> tuple[int, int]:
    """The junction reached by leaving ``(i, j)`` on arm ``m``."""
    di, dj = [(0, 1), (-1, 0), (0, -1), (1, 0)][m]
    return i + di, j + dj


def junction_name(i: int, j: int) -> str:
    return f"J{i}_{j}"


@dataclasses.dataclass(frozen=True)
class Junction:
    """One junction of the grid."""

    name: str
    ij: tuple[int, int]
    center: np.ndarray  # (2,) world position [m]
    roundabout: bool

    @property
    def half_size(self) -> float:
        """Distance from the centre to the end of each arriving lane [m]."""
        return ROUNDABOUT_HALF if self.roundabout else INTERSECTION_HALF


@dataclasses.dataclass(frozen=True)
class Town:
    """The static town: its road network and what the simulation needs to know about it.

    Attributes:
      network: the highway-env ``RoadNetwork`` (every lane of the town).
      junctions: all junctions, row-major over ``(i, j)``.
      road_lanes: indices of the lanes between junctions and of the border arms (where vehicles
        may be spawned; junction interiors and the ring are not spawn places).
      sinks: graph nodes where the town ends (a vehicle reaching one has left the town).
      stop_lanes: indices of the lanes arriving at signalised junctions, one per stop line.
      stop_lines: ``(M, 2, 2)`` world segments across the end of each of ``stop_lanes``.
      stop_groups: ``(M,)`` 0 for a horizontal arm, 1 for a vertical one (which signal group).
      stop_junctions: ``(M,)`` index into ``signalised`` of each stop line's junction.
      signalised: names of the junctions that have signals.
    """

    network: RoadNetwork
    junctions: tuple[Junction, ...]
    road_lanes: tuple[LaneIndex, ...]
    sinks: frozenset[str]
    stop_lanes: tuple[LaneIndex, ...]
    stop_lines: np.ndarray
    stop_groups: np.ndarray
    stop_junctions: np.ndarray
    signalised: tuple[str, ...]

    @functools.cached_property
    def stop_lane_ids(self) -> dict[LaneIndex, int]:
        """Lane index -> row of ``stop_lines``."""
        return {lane_index: k for k, lane_index in enumerate(self.stop_lanes)}

    @functools.cached_property
    def stop_directions(self) -> np.ndarray:
        """``(M, 2)`` unit travel direction of each stop line's lane."""
        return np.array([self.network.get_lane(i).direction for i in self.stop_lanes]).reshape(-1, 2)

    @functools.cached_property
    def successors(self) -> dict[str, tuple[LaneIndex, ...]]:
        """Graph node -> lanes starting there."""
        return {
            node: tuple((node, to, k) for to, lanes in tos.items() for k in range(len(lanes)))
            for node, tos in self.network.graph.items()
        }

    def extent(self) -> tuple[np.ndarray, np.ndarray]:
        """World bounding box ``(lower, upper)`` of every lane [m]."""
        points = np.concatenate([lane_points(lane) for lane in self.network.lanes_list()])
        return points.min(axis=0), points.max(axis=0)

    def routes_from(self, start: str) -> dict[str, tuple[float, list[LaneIndex]]]:
        """Shortest paths (by length) from node ``start``: node -> (length [m], lanes)."""
        best: dict[str, tuple[float, list[LaneIndex]]] = {start: (0.0, [])}
        queue: list[tuple[float, str]] = [(0.0, start)]
        while queue:
            dist, node = heapq.heappop(queue)
            if dist > best[node][0]:
                continue
            for lane_index in self.successors.get(node, ()):
                d = dist + self.network.get_lane(lane_index).length
                if d < best.get(lane_index[1], (np.inf,))[0]:
                    best[lane_index[1]] = (d, [*best[node][1], lane_index])
                    heapq.heappush(queue, (d, lane_index[1]))
        return best

    @functools.cached_property
    def polylines(self) -> dict[LaneIndex, np.ndarray]:
        """Lane index -> ``(K, 2)`` centre-line points about 1 m apart (see :func:`lane_points`)."""
        return {index: lane_points(lane) for index, lane in self.network.lanes_dict().items()}


def lane_points(lane: AbstractLane, step: float = 1.0) -> np.ndarray:
    """``(K, 2)`` points along a lane's centre line, at most ``step`` apart, both ends included."""
    n = max(int(np.ceil(lane.length / step)), 1)
    return np.array([lane.position(s, 0.0) for s in np.linspace(0.0, lane.length, n + 1)])


class SignalPlan:
    """Phase state of every stop line: a fixed cycle with a per-junction offset.

    Args:
      town: the town whose stop lines it controls.
      offsets: ``(len(town.signalised),)`` phase offsets [s] of the junctions' cycles.
    """

    def __init__(self, town: Town, offsets: np.ndarray):
        self.town = town
        self.offsets = np.asarray(offsets, dtype=np.float64)

    def states(self, time: float) -> np.ndarray:
        """``(M,)`` int8 state of every stop line at ``time`` [s]: 0 green, 1 yellow, 2 red."""
        phase = np.mod(time + self.offsets[self.town.stop_junctions], CYCLE_S)
        # The vertical group runs half a cycle behind the horizontal one.
        phase = np.mod(phase - self.town.stop_groups * (CYCLE_S / 2), CYCLE_S)
        states = np.full(phase.shape, RED, dtype=np.int8)
        states[phase < GREEN_S + YELLOW_S] = YELLOW
        states[phase < GREEN_S] = GREEN
        return states


def _add_intersection(net: RoadNetwork, junction: Junction) -> None:
    """The 12 turning lanes of an intersection (highway-env ``IntersectionEnv`` geometry)."""
    c, name, half = junction.center, junction.name, INTERSECTION_HALF
    for m in range(4):
        rot, angle = _rotation(m), np.radians(90 * m)
        priority = 3 if m % 2 else 1
        start = f"{name}:in{m}"
        net.add_lane(
            start,
            f"{name}:out{(m - 1) % 4}",
            CircularLane(
                c + rot @ np.array([half, half]),
                RIGHT_TURN_RADIUS,
                angle + np.radians(180),
                angle + np.radians(270),
                line_types=[_N, _N],
                priority=priority,
                speed_limit=JUNCTION_SPEED,
            ),
        )
        net.add_lane(
            start,
            f"{name}:out{(m + 1) % 4}",
            CircularLane(
                c + rot @ np.array([-LEFT_TURN_RADIUS + LANE_WIDTH / 2, LEFT_TURN_RADIUS - LANE_WIDTH / 2]),
                LEFT_TURN_RADIUS,
                angle,
                angle - np.radians(90),
                clockwise=False,
                line_types=[_N, _N],
                priority=priority - 1,
                speed_limit=JUNCTION_SPEED,
            ),
        )
        net.add_lane(
            start,
            f"{name}:out{(m + 2) % 4}",
            StraightLane(
                c + rot @ np.array([LANE_WIDTH / 2, half]),
                c + rot @ np.array([LANE_WIDTH / 2, -half]),
                line_types=[_N, _N],
                priority=priority,
                speed_limit=JUNCTION_SPEED,
            ),
        )


def _arc(center: np.ndarray, radius: float, start: np.ndarray, end: np.ndarray, **kwargs) -> CircularLane:
    """The shorter circular arc around ``center`` from point ``start`` to point ``end``."""
    phase0 = np.arctan2(*(start - center)[::-1])
    phase1 = phase0 + (np.arctan2(*(end - center)[::-1]) - phase0 + np.pi) % (2 * np.pi) - np.pi
    return CircularLane(center, radius, phase0, phase1, clockwise=bool(phase1 > phase0), **kwargs)


def _add_roundabout(net: RoadNetwork, junction: Junction) -> None:
    """A one-lane ring (counter-clockwise on screen) joined tangentially to each arm.

    Each arm joins the ring by a right-hand arc of radius ``ENTRY_RADIUS`` tangent to both the
    arm's lane and the ring (and leaves it by the mirror image), so every lane of the roundabout
    has a radius the ego can follow at its steering limit.
    """
    c, name = junction.center, junction.name
    for m in range(4):
        rot = _rotation(m)
        u, e = rot @ np.array([0.0, 1.0]), rot @ np.array([1.0, 0.0])  # along the arm, its right
        phi = np.radians(90 + 90 * m)  # direction of arm m
        phi_next = phi - np.radians(90)  # the next arm along the ring (phases decrease)
        nxt = (m - 1) % 4
        net.add_lane(f"{name}:re{m}", f"{name}:rx{nxt}", CircularLane(
            c, RING_RADIUS, phi - RING_ALPHA, phi_next + RING_ALPHA, clockwise=False,
            line_types=[_C, _S], priority=2, speed_limit=JUNCTION_SPEED,
        ))
        net.add_lane(f"{name}:rx{nxt}", f"{name}:re{nxt}", CircularLane(
            c, RING_RADIUS, phi_next + RING_ALPHA, phi_next - RING_ALPHA, clockwise=False,
            line_types=[_C, _S], priority=2, speed_limit=JUNCTION_SPEED,
        ))
        for side, (start, end) in ((1, ("in", "re")), (-1, ("rx", "out"))):
            arc_center = c + side * (LANE_WIDTH / 2 + ENTRY_RADIUS) * e + ROUNDABOUT_HALF * u
            on_arm = arc_center - side * ENTRY_RADIUS * e
            on_ring = c + RING_RADIUS * (arc_center - c) / np.linalg.norm(arc_center - c)
            points = (on_arm, on_ring) if side == 1 else (on_ring, on_arm)
            net.add_lane(f"{name}:{start}{m}", f"{name}:{end}{m}", _arc(
                arc_center, ENTRY_RADIUS, *points,
                line_types=[_N, _C], priority=0 if side == 1 else 2, speed_limit=JUNCTION_SPEED,
            ))


@functools.lru_cache(maxsize=8)
def build_town(
    grid: int = 3,
    spacing: float = 150.0,
    roundabout: bool = True,
    network_cls: type[RoadNetwork] = RoadNetwork,
) -> Town:
    """Builds (once per process and shape) the town of ``grid x grid`` junctions.

    Args:
      grid: junctions per side (at least 2).
      spacing: distance between neighbouring junction centres [m].
      roundabout: whether the middle junction (``(grid // 2, grid // 2)``) is a roundabout.
      network_cls: the ``RoadNetwork`` class to instantiate (a faster subclass, or the stock one).
    """
    if grid < 2:
        raise ValueError(f"town grid must be at least 2 junctions per side, got {grid}")
    min_spacing = 2 * ROUNDABOUT_HALF + 20.0  # [m] leaves a 20 m road between junctions
    if spacing < min_spacing:
        raise ValueError(f"junction spacing must be at least {min_spacing:.0f} m, got {spacing}")
    offset = (grid - 1) / 2
    junctions = {
        (i, j): Junction(
            junction_name(i, j),
            (i, j),
            np.array([(i - offset) * spacing, (j - offset) * spacing]),
            roundabout and (i, j) == (grid // 2, grid // 2),
        )
        for j in range(grid)
        for i in range(grid)
    }
    net = network_cls()
    road_lanes, sinks = [], set()
    stop_lanes, stop_lines, stop_groups, stop_junctions, signalised = [], [], [], [], []
    for (i, j), junction in junctions.items():
        if junction.roundabout:
            _add_roundabout(net, junction)
        else:
            _add_intersection(net, junction)
            signalised.append(junction.name)
        c, name = junction.center, junction.name
        for m in range(4):
            rot = _rotation(m)
            neighbour = junctions.get(_neighbour(i, j, m))
            # The lane arriving on arm m: from the neighbour, or from the open end of a border arm.
            arrive_end = c + rot @ np.array([LANE_WIDTH / 2, junction.half_size])
            if neighbour is None:
                far = BORDER_LENGTH + junction.half_size
                src, snk = f"{name}:src{m}", f"{name}:snk{m}"
                arrive = (src, f"{name}:in{m}", 0)
                net.add_lane(src, arrive[1], StraightLane(
                    c + rot @ np.array([LANE_WIDTH / 2, far]), arrive_end,
                    line_types=[_S, _C], priority=0 if junction.roundabout else 3 if m % 2 else 1,
                    speed_limit=ROAD_SPEED,
                ))
                leave = (f"{name}:out{m}", snk, 0)
                net.add_lane(*leave[:2], StraightLane(
                    c + rot @ np.array([-LANE_WIDTH / 2, junction.half_size]),
                    c + rot @ np.array([-LANE_WIDTH / 2, far]),
                    line_types=[_S, _C], priority=3 if m % 2 else 1, speed_limit=ROAD_SPEED,
                ))
                road_lanes += [arrive, leave]
                sinks.add(snk)
            else:
                arrive = (f"{neighbour.name}:out{(m + 2) % 4}", f"{name}:in{m}", 0)
                net.add_lane(*arrive[:2], StraightLane(
                    neighbour.center + rot @ np.array([LANE_WIDTH / 2, -neighbour.half_size]),
                    arrive_end,
                    line_types=[_S, _C], priority=0 if junction.roundabout else 3 if m % 2 else 1,
                    speed_limit=ROAD_SPEED,
                ))
                road_lanes.append(arrive)
            if not junction.roundabout:
                lane = net.get_lane(arrive)
                stop_lanes.append(arrive)
                stop_lines.append([lane.position(lane.length, -LANE_WIDTH / 2),
                                   lane.position(lane.length, LANE_WIDTH / 2)])
                stop_groups.append(0 if m % 2 else 1)
                stop_junctions.append(len(signalised) - 1)
    return Town(
        network=net,
        junctions=tuple(junctions.values()),
        road_lanes=tuple(road_lanes),
        sinks=frozenset(sinks),
        stop_lanes=tuple(stop_lanes),
        stop_lines=np.array(stop_lines, dtype=np.float64).reshape(-1, 2, 2),
        stop_groups=np.array(stop_groups, dtype=np.int64),
        stop_junctions=np.array(stop_junctions, dtype=np.int64),
        signalised=tuple(signalised),
    )
