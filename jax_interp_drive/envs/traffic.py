"""The town's NPC traffic, on fast highway-env road and vehicle subclasses.

Stock highway-env spends almost all of a tick in four places (the town with 100 vehicles ran at
0.8 ticks/s on one core with the stock classes); the subclasses of ``road_network.py`` (the
closest-lane index), ``roads.py`` (conflict prediction, neighbour search, collisions) and
``vehicles.py`` (trajectory prediction, IDM controllers) remove them without changing a single
trajectory. Every vectorised pre-filter keeps a case whenever its figure is within ``1e-6`` of
the stock threshold, and the stock scalar code decides it. ``tests/test_traffic.py`` checks that
trajectories are bit-identical to the stock classes.

:class:`Traffic` keeps a town's NPCs on the road. The road and vehicle classes that traffic is
built and compared with are importable from here as well (``__all__``).
"""

from __future__ import annotations

import collections

import numpy as np
from highway_env.road.regulation import RegulatedRoad
from highway_env.road.road import LaneIndex
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from jax_interp_drive.envs import town as town_lib
from jax_interp_drive.envs.road_network import FastRoadNetwork
from jax_interp_drive.envs.roads import FastRegulatedRoad
from jax_interp_drive.envs.vehicles import EgoVehicle, FastIDMVehicle, FastVehicle, NPCVehicle

__all__ = ["EgoVehicle", "FastIDMVehicle", "FastRegulatedRoad", "FastRoadNetwork", "FastVehicle",
           "NPCVehicle", "Traffic"]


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
      fast: the fast subclasses (``FastRegulatedRoad``, ``NPCVehicle``); ``False``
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
        self.ego_collider: tuple[np.ndarray, float] | None = None   # (position, heading) after a tick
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
        self.ego_collider = None   # the crashed NPC nearest the ego on the tick the ego crashed
        for v in self.road.vehicles:
            reason = None if v is self.ego else self._removal(v)
            if reason == "crashed" and self.ego is not None and self.ego.crashed and (
                    self.ego_collider is None or np.linalg.norm(v.position - self.ego.position)
                    < np.linalg.norm(self.ego_collider[0] - self.ego.position)):
                self.ego_collider = (v.position.copy(), float(v.heading))
            if reason is not None:
                self.removed[reason] += 1
                continue
            if v is not self.ego and len(v.route) < self.ROUTE_AHEAD and v.route[-1][1] not in self.town.sinks:
                v.route.extend(self.random_route(v.route[-1][1], 8))
            kept.append(v)
        self.road.vehicles = kept
        self.populate()
        return self.npc_crashes - crashes
