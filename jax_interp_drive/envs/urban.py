"""The gymnasium environment: an ego car driving a planned route through the town's traffic.

One ``step`` is one simulator tick of ``dt`` = 0.1 s (the action is held for that tick). The ego
is highway-env's kinematic bicycle model; its action ``a`` in ``[-1, 1]²`` means acceleration
``max_acc * a[0]`` [m/s²] and steering ``max_steer * a[1]`` [rad]. The observation is the sensor
rig's ``{"camera", "lidar", "birdeye"}`` uint8 images; their size, view and ego offset are set in
``config.sensors`` only (``image_size``, ``view_m``, ``ego_offset_m``).

Reward: ``r = Σ env.reward[term] · term + env.reward.constant``, summed over ``REWARD_TERMS`` in
that order; the default weights are the paper's (gym-carla's terms),
``r = 200·r_collision + v_lon + 10·r_fast + r_out − 5·steer² + 0.2·r_lat − 0.1``, with
``r_collision = −1`` on a collision, ``v_lon`` the speed along the route's heading,
``r_fast = −1`` above ``desired_speed``, ``r_out = −1`` beyond ``out_lane_threshold`` from the
route, ``r_steer = −steer²`` (``steer`` in rad) and ``r_lat = −|steer|·v_lon²``. One more term,
``r_red = −1`` on crossing a red stop line into a junction, has weight 0 (the paper's reward does
not see the signals; a lever for the collisions at junctions). So has ``r_headway``, the shortfall
of the bumper gap ``g`` to the nearest vehicle in the ego's path below the headway distance
``d = headway_gap_m + headway_s · speed``: ``r_headway = −max(0, 1 − g / d)`` (−1 at contact, 0 at
``g >= d``; a lever for the rear ends, which the collision's penalty signals only on impact).
"""

from __future__ import annotations

import functools
import hashlib

import gymnasium as gym
import ml_collections
import numpy as np
from gymnasium import spaces
from highway_env.road.road import LaneIndex, RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from jax_interp_drive.config import merge_config
from jax_interp_drive.envs import route_types, sensors
from jax_interp_drive.envs import town as town_lib
from jax_interp_drive.envs import traffic as traffic_lib
from jax_interp_drive.envs.road_network import FastRoadNetwork
from jax_interp_drive.envs.vehicles import EgoVehicle

ROUTE_END_M = 2.0  # [m] the route is completed this close to its end
# What the ego collided with, from the other vehicle's heading relative to the ego's and where it
# was: "rear_end" (same direction, ahead: the ego ran into it), "from_behind" (same direction,
# behind), "crossing" (45°–135° apart), "head_on" (more than 135°), "other" (no vehicle found).
COLLISION_KINDS = ("rear_end", "from_behind", "crossing", "head_on", "other")
ROUTE_AHEAD_M = 48.0  # [m] route polyline handed to the sensors
# The reward's terms (info keys, each with a weight in env.reward), in the order they are summed.
REWARD_TERMS = ("r_collision", "v_lon", "r_fast", "r_out", "r_steer", "r_lat", "r_red", "r_headway")
HEADWAY_LATERAL_M = 2.0  # [m] a vehicle is in the ego's path within this offset across its heading

# The privileged "state" observation (``observe_state=True``), float32, ego frame (x forward,
# y left), each group scaled to roughly [-1, 1]:
STATE_ROUTE_POINTS = 6  # route points ahead, 5 m apart
STATE_ROUTE_SPACING_M = 5.0
STATE_VEHICLES = 6  # nearest other vehicles within STATE_VEHICLE_RANGE_M
STATE_VEHICLE_RANGE_M = 40.0
STATE_SIGNAL_RANGE_M = 50.0
STATE_FIELDS = (
    ("speed", 1),            # ego speed / desired_speed
    ("lateral_offset", 1),   # signed offset from the route / out_lane_threshold (+ = right)
    ("heading_error", 1),    # ego heading − route heading [rad], wrapped to (−π, π]
    ("route_points", 2 * STATE_ROUTE_POINTS),    # (x, y) / 20 m of the points 5, 10, … m ahead
    ("vehicles", 5 * STATE_VEHICLES),            # per vehicle, nearest first: x, y / 20 m,
                                                 # relative vx, vy / 10 m/s, 1 (0: no vehicle)
    ("signal", 2),           # next stop line on the route: distance / 50 m (1 if none within
                             # 50 m), its state 0 green, 0.5 yellow, 1 red (0 if none)
)
STATE_DIM = sum(size for _, size in STATE_FIELDS)

