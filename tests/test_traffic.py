"""The fast highway-env subclasses against the stock classes, and the traffic's upkeep."""

import threading
import time

import numpy as np
import pytest
from highway_env.road.road import RoadNetwork
from highway_env.vehicle.kinematics import Vehicle

from jax_interp_drive.envs import town as town_lib
from jax_interp_drive.envs import traffic as traffic_lib


def _simulate(fast: bool, ticks: int, num_vehicles: int = 10, seed: int = 3):
    """Ticks a small town with a scripted ego; returns the per-tick states of every vehicle."""
    town = town_lib.build_town(2, 150.0, True, traffic_lib.FastRoadNetwork if fast else RoadNetwork)
    traffic = traffic_lib.Traffic(town, num_vehicles, traffic_lights=False, fast=fast,
                                  npc_cls=traffic_lib.FastIDMVehicle if fast else None)
    rng = np.random.default_rng(seed)
    road = traffic.reset(rng)
    lane_index, s = traffic.free_position(8.0, tries=100)
    lane = town.network.get_lane(lane_index)
    ego = (traffic_lib.FastVehicle if fast else Vehicle)(road, lane.position(s, 0.0), lane.heading_at(s), 2.0)
    road.vehicles.append(ego)
    traffic.ego = ego
    traffic.populate(tries=100)
    states, lanes, yields = [], [], 0
    for t in range(ticks):
        ego.act({"acceleration": 1.5 if ego.speed < 7.0 else 0.0, "steering": 0.05 * np.sin(0.05 * t)})
        traffic.tick()
        states.append(np.array([[*v.position, v.heading, v.speed, v.crashed] for v in road.vehicles]))
        lanes.append([v.lane_index for v in road.vehicles])
        yields += sum(bool(getattr(v, "is_yielding", False)) for v in road.vehicles)
    return states, lanes, yields, traffic.npc_crashes


def test_fast_classes_reproduce_stock_trajectories_bit_for_bit():
    ticks = 100
    stock_states, stock_lanes, stock_yields, stock_crashes = _simulate(False, ticks)
    fast_states, fast_lanes, fast_yields, fast_crashes = _simulate(True, ticks)
    assert stock_yields > 0  # the road rules did act, so their fast path was exercised
    for t in range(ticks):
        assert stock_lanes[t] == fast_lanes[t], f"lane assignment differs at tick {t}"
        np.testing.assert_array_equal(stock_states[t], fast_states[t], err_msg=f"tick {t}")
    assert (fast_yields, fast_crashes) == (stock_yields, stock_crashes)


def test_closest_lane_index_matches_stock_everywhere():
    town = town_lib.build_town(3, 150.0, True, traffic_lib.FastRoadNetwork)
    stock = town_lib.build_town(3, 150.0, True, RoadNetwork).network
    rng = np.random.default_rng(0)
    lo, hi = town.extent()
    positions = rng.uniform(lo - 20, hi + 20, size=(400, 2))
    # Points on lane ends, where lanes meet and distances tie.
    ends = np.array([lane.position(s, 0.0) for lane in stock.lanes_list() for s in (0.0, lane.length)])
    positions = np.vstack([positions, ends])
    headings = rng.uniform(-np.pi, np.pi, len(positions))
    headings[-len(ends):] = [lane.heading_at(s) for lane in stock.lanes_list() for s in (0.0, lane.length)]
    fast = town.network.closest_lane_indices(positions, headings)
    for p, h, index in zip(positions, headings, fast, strict=True):
        assert index == stock.get_closest_lane_index(p, h)


def test_first_lane_queries_from_two_threads_see_a_complete_index(monkeypatch):
    # Thread actors share the cached town; the first query builds the lane index. A second
    # thread arriving mid-build must wait for it, not read a half-built index.
    network = town_lib.build_town.__wrapped__(2, 150.0, False, traffic_lib.FastRoadNetwork).network  # uncached
    slow_build = network._build_grid
    monkeypatch.setattr(network, "_build_grid", lambda a: (time.sleep(0.3), slow_build(a)))
    position, heading = network.lanes_list()[0].position(5.0, 0.0), 0.0
    results, errors = [], []

    def query():
        try:
            results.append(network.get_closest_lane_index(position, heading))
        except Exception as e:  # noqa: BLE001 - the assertion below reports it
            errors.append(repr(e))

    threads = [threading.Thread(target=query) for _ in range(2)]
    for t in threads:
        t.start()
        time.sleep(0.05)
    for t in threads:
        t.join()
    assert not errors
    assert len(results) == 2 and results[0] == results[1]


