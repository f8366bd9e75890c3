"""Pixel-geometry tests of the OpenCV sensors on small hand-built road networks.

Default view: S = 64 px over 32 m (0.5 m/px), ego centre 12 m above the bottom edge, so a
point ``u`` metres ahead and ``v`` metres right of the ego lies at row ``40 - 2u``, col ``32 + 2v``.
"""

import numpy as np
import pytest
from highway_env.road.lane import CircularLane, LineType, StraightLane
from highway_env.road.road import RoadNetwork

from jax_interp_drive.envs import sensors
from jax_interp_drive.envs.sensors import SensorRig

S = 64
EGO = np.array([0.0, 4.0, 0.0, 5.0, 2.0])  # in the right lane (y = 4), heading +x


def _rotate(points, angle):
    cos, sin = np.cos(angle), np.sin(angle)
    return np.asarray(points, float) @ np.array([[cos, sin], [-sin, cos]])


def make_network(angle=0.0):
    """Two-lane road along x (lanes at y = 0 and y = 4) crossed by a road along y at x = 30,
    all rotated by ``angle`` about the origin."""
    network = RoadNetwork()
    lanes = [
        ("a", "b", [-100, 0], [100, 0], [LineType.CONTINUOUS_LINE, LineType.STRIPED]),
        ("a", "b", [-100, 4], [100, 4], [LineType.NONE, LineType.CONTINUOUS_LINE]),
        ("c", "d", [30, -100], [30, 100], [LineType.CONTINUOUS_LINE, LineType.CONTINUOUS_LINE]),
    ]
    for start_node, end_node, start, end, line_types in lanes:
        network.add_lane(
            start_node, end_node,
            StraightLane(_rotate(start, angle), _rotate(end, angle), line_types=line_types),
        )
    return network


@pytest.fixture(scope="module")
def network():
    return make_network()


@pytest.fixture()
def rig(network):
    return SensorRig(network)


def vehicle(x, y, heading=0.0):
    return np.array([[x, y, heading, 5.0, 2.0]])


NO_VEHICLES = np.zeros((0, 5))
NO_ROUTE = np.zeros((0, 2))


def is_colour(image, rgb):
    return np.all(image == np.array(rgb, np.uint8), axis=-1)


def test_shapes_dtypes_no_black_frames_and_determinism(network):
    rig_a, rig_b = SensorRig(network), SensorRig(network)
    others = np.concatenate([vehicle(10, 4), vehicle(5, 0, 0.3)])
    route = np.array([[0.0, 4.0], [40.0, 4.0]])
    images_a = rig_a.render(EGO, others, route)
    images_b = rig_b.render(EGO, others, route)
    assert set(images_a) == {"camera", "lidar", "birdeye"}
    for name, image in images_a.items():
        assert image.shape == (S, S, 3) and image.dtype == np.uint8, name
        assert image.std() > 10, f"{name} is flat"
        assert np.mean(image.max(axis=-1) > 0) > 0.1, f"{name} is (almost) black"
        np.testing.assert_array_equal(image, images_b[name])


def test_ego_box_at_hand_computed_pixels(rig):
    birdeye = rig.render(EGO, NO_VEHICLES, NO_ROUTE)["birdeye"]
    red = is_colour(birdeye, sensors.BIRDEYE_EGO_RGB)
    # 5 m long, 2 m wide at 0.5 m/px: rows 40 -+ 5 -> 35..44, cols 32 -+ 2 -> 30..33.
    expected = np.zeros_like(red)
    expected[35:45, 30:34] = True
    np.testing.assert_array_equal(red, expected)