# Optional measurement observations (``measurements``), each float32 (1,): what a car's own
# instruments read, not privileged knowledge of the scene.
MEASUREMENTS = {
    "speed": "ego speed / desired_speed (the speedometer)",
}


def default_config() -> ml_collections.ConfigDict:
    """The paper's (gym-carla's) settings in the highway-env town."""
    return ml_collections.ConfigDict(dict(
        num_vehicles=100,  # NPCs kept on the road
        grid=3,  # junctions per side
        junction_spacing_m=150.0,
        roundabout=True,  # the middle junction is a roundabout
        traffic_lights=True,  # signal phases at the other junctions (NPCs stop at red)
        dt=0.1,  # [s] one tick; policy and simulation both run at 1 / dt
        max_ticks=500,  # truncation
        desired_speed=8.0,  # [m/s] r_fast = -1 above it
        out_lane_threshold=2.0,  # [m] r_out = -1 beyond this lateral offset from the route
        terminate_out_of_lane=True,
        min_route_m=150.0,  # route length from the start
        max_route_m=300.0,  # (a destination is drawn among those in [min, max] when any is)
        spawn_clearance_m=8.0,  # no vehicle this close to the ego's start
        max_acc=3.0,  # [m/s²] at |a[0]| = 1
        max_steer=0.3,  # [rad] at |a[1]| = 1
        headway_s=1.0,  # [s] r_headway's time gap (its distance d = headway_gap_m + headway_s·speed)
        headway_gap_m=2.0,  # [m] r_headway's bumper gap when standing
        images=True,  # False: observations are black (simulation-only benchmarks)
        observe_state=False,  # True: also a privileged "state" vector (STATE_FIELDS), for oracles
        measurements=(),  # names from MEASUREMENTS, each an extra float32 (1,) observation
        fast=True,  # False: stock highway-env road and vehicle classes (no signals; benchmarks)
        sensors=sensors.default_config(),
        reward=ml_collections.ConfigDict(dict(  # the paper's weights, one per REWARD_TERMS entry
            r_collision=200.0,  # × (−1 on a collision)
            v_lon=1.0,  # × the speed along the route's heading [m/s]
            r_fast=10.0,  # × (−1 above desired_speed)
            r_out=1.0,  # × (−1 beyond out_lane_threshold from the route)
            r_steer=5.0,  # × (−steer²) [rad²]
            r_lat=0.2,  # × (−|steer|·v_lon²), the lateral acceleration's penalty
            r_red=0.0,  # × (−1 on crossing a red stop line into a junction); not in the paper
            r_headway=0.0,  # × (−(1 − gap / headway distance) when closer); not in the paper
            constant=-0.1,  # added every tick (standing still costs)
        )),
    ))


def validate_config(config=None) -> ml_collections.ConfigDict:
    """The merged ``env`` config; raises ValueError naming a bad field (before an env is built)."""
    config = merge_config(default_config(), config, name="env")
    _validate(config)
    most = max_vehicles(config.grid, float(config.junction_spacing_m), config.roundabout, config.fast)
    if config.num_vehicles > most:
        raise ValueError(f"env.num_vehicles={config.num_vehicles} is more than the town holds: at most "
                         f"{most} NPCs fit {traffic_lib.Traffic.SPAWN_GAP:g} m apart on its spawn "
                         f"lanes (env.grid={config.grid}, env.junction_spacing_m={config.junction_spacing_m:g})")
    return config