@pytest.mark.parametrize("connected", [False, True])
def test_neighbour_vehicles_match_stock(connected):
    town = town_lib.build_town(2, 150.0, True, traffic_lib.FastRoadNetwork)
    traffic = traffic_lib.Traffic(town, 40, traffic_lights=False, npc_cls=traffic_lib.FastIDMVehicle)
    traffic.reset(np.random.default_rng(1))
    traffic.populate(tries=100)
    road = traffic.road
    for _ in range(20):
        traffic.tick()
    road.neighbour_vehicles_connected_lanes = connected
    stock = traffic_lib.RegulatedRoad.__mro__[1]  # highway-env's Road
    for v in road.vehicles:
        for lane_index in {v.lane_index, v.target_lane_index, *town.successors[v.lane_index[1]]}:
            assert road.neighbour_vehicles(v, lane_index) == stock.neighbour_vehicles(road, v, lane_index)


def test_respawn_keeps_the_vehicle_count():
    town = town_lib.build_town(3, 150.0, True, traffic_lib.FastRoadNetwork)
    traffic = traffic_lib.Traffic(town, 60)
    traffic.reset(np.random.default_rng(2))
    traffic.populate(tries=100)
    assert traffic.npc_count == 60
    victims = traffic.road.vehicles[:5]
    for v in victims:  # crash five, send one out of the town
        v.crashed = True
    exit_lane = next(i for i in town.road_lanes if i[1] in town.sinks)
    lane = town.network.get_lane(exit_lane)
    leaver = traffic.road.vehicles[10]
    leaver.position = lane.position(lane.length - 1.0, 0.0)
    crashed = traffic.tick()
    assert crashed >= 5 and traffic.npc_crashes == crashed
    assert traffic.npc_count == 60
    assert not any(v in traffic.road.vehicles for v in [*victims, leaver])


def test_npcs_stop_at_red_lights():
    town = town_lib.build_town(2, 150.0, True, traffic_lib.FastRoadNetwork)
    traffic = traffic_lib.Traffic(town, 0)
    traffic.reset(np.random.default_rng(0))
    k = 0
    lane_index = town.stop_lanes[k]
    lane = town.network.get_lane(lane_index)
    npc = traffic_lib.NPCVehicle(traffic.road, lane.position(lane.length - 40.0, 0.0), lane.heading_at(0.0),
                                 speed=8.0, target_lane_index=lane_index, target_speed=10.0,
                                 route=[lane_index, *traffic.random_route(lane_index[1], 3)])
    npc.stuck_time = 0.0
    traffic.road.vehicles.append(npc)
    traffic.signals.offsets[:] = 0.0  # start where stop line k turns red (red lasts 17 s)
    traffic.time = (town_lib.GREEN_S + town_lib.YELLOW_S + town.stop_groups[k] * town_lib.CYCLE_S / 2) % town_lib.CYCLE_S
    traffic._update_signals()
    assert traffic.stop_states[k] == town_lib.RED
    for _ in range(100):
        assert traffic.stop_states[k] != town_lib.GREEN
        traffic.tick()
    s = lane.local_coordinates(npc.position)[0]
    assert npc.speed < 0.5 and lane.length - 6.0 < s + npc.LENGTH / 2 < lane.length


def test_traffic_rejects_lights_without_signal_aware_npcs():
    town = town_lib.build_town(2, 150.0, True, traffic_lib.FastRoadNetwork)
    traffic_lib.Traffic(town, 1, traffic_lights=True, fast=True)
    for kwargs in ({"fast": False}, {"npc_cls": traffic_lib.FastIDMVehicle}):
        with pytest.raises(ValueError, match="traffic_lights"):
            traffic_lib.Traffic(town, 1, traffic_lights=True, **kwargs)


@pytest.mark.parametrize("cls", [traffic_lib.NPCVehicle, traffic_lib.EgoVehicle])
def test_town_vehicles_brake_to_a_stop_not_into_reverse(cls):
    town = town_lib.build_town(2, 150.0, True, traffic_lib.FastRoadNetwork)
    traffic = traffic_lib.Traffic(town, 0, traffic_lights=False)
    road = traffic.reset(np.random.default_rng(0))
    lane = town.network.get_lane(town.road_lanes[0])
    v = cls(road, lane.position(10.0, 0.0), lane.heading_at(10.0), 1.0)
    v.act({"acceleration": -6.0, "steering": 0.0})
    Vehicle.act(v, {"acceleration": -6.0, "steering": 0.0})
    for _ in range(5):
        v.step(0.1)
    assert v.speed == 0.0