def test_vehicle_ahead_in_birdeye_and_lidar_rows(rig):
    birdeye, lidar = (rig.render(EGO, vehicle(10, 4), NO_ROUTE)[k] for k in ("birdeye", "lidar"))
    rows, cols = np.nonzero(is_colour(birdeye, sensors.BIRDEYE_VEHICLE_RGB))
    # Centre 10 m ahead -> row 20; 5 m long -> rows 15..24; cols 30..33.
    assert abs(rows.min() - 15) <= 1 and abs(rows.max() - 24) <= 1
    assert abs(cols.min() - 30) <= 1 and abs(cols.max() - 33) <= 1

    # Lidar: the rear face (7.5 m ahead) sits on the row boundary 40 - 15 = 25.
    band = slice(30, 34)
    hit_rows, _ = np.nonzero(lidar[:36, band, 1] == 255)
    assert len(hit_rows) > 0 and 23 <= hit_rows.max() <= 26
    # It occludes the ground rings beyond it, and a second vehicle behind it (18 m ahead).
    assert not np.any(lidar[:14, 31:33, 0])
    two = rig.render(EGO, np.concatenate([vehicle(10, 4), vehicle(18, 4)]), NO_ROUTE)["lidar"]
    np.testing.assert_array_equal(two[:, :, 1], lidar[:, :, 1])
    empty = SensorRig(make_network()).render(EGO, NO_VEHICLES, NO_ROUTE)["lidar"]
    assert not np.any(empty[:36, band, 1]), "no obstacle ahead on an empty straight road"
    assert np.any(empty[:14, 31:33, 0]), "ground rings ahead on an empty road"


def test_left_is_left_in_all_three_images(rig):
    """highway-env's 'left' is negative lateral: y = 0 is left of an ego at y = 4 heading +x."""
    empty = rig.render(EGO, NO_VEHICLES, NO_ROUTE)
    rig.reset()
    left = rig.render(EGO, vehicle(8, 0), NO_ROUTE)
    for name in ("camera", "lidar", "birdeye"):
        changed = np.any(left[name] != empty[name], axis=-1)
        _, cols = np.nonzero(changed)
        assert len(cols) > 0, name
        assert cols.mean() < S / 2 - 4, f"{name}: vehicle on the left drawn at col {cols.mean()}"
    # highway-env's side 0 ("left") CONTINUOUS_LINE of the left lane lies left of the ego,
    # its right-side CONTINUOUS_LINE of the right lane to the right.
    markings = is_colour(empty["birdeye"][50:], sensors.BIRDEYE_MARKING_RGB) | (
        empty["birdeye"][50:].min(axis=-1) > 150
    )
    marked_cols = np.flatnonzero(markings.mean(axis=0) > 0.9)
    assert np.any(abs(marked_cols - 20) <= 1) and np.any(abs(marked_cols - 36) <= 1), marked_cols


def test_left_and_ahead_agree_with_highway_env_renderer(rig, network, monkeypatch):
    """highway-env's own (pygame) top view, turned heading-up, puts a vehicle where we do."""
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    pygame = pytest.importorskip("pygame")
    from highway_env.road.graphics import WorldSurface
    from highway_env.road.road import Road
    from highway_env.vehicle.graphics import VehicleGraphics
    from highway_env.vehicle.kinematics import Vehicle

    pygame.display.init()
    try:
        pygame.display.set_mode((1, 1))
        surface = WorldSurface((200, 200), 0, pygame.Surface((200, 200)))
        surface.scaling = 4.0  # px per m
        surface.move_display_window_to(EGO[:2])
        VehicleGraphics.display(Vehicle(Road(network), [8.0, 0.0], 0.0), surface)
        screen = np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2))  # (rows, cols, 3)
    finally:
        pygame.display.quit()
    heading_up = np.rot90(screen)  # the ego heads +x (screen right): turn it to point up
    rows, cols = np.nonzero(heading_up.max(axis=-1) > 0)
    ahead_m, right_m = (199 - 100 - rows.mean()) / 4.0, (cols.mean() - 100) / 4.0
    assert abs(ahead_m - 8) < 1 and abs(right_m + 4) < 1, (ahead_m, right_m)

    rows, cols = np.nonzero(is_colour(rig.render(EGO, vehicle(8, 0), NO_ROUTE)["birdeye"],
                                      sensors.BIRDEYE_VEHICLE_RGB))
    ours_ahead_m, ours_right_m = (40 - (rows.mean() + 0.5)) / 2, (cols.mean() + 0.5 - 32) / 2
    assert abs(ours_ahead_m - ahead_m) < 0.75 and abs(ours_right_m - right_m) < 0.75