@functools.lru_cache(maxsize=8)
def max_vehicles(grid: int, spacing: float, roundabout: bool, fast: bool = True) -> int:
    """:meth:`Traffic.capacity` of the town these settings build."""
    town = town_lib.build_town(grid, spacing, roundabout,
                               FastRoadNetwork if fast else RoadNetwork)
    return traffic_lib.Traffic(town, 0, traffic_lights=False, fast=fast).capacity()


def _validate(config: ml_collections.ConfigDict) -> None:
    for key in ("junction_spacing_m", "dt", "max_ticks", "desired_speed", "out_lane_threshold",
                "max_acc", "max_steer", "max_route_m", "headway_gap_m"):
        if not config[key] > 0:
            raise ValueError(f"env.{key} must be positive, got {config[key]}")
    if config.num_vehicles < 0:
        raise ValueError(f"env.num_vehicles must be >= 0, got {config.num_vehicles}")
    if config.dt > 0.5:
        raise ValueError(f"env.dt must be at most 0.5 s (road rules run at 2 Hz), got {config.dt}")
    if not 0 <= config.min_route_m <= config.max_route_m:
        raise ValueError(f"env.min_route_m must lie in [0, max_route_m], got {config.min_route_m}")
    if config.headway_s < 0:
        raise ValueError(f"env.headway_s must be >= 0, got {config.headway_s}")
    if config.spawn_clearance_m < 0:
        raise ValueError(f"env.spawn_clearance_m must be >= 0, got {config.spawn_clearance_m}")
    for key, weight in config.reward.items():
        if not np.isfinite(weight):
            raise ValueError(f"env.reward.{key} must be finite, got {weight}")
    unknown = [name for name in config.measurements if name not in MEASUREMENTS]
    if unknown:
        raise ValueError(f"env.measurements has unknown names {unknown}; known: {sorted(MEASUREMENTS)}")


class Route:
    """The ego's planned route: lane indices and their centre line as one polyline."""

    def __init__(self, lanes: list[LaneIndex], town: town_lib.Town):
        self.lanes = lanes
        points = [town.polylines[lanes[0]]] + [town.polylines[i][1:] for i in lanes[1:]]
        self.points = np.concatenate(points)  # (K, 2)
        seg = np.diff(self.points, axis=0)  # (K - 1, 2)
        self.seg_len = np.linalg.norm(seg, axis=1)
        self.seg_dir = seg / self.seg_len[:, None]
        self.cum = np.concatenate(([0.0], np.cumsum(self.seg_len)))  # (K,) arc length
        self.length = float(self.cum[-1])
        ends = np.cumsum([len(town.polylines[lanes[0]])] + [len(town.polylines[i]) - 1 for i in lanes[1:]])
        self.lane_end_arc = self.cum[ends - 1]  # (len(lanes),) arc length where each lane ends

    def project(self, position: np.ndarray, hint: int, back: int = 10, ahead: int = 60):
        """Closest point of the route near segment ``hint``.

        Returns ``(segment, arc length [m], signed lateral offset [m] (+ = driver's right),
        route heading there [rad])``.
        """
        lo, hi = max(hint - back, 0), min(hint + ahead, len(self.seg_len))
        a, d, n = self.points[lo:hi], self.seg_dir[lo:hi], self.seg_len[lo:hi]
        t = np.clip(np.einsum("ij,ij->i", position - a, d), 0.0, n)
        dist = np.linalg.norm(a + t[:, None] * d - position, axis=1)
        k = int(np.argmin(dist))
        rel = position - a[k]
        lateral = d[k, 0] * rel[1] - d[k, 1] * rel[0]
        return lo + k, float(self.cum[lo + k] + t[k]), float(lateral), float(np.arctan2(d[k, 1], d[k, 0]))

    def ahead(self, segment: int, arc: float, length: float) -> np.ndarray:
        """``(K, 2)`` polyline from arc length ``arc`` to ``arc + length``."""
        start = self.points[segment] + (arc - self.cum[segment]) * self.seg_dir[segment]
        end = np.searchsorted(self.cum, arc + length, side="right")
        return np.vstack([start[None], self.points[segment + 1: end + 1]])


