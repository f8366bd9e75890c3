"""Fast highway-env vehicles (the stock trajectories) and the town's ego and NPC classes.

- :class:`FastVehicle` predicts its constant-steering trajectory without the stock ``deepcopy`` of
  the vehicle (which copies the whole road with it), integrating the same model on its state.
- :class:`FastIDMVehicle`'s act and its two controllers use ``min``/``max`` instead of ``np.clip`` on
  scalars.

Both skip their own closest-lane search while a road of ``roads.py`` batches it. The town's
vehicles add behaviour on top of those exact classes (and are tested on their own):
:class:`NPCVehicle` (a :class:`FastIDMVehicle`) stops at red and yellow signals and never
reverses, and :class:`EgoVehicle` (a :class:`FastVehicle`) never reverses.
"""

from __future__ import annotations

import numpy as np
from highway_env import utils
from highway_env.road.road import LaneIndex
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.controller import ControlledVehicle
from highway_env.vehicle.kinematics import Vehicle

from jax_interp_drive.envs import town as town_lib


def _clip(x, lo, hi):
    """``np.clip`` of a scalar (same value, 50x faster)."""
    return min(max(x, lo), hi)


class _DeferredLaneMixin(Vehicle):
    """Skips the per-vehicle closest-lane search while the road batches it
    (``roads.FastRoadMixin.step``)."""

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

    # The stock act and its two controllers below with np.clip (~10 µs on a scalar) replaced by
    # min/max, which return the same float; every other operation is the stock one, in the stock order.
    def act(self, action=None) -> None:
        if self.crashed:
            return
        self.follow_road()
        if self.enable_lane_change:
            self.change_lane_policy()
        steering = _clip(self.steering_control(self.target_lane_index), -self.MAX_STEERING_ANGLE,
                         self.MAX_STEERING_ANGLE)
        front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.lane_index)
        acceleration = self.acceleration(ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle)
        if self.lane_index != self.target_lane_index:  # changing lane: the slower of both lanes
            front_vehicle, rear_vehicle = self.road.neighbour_vehicles(self, self.target_lane_index)
            acceleration = min(acceleration, self.acceleration(
                ego_vehicle=self, front_vehicle=front_vehicle, rear_vehicle=rear_vehicle))
        Vehicle.act(self, {"steering": steering, "acceleration": _clip(acceleration, -self.ACC_MAX, self.ACC_MAX)})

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
        self.action["acceleration"] = float(_clip(min(self.action["acceleration"], stop), -self.ACC_MAX, self.ACC_MAX))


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