def test_route_is_blue_ahead(rig):
    route = np.array([[0.0, 4.0], [30.0, 4.0]])
    images = rig.render(EGO, NO_VEHICLES, route)
    ahead = (slice(2, 33), slice(30, 34))  # rows ahead of the ego box, 2 m wide band
    assert np.all(is_colour(images["birdeye"][ahead], sensors.BIRDEYE_ROUTE_RGB))
    assert np.all(images["lidar"][ahead][..., 2] == 255)
    # 2.5 m wide: 5 px (cols 29.5..34.5), nothing blue 2 px beyond.
    assert not np.any(is_colour(images["birdeye"][:, :27], sensors.BIRDEYE_ROUTE_RGB))
    assert not np.any(is_colour(images["birdeye"][:, 37:], sensors.BIRDEYE_ROUTE_RGB))


def test_camera_vehicle_lower_centre_and_sky_on_top(rig):
    empty = rig.render(EGO, NO_VEHICLES, NO_ROUTE)["camera"]
    camera = rig.render(EGO, vehicle(10, 4), NO_ROUTE)["camera"]
    # Pitch 5 deg, f = 32 px: the horizon is at row 31.5 - 32 tan(5 deg) = 28.7.
    assert np.all(is_colour(camera[:28], sensors.CAMERA_SKY_RGB))
    assert not np.any(is_colour(camera[30:], sensors.CAMERA_SKY_RGB))
    rows, cols = np.nonzero(np.any(camera != empty, axis=-1))
    # Rear face 7 m from the camera, 1.5 m high, 2 m wide: rows ~29.7..36.6, cols ~27..36.
    assert 28 <= rows.min() and rows.max() <= 38 and abs(rows.mean() - 33) <= 2
    assert 25 <= cols.min() and cols.max() <= 38 and abs(cols.mean() - 31.5) <= 1.5
    assert camera[:, :, 0].mean() != camera[:, :, 2].mean()
    # A far vehicle is smaller than a near one.
    far = rig.render(EGO, vehicle(25, 4), NO_ROUTE)["camera"]
    assert np.sum(np.any(far != empty, -1)) < np.sum(np.any(camera != empty, -1)) / 3


def test_camera_vehicle_beside_and_behind(rig):
    """A box crossing the camera's near plane is clipped, a box behind is not drawn."""
    empty = rig.render(EGO, NO_VEHICLES, NO_ROUTE)["camera"]
    beside = rig.render(EGO, vehicle(0.5, 0.5), NO_ROUTE)["camera"]
    changed = np.any(beside != empty, -1)
    assert changed.any() and np.nonzero(changed)[1].mean() < S / 2
    behind = rig.render(EGO, vehicle(-10, 4), NO_ROUTE)["camera"]
    np.testing.assert_array_equal(behind, empty)


def test_history_fades_and_reset_clears_it(rig):
    for step in range(4):  # the vehicle moves 2 m (4 px) forward per frame
        birdeye = rig.render(EGO, vehicle(6 + 2 * step, 4), NO_ROUTE)["birdeye"]
    column = birdeye[:, 31]
    current = [r for r in range(S) if tuple(column[r]) == sensors.BIRDEYE_VEHICLE_RGB]
    assert current == list(range(11, 21))  # centre 12 m ahead -> row 16, rows 11..20
    # Behind it, 2 px strips of the three previous frames (rows 21-24, 25-28, 29-32), older = darker.
    greens = [int(column[r, 1]) for r in (22, 26, 30)]
    assert all(column[r, 0] == 0 and column[r, 2] == 0 for r in (22, 26, 30))
    assert greens == [191, 128, 64]
    rig.reset()
    birdeye = rig.render(EGO, vehicle(12, 4), NO_ROUTE)["birdeye"]
    assert not np.any((birdeye[:, :, 1] > 0) & (birdeye[:, :, 1] < 255) & (birdeye[:, :, 0] == 0)
                      & (birdeye[:, :, 2] == 0))