def collision_kind(ego_xy: np.ndarray, ego_heading: float, other_xy: np.ndarray, other_heading: float) -> str:
    """The ``COLLISION_KINDS`` entry of a collision between the ego and another vehicle (positions
    [m], headings [rad])."""
    apart = abs((other_heading - ego_heading + np.pi) % (2 * np.pi) - np.pi)   # [0, π]
    if apart > 3 * np.pi / 4:
        return "head_on"
    if apart >= np.pi / 4:
        return "crossing"
    ahead = float(np.dot(np.asarray(other_xy) - ego_xy, (np.cos(ego_heading), np.sin(ego_heading))))
    return "rear_end" if ahead >= 0 else "from_behind"


class UrbanEnv(gym.Env):
    """Urban driving in a highway-env town with camera, lidar and bird-eye sensors.

    Args:
      config: overrides of :func:`default_config` (a ``ConfigDict`` or a mapping); an unknown
        key raises ``ValueError`` naming it.
      render_mode: ``None`` or ``"rgb_array"`` (the three images side by side, ×4, labelled).
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}
    _ticks = 0
    _ended = False        # the episode terminated or truncated: step() needs a reset()

    def __init__(self, config=None, render_mode: str | None = None):
        self.config = validate_config(config)
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.render_mode = render_mode
        c = self.config
        self.town = town_lib.build_town(
            c.grid, float(c.junction_spacing_m), c.roundabout,
            FastRoadNetwork if c.fast else RoadNetwork)
        self.traffic = traffic_lib.Traffic(
            self.town, c.num_vehicles, c.dt, traffic_lights=c.traffic_lights and c.fast, fast=c.fast)
        self.rig = sensors.SensorRig(self.town.network, c.sensors)
        size = c.sensors.image_size
        observation_spaces = {
            name: spaces.Box(0, 255, (size, size, 3), np.uint8) for name in sensors.SENSOR_NAMES}
        if c.observe_state:
            observation_spaces["state"] = spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        for name in c.measurements:
            observation_spaces[name] = spaces.Box(-np.inf, np.inf, (1,), np.float32)
        self.observation_space = spaces.Dict(observation_spaces)
        self.action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._ego_cls = EgoVehicle if c.fast else Vehicle
        self._road_ends = frozenset(i[1] for i in self.town.road_lanes)
        self._view_radius = float(np.hypot(c.sensors.view_m / 2, max(c.sensors.ego_offset_m,
                                                                     c.sensors.view_m - c.sensors.ego_offset_m)) + 5.0)
        self.ego: Vehicle | None = None
        self.route: Route | None = None
        self._images: dict[str, np.ndarray] | None = None
        self._unobserved_boxes: tuple[np.ndarray, np.ndarray] | None = None  # a tick not drawn

    @property
    def ticks(self) -> int:
        """Simulator ticks since the last reset (an episode's length, whatever the action repeat)."""
        return self._ticks

    def state_digest(self) -> str:
        """A hash of the world's moving state: the tick count and every vehicle's position,
        heading and speed (the ego's and the traffic's, seen by the sensors or not). Two replays
        of one episode end with the same digest; a different traffic gives another."""
        vehicles = self.traffic.road.vehicles if self.traffic.road is not None else []
        state = np.array([[*v.position, v.heading, v.speed] for v in vehicles], np.float64).reshape(-1, 4)
        return hashlib.sha256(np.int64(self._ticks).tobytes() + state.tobytes()).hexdigest()

    # --- episode ---------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        c, rng = self.config, self.np_random
        road = self.traffic.reset(rng)
        place = self.traffic.free_position(c.spawn_clearance_m, tries=1000)
        if place is None:
            raise RuntimeError("no free start position for the ego")
        lane_index, s = place
        lane = self.town.network.get_lane(lane_index)
        self.ego = self._ego_cls(road, lane.position(s, 0.0), lane.heading_at(s), speed=0.0)
        road.vehicles.append(self.ego)
        self.traffic.ego = self.ego
        self.route = Route(self._plan_route(lane_index, s), self.town)
        self.route_type = route_types.route_type(self.route.lanes, self.town)   # in every info
        self.traffic.populate(tries=100)
        self.rig.reset()
        self._segment, self._arc, lateral, heading = self.route.project(self.ego.position, 0, 0, len(self.route.seg_len))
        self._start_arc = self._arc
        self._ticks = 0
        self._ended = False
        self._images = None
        info = self._info(dict.fromkeys(REWARD_TERMS, 0.0), collision=False, out_of_lane=False,
                          completed=False, ran_red=False, lateral=lateral)
        return self.observe(), info

    def _plan_route(self, lane_index: LaneIndex, s: float) -> list[LaneIndex]:
        """Shortest path to a random road end ``min_route_m``..``max_route_m`` ahead."""
        c = self.config
        remaining = self.town.network.get_lane(lane_index).length - s
        options = sorted(
            (remaining + d, node, lanes) for node, (d, lanes) in self.town.routes_from(lane_index[1]).items()
            if node in self._road_ends)
        fitting = [o for o in options if c.min_route_m <= o[0] <= c.max_route_m]
        if fitting:
            _, _, lanes = fitting[self.np_random.integers(len(fitting))]
        else:  # no destination in range: the nearest one beyond min_route_m, else the farthest
            longer = [o for o in options if o[0] >= c.min_route_m]
            _, _, lanes = longer[0] if longer else options[-1]
        return [lane_index, *lanes]

    def step(self, action):
        reward, terminated, truncated, info = self.tick(action)
        return self.observe(), reward, terminated, truncated, info

    def observe(self) -> dict[str, np.ndarray]:
        """The observation of the current tick: the three images and the vectors, drawn at the
        first call after a tick or reset."""
        if self._images is None:
            self._unobserved_boxes = None       # drawing the images adds this tick to the history
            self._images = self._observe()
        return self._images

    def tick(self, action) -> tuple[float, bool, bool, dict]:
        """``step`` without drawing the sensors: (reward, terminated, truncated, info).

        The bird-eye's vehicle history still records every tick (this one at the next tick
        unless ``observe()`` draws it), so ``observe()`` after any number of ticks draws the same
        images as ``step`` would have (``ActionRepeat`` draws only its last tick)."""
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (2,):
            raise ValueError(f"action must have shape (2,) [acceleration, steering], got {action.shape}")
        if not np.all(np.isfinite(action)):
            raise ValueError(f"action must be finite, got {action.tolist()} (NaN or inf)")
        if self.ego is None:
            raise RuntimeError("call reset() before step()")
        if self._ended:
            raise RuntimeError(f"the episode ended at tick {self._ticks} (terminated or truncated): "
                               f"call reset() before step()")
        if self._unobserved_boxes is not None:
            self.rig.remember(*self._unobserved_boxes)
        c, ego = self.config, self.ego
        a = np.clip(action, -1.0, 1.0)
        steer = float(c.max_steer * a[1])
        ego.act({"acceleration": float(c.max_acc * a[0]), "steering": steer})
        previous, states = ego.position.copy(), self.traffic.stop_states
        self.traffic.tick()
        self._ticks += 1
        self._segment, self._arc, lateral, route_heading = self.route.project(ego.position, self._segment)
        ran_red = self._ran_red_light(previous, ego.position, states)

        collision = bool(ego.crashed)
        out_of_lane = abs(lateral) > c.out_lane_threshold
        completed = self._arc >= self.route.length - ROUTE_END_M
        v_lon = float(ego.speed * np.cos(ego.heading - route_heading))
        terms = dict(
            r_collision=-1.0 if collision else 0.0,
            v_lon=v_lon,
            r_fast=-1.0 if ego.speed > c.desired_speed else 0.0,
            r_out=-1.0 if out_of_lane else 0.0,
            r_steer=-(steer**2),
            r_lat=-abs(steer) * v_lon**2,
            r_red=-1.0 if ran_red else 0.0,
            r_headway=-self._headway_shortfall(),
        )
        reward = 0.0
        for name in REWARD_TERMS:  # left to right, in a fixed order (sum() of floats compensates)
            reward += c.reward[name] * terms[name]
        reward += c.reward.constant
        terminated = collision or completed or (out_of_lane and c.terminate_out_of_lane)
        truncated = not terminated and self._ticks >= c.max_ticks
        self._ended = terminated or truncated
        self._unobserved_boxes = self._vehicle_boxes() if c.images else None
        self._images = None
        info = self._info(terms, collision=collision, out_of_lane=out_of_lane, completed=completed,
                          ran_red=ran_red, lateral=lateral)
        return float(reward), bool(terminated), bool(truncated), info

    def _headway_shortfall(self) -> float:
        """``max(0, 1 − g / d)`` for the nearest vehicle in the ego's path (0 when there is none):
        ``g`` its bumper gap along the ego's heading, ``d`` the headway distance."""
        c, ego = self.config, self.ego
        reach = c.headway_gap_m + c.headway_s * ego.speed       # [m] d
        others = [v for v in self.traffic.road.vehicles if v is not ego]
        if not others:
            return 0.0
        boxes = np.array([[*v.position, v.LENGTH] for v in others])   # (N, 3)
        offset = boxes[:, :2] - ego.position                           # (N, 2)
        forward = np.array([np.cos(ego.heading), np.sin(ego.heading)])
        along = offset @ forward                                       # (N,) [m]
        across = np.abs(offset @ np.array([-forward[1], forward[0]]))  # (N,) [m]
        gap = along - (ego.LENGTH + boxes[:, 2]) / 2                   # (N,) bumper to bumper
        in_path = (along > 0) & (across <= HEADWAY_LATERAL_M) & (gap < reach)
        if not np.any(in_path):
            return 0.0
        return float(1.0 - max(float(gap[in_path].min()), 0.0) / reach)

    def _collision_kind(self) -> str:
        """One of ``COLLISION_KINDS`` for the ego's collision on this tick."""
        if self.traffic.ego_collider is None:
            return "other"
        return collision_kind(self.ego.position, self.ego.heading, *self.traffic.ego_collider)

    def _ran_red_light(self, start: np.ndarray, end: np.ndarray, states: np.ndarray | None) -> bool:
        """Whether the ego's centre crossed a red stop line, driving into the junction."""
        if states is None or not np.any(states == town_lib.RED):
            return False
        red = states == town_lib.RED
        a, b = self.town.stop_lines[red, 0], self.town.stop_lines[red, 1]
        move = end - start

        def cross(u, v):
            return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]

        side_start, side_end = cross(b - a, start - a), cross(b - a, end - a)
        along_a, along_b = cross(move, a - start), cross(move, b - start)
        crossed = (side_start * side_end <= 0) & (side_start != side_end) & (along_a * along_b <= 0)
        forward = self.town.stop_directions[red] @ move > 0
        return bool(np.any(crossed & forward))

    def _info(self, terms: dict, *, collision, out_of_lane, completed, ran_red, lateral) -> dict:
        span = self.route.length - ROUTE_END_M - self._start_arc  # [m] start to completion
        progress = 1.0 if completed or span <= 0 else float(np.clip((self._arc - self._start_arc) / span, 0.0, 1.0))
        return dict(
            terms,
            collision=collision,
            out_of_lane=out_of_lane,
            route_progress=progress,
            route_completed=completed,
            ran_red_light=ran_red,
            collision_kind=self._collision_kind() if collision else "",
            lateral_offset=lateral,
            speed=float(self.ego.speed),
            npc_crashes=self.traffic.npc_crashes,
            route_type=self.route_type,
        )

    # --- sensors -------------------------------------------------------------------------------
    def _observe(self) -> dict[str, np.ndarray]:
        if not self.config.images:
            size = self.config.sensors.image_size
            observation = {name: np.zeros((size, size, 3), np.uint8) for name in sensors.SENSOR_NAMES}
        else:
            observation = self._render_sensors()
        if self.config.observe_state:
            observation["state"] = self._state_vector()
        if "speed" in self.config.measurements:
            observation["speed"] = np.array([self.ego.speed / self.config.desired_speed], np.float32)
        return observation

    def _state_vector(self) -> np.ndarray:
        """The privileged state of ``STATE_FIELDS``: (STATE_DIM,) float32."""
        c, ego, route = self.config, self.ego, self.route
        _, _, lateral, route_heading = route.project(ego.position, self._segment)
        heading_error = float(np.angle(np.exp(1j * (ego.heading - route_heading))))
        cos, sin = np.cos(ego.heading), np.sin(ego.heading)
        to_ego = np.array([[cos, sin], [-sin, cos]])  # world -> ego frame (x forward, y left)
        ahead = route.ahead(self._segment, self._arc, STATE_ROUTE_POINTS * STATE_ROUTE_SPACING_M + 1.0)
        arc = np.concatenate(([0.0], np.cumsum(np.linalg.norm(np.diff(ahead, axis=0), axis=1))))
        wanted = STATE_ROUTE_SPACING_M * np.arange(1, STATE_ROUTE_POINTS + 1)
        points = np.stack([np.interp(wanted, arc, ahead[:, k]) for k in range(2)], -1)  # (P, 2)
        route_points = (points - ego.position) @ to_ego.T / 20.0
        vehicles = np.zeros((STATE_VEHICLES, 5))
        others = [v for v in self.traffic.road.vehicles if v is not ego]
        if others:
            position = np.array([v.position for v in others]) - ego.position
            distance = np.hypot(*position.T)
            near = np.argsort(distance)[:STATE_VEHICLES]
            near = near[distance[near] < STATE_VEHICLE_RANGE_M]
            velocity = np.array([others[k].velocity for k in near]).reshape(-1, 2) - ego.velocity
            vehicles[:len(near), :2] = position[near] @ to_ego.T / 20.0
            vehicles[:len(near), 2:4] = velocity @ to_ego.T / 10.0
            vehicles[:len(near), 4] = 1.0
        signal = np.array([1.0, 0.0])
        states, ids = self.traffic.stop_states, self.town.stop_lane_ids
        if states is not None:
            for lane, end in zip(route.lanes, route.lane_end_arc):
                if end > self._arc and lane in ids:
                    distance = end - self._arc
                    if distance < STATE_SIGNAL_RANGE_M:
                        signal = np.array([distance / STATE_SIGNAL_RANGE_M, states[ids[lane]] / 2.0])
                    break
        return np.concatenate([
            [ego.speed / c.desired_speed, lateral / c.out_lane_threshold, heading_error],
            route_points.ravel(), vehicles.ravel(), signal]).astype(np.float32)

    def _vehicle_boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """The ego's (5,) and the other vehicles' (N, 5) [x, y, heading, length, width] boxes,
        those within reach of the view only."""
        ego = self.ego
        others = [v for v in self.traffic.road.vehicles if v is not ego]
        boxes = np.array([[*v.position, v.heading, v.LENGTH, v.WIDTH] for v in others]).reshape(-1, 5)
        boxes = boxes[np.hypot(*(boxes[:, :2] - ego.position).T) < self._view_radius]
        return np.array([*ego.position, ego.heading, ego.LENGTH, ego.WIDTH]), boxes

    def _render_sensors(self) -> dict[str, np.ndarray]:
        states = self.traffic.stop_states
        return self.rig.render(
            *self._vehicle_boxes(),
            self.route.ahead(self._segment, self._arc, ROUTE_AHEAD_M),
            stop_lines=None if states is None else self.town.stop_lines,
            stop_states=states,
        )

    def render(self):
        if self.render_mode is None:
            gym.logger.warn("UrbanEnv.render() needs render_mode='rgb_array'")
            return None
        if self.ego is None:
            raise RuntimeError("call reset() before render()")
        images = self.observe() if self.config.images else self._render_sensors()
        return self.rig.composite(images, scale=4)
