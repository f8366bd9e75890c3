"""The town's road network and signal plan."""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane
from highway_env.road.road import RoadNetwork

from jax_interp_drive.envs import town as town_lib


@pytest.fixture(scope="module")
def town():
    return town_lib.build_town(3, 150.0, True, RoadNetwork)


def test_town_is_a_3x3_grid_about_400_m_across_with_a_roundabout(town):
    assert len(town.junctions) == 9
    assert sum(j.roundabout for j in town.junctions) == 1
    lo, hi = town.extent()
    assert np.all(hi - lo > 400) and np.all(hi - lo < 460)
    assert len(town.signalised) == 8 and len(town.stop_lanes) == 32


def test_lanes_join_without_gaps_or_kinks(town):
    net = town.network
    for (_, to, _), lane in net.lanes_dict().items():
        end, heading = lane.position(lane.length, 0.0), lane.heading_at(lane.length)
        for lanes in net.graph.get(to, {}).values():
            for nxt in lanes:
                assert np.linalg.norm(nxt.position(0.0, 0.0) - end) < 1e-9
                assert abs((nxt.heading_at(0.0) - heading + np.pi) % (2 * np.pi) - np.pi) < 1e-9


def test_every_curve_is_drivable_at_the_ego_steering_limit(town):
    # Kinematic bicycle at 0.3 rad: radius (L / 2) / sin(arctan(tan(0.3) / 2)) ~ 16.4 m.
    min_radius = 2.5 / np.sin(np.arctan(np.tan(0.3) / 2))
    radii = [lane.radius for lane in town.network.lanes_list() if isinstance(lane, CircularLane)]
    assert radii and min(radii) > min_radius


def test_roads_are_two_way_and_every_node_is_reachable(town):
    for from_, to, _ in town.road_lanes:
        if from_.endswith(tuple(f"src{m}" for m in range(4))) or to in town.sinks:
            continue
        # The opposite lane: from this lane's end junction back to its start junction.
        j_from, j_to = from_.split(":")[0], to.split(":")[0]
        assert any(f.startswith(j_to) and t.startswith(j_from) for f, t, _ in town.road_lanes)
    # From anywhere, every road's end is reachable (those behind a border entry only from it).
    reach = set(town.routes_from(town.road_lanes[0][1]))
    assert reach >= {to for from_, to, _ in town.road_lanes if ":src" not in from_}


def test_build_town_is_cached_per_shape():
    assert town_lib.build_town(3, 150.0, True) is town_lib.build_town(3, 150.0, True)
    assert town_lib.build_town(2, 150.0, True) is not town_lib.build_town(3, 150.0, True)


def test_bad_town_shape_is_refused():
    with pytest.raises(ValueError, match="grid"):
        town_lib.build_town(1)
    with pytest.raises(ValueError, match="spacing"):
        town_lib.build_town(3, 60.0)


def test_signal_cycle_alternates_groups(town):
    plan = town_lib.SignalPlan(town, np.zeros(len(town.signalised)))
    horizontal = town.stop_groups == 0
    states = np.array([plan.states(t) for t in np.arange(0.0, town_lib.CYCLE_S, 0.1)])
    # Never green for both groups of one junction, and each group is green 12 s a cycle.
    assert not np.any((states[:, horizontal] == town_lib.GREEN).any(1) & (states[:, ~horizontal] == town_lib.GREEN).any(1))
    green_s = (states == town_lib.GREEN).sum(0) * 0.1
    np.testing.assert_allclose(green_s, town_lib.GREEN_S, atol=0.11)
    assert set(np.unique(states)) == {town_lib.GREEN, town_lib.YELLOW, town_lib.RED}