def test_stop_lines_coloured_by_state(rig):
    line = np.array([[[8.0, 2.0], [8.0, 6.0]]])  # across the ego's lane 8 m ahead -> row 24
    for state in (0, 1, 2):
        birdeye = rig.render(EGO, NO_VEHICLES, NO_ROUTE, line, np.array([state], np.int8))["birdeye"]
        rows, cols = np.nonzero(is_colour(birdeye, sensors.STOP_LINE_RGB[state]))
        assert len(rows) >= 4 and abs(rows.mean() - 24) <= 1 and abs(cols.mean() - 32) <= 1
    # On the camera's road, 7.5 m ahead of the camera: rows ~35-36.5, across the lane.
    camera = rig.render(EGO, NO_VEHICLES, NO_ROUTE, line, np.array([2], np.int8))["camera"]
    def magenta(image):  # the red-state colour, possibly blended with the road at its edges
        r, g, b = np.moveaxis(image.astype(int), -1, 0)
        return (r - g > 80) & (b - g > 80)

    rows, cols = np.nonzero(magenta(camera))
    assert len(rows) >= 5 and 34 <= rows.min() and rows.max() <= 37 and abs(cols.mean() - 31.5) <= 2
    behind = rig.render(EGO, NO_VEHICLES, NO_ROUTE, -line, np.array([2], np.int8))["camera"]
    assert not np.any(magenta(behind))


def test_striped_and_continuous_markings(rig):
    birdeye = rig.render(EGO, NO_VEHICLES, NO_ROUTE)["birdeye"].astype(int)
    whiteness = birdeye.min(axis=-1)  # grey road 110, white marking 255
    striped = (whiteness[:, 26:30].max(axis=1) > 150).mean()  # lane boundary, 2 m left: col 28
    continuous = (whiteness[:, 34:38].max(axis=1) > 150).mean()  # road edge, 2 m right: col 36
    assert 0.4 < striped < 0.85 and continuous > 0.95


PALETTES = {
    "birdeye": [sensors.BIRDEYE_OFFROAD_RGB, sensors.BIRDEYE_ROAD_RGB, sensors.BIRDEYE_MARKING_RGB,
                sensors.BIRDEYE_ROUTE_RGB, sensors.BIRDEYE_VEHICLE_RGB, sensors.BIRDEYE_EGO_RGB,
                *sensors.STOP_LINE_RGB],
    "lidar": [(r, g, b) for r in (0, 255) for g in (0, 255) for b in (0, 255)],
    "camera": [sensors.CAMERA_SKY_RGB, sensors.CAMERA_OFFROAD_RGB, sensors.CAMERA_ROAD_RGB,
               sensors.CAMERA_MARKING_RGB, sensors.CAMERA_VEHICLE_END_RGB,
               sensors.CAMERA_VEHICLE_SIDE_RGB, sensors.CAMERA_VEHICLE_TOP_RGB, *sensors.STOP_LINE_RGB],
}


def _unmatched_fraction(first, second, palette):
    """Fraction of pixels whose class (nearest palette colour) in ``first`` appears nowhere in
    the 3x3 neighbourhood of the same pixel in ``second``: 0 when equal up to 1 px aliasing."""
    def classes(image):
        distance = np.abs(image[:, :, None].astype(int) - np.array(palette)[None, None]).sum(-1)
        return distance.argmin(-1)
    a, b = classes(first), np.pad(classes(second), 1, mode="edge")
    matched = np.zeros(a.shape, bool)
    for dr in range(3):
        for dc in range(3):
            matched |= b[dr : dr + a.shape[0], dc : dc + a.shape[1]] == a
    return 1.0 - matched.mean()


def test_rotating_the_scene_leaves_images_unchanged():
    angle = 0.7
    others = np.concatenate([vehicle(10, 4), vehicle(5, 0, 0.3), vehicle(30, 12, np.pi / 2)])
    route = np.array([[0.0, 4.0], [28.0, 4.0], [30.0, 8.0], [30.0, 30.0]])
    lines = np.array([[[22.0, 2.0], [22.0, 6.0]]])
    states = np.array([2], np.int8)
    reference = SensorRig(make_network()).render(EGO, others, route, lines, states)

    def rotate_boxes(boxes):
        return np.concatenate([_rotate(boxes[:, :2], angle), boxes[:, 2:3] + angle, boxes[:, 3:]], 1)

    rotated = SensorRig(make_network(angle)).render(
        rotate_boxes(EGO[None])[0], rotate_boxes(others), _rotate(route, angle),
        _rotate(lines.reshape(-1, 2), angle).reshape(-1, 2, 2), states,
    )
    for name in ("birdeye", "lidar", "camera"):
        assert np.any(reference[name] != rotated[name]), "the rotation should alias a little"
        for a, b in ((reference[name], rotated[name]), (rotated[name], reference[name])):
            assert _unmatched_fraction(a, b, PALETTES[name]) < 0.02, name


def test_stock_lane_classes_and_map_cache():
    network = RoadNetwork.straight_road_network(lanes=2, length=200.0)
    network.add_lane("r0", "r1", CircularLane([100.0, 40.0], 20.0, np.pi / 2, np.pi, clockwise=True))
    rig = SensorRig(network, {"image_size": 32, "lidar_rays": 90})
    assert rig.world_map is SensorRig(network, {"image_size": 32}).world_map
    assert rig.world_map is not SensorRig(network, {"map_resolution_m": 0.5}).world_map
    # The circular lane: a ring of road around (100, 40); ego on it heading along it.
    ring = rig.world_map.labels
    centre = np.round((np.array([100.0, 40.0]) - rig.world_map.origin) * 4).astype(int)
    on_ring = centre + np.round(np.array([-20.0, 0.0]) * 4).astype(int)
    assert ring[centre[1], centre[0]] == sensors.LABEL_OFFROAD
    assert ring[on_ring[1], on_ring[0]] != sensors.LABEL_OFFROAD
    images = rig.render(np.array([80.0, 40.0, -np.pi / 2, 5.0, 2.0]), NO_VEHICLES, NO_ROUTE)
    assert images["birdeye"].shape == (32, 32, 3)
    assert np.any(is_colour(images["birdeye"], sensors.BIRDEYE_ROAD_RGB))


def test_composite(rig):
    images = rig.render(EGO, vehicle(10, 4), NO_ROUTE)
    big = rig.composite(images, scale=3)
    assert big.dtype == np.uint8 and big.shape == (24 + 3 * S, 3 * 3 * S + 8, 3)
    np.testing.assert_array_equal(big[24::3, ::3][:S, :S], images["camera"])
    with pytest.raises(ValueError, match="lidar"):
        rig.composite({"camera": images["camera"], "birdeye": images["birdeye"]})


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(ego=np.zeros(4)), "ego must have shape"),
        (dict(ego=np.array([0, 0, 0, 5, np.nan])), "ego contains non-finite"),
        (dict(ego=np.array([0, 0, 0, 0, 2.0])), "ego length and width"),
        (dict(others=np.zeros((3, 4))), "others must have shape"),
        (dict(route=np.zeros((3, 3))), "route must have shape"),
        (dict(stop_lines=np.zeros((1, 2, 2))), "given together"),
        (dict(stop_lines=np.zeros((1, 2, 2)), stop_states=np.array([3])), "stop_states must be"),
        (dict(stop_lines=np.zeros((2, 2, 2)), stop_states=np.array([0])), "stop_states must have"),
        (dict(stop_lines=np.zeros((1, 2, 3)), stop_states=np.array([0])), "stop_lines must have"),
    ],
)
def test_bad_render_input(rig, kwargs, message):
    arguments = dict(ego=EGO, others=NO_VEHICLES, route=NO_ROUTE) | kwargs
    with pytest.raises(ValueError, match=message):
        rig.render(**arguments)


def test_bad_config_and_network(network):
    with pytest.raises(ValueError, match="env.sensors.image_sise"):
        SensorRig(network, {"image_sise": 32})
    with pytest.raises(ValueError, match="ego_offset_m"):
        SensorRig(network, {"ego_offset_m": 40.0})
    with pytest.raises(ValueError, match="no lanes"):
        SensorRig(RoadNetwork())
    with pytest.raises(TypeError, match="RoadNetwork"):
        SensorRig({"a": 1})
