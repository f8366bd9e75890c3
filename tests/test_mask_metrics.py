"""Per-class mask metrics against hand-made masks with hand-computed IoU and recall."""

import jax.numpy as jnp
import ml_collections
import numpy as np
import pytest

from jax_interp_drive import mask_metrics as mm
from jax_interp_drive.envs import sensors

ROAD, VEHICLE, EGO = (np.array(c, np.uint8) for c in (
    sensors.BIRDEYE_ROAD_RGB, sensors.BIRDEYE_VEHICLE_RGB, sensors.BIRDEYE_EGO_RGB))


def geometry(size=8, view_m=8.0, ego_offset_m=2.0):
    return ml_collections.ConfigDict(dict(image_size=size, view_m=view_m, ego_offset_m=ego_offset_m))


def test_every_drawn_colour_is_its_class_in_numpy_and_jax():
    colours, labels = mm.palette(4)
    image = (colours[None] * 255).round().astype(np.uint8)             # (1, P, 3)
    assert mm.pixel_classes(mm.unit_mask(image))[0].tolist() == labels.tolist()
    assert np.asarray(mm.pixel_classes(jnp.asarray(mm.unit_mask(image)), xp=jnp))[0].tolist() == labels.tolist()
    names = [mm.CLASSES[k] for k in labels]
    assert names.count("vehicle") == 4 and names.count("stop_line") == 3    # trail greens, signal states
    # the darker greens of sensors.SensorRig's history frames (history_frames=4): 64, 128, 191
    assert sorted(round(c[1] * 255) for c, k in zip(colours, labels) if mm.CLASSES[k] == "vehicle") == [64, 128, 191, 255]


def test_a_mixed_pixel_takes_the_nearer_colour():
    mix = lambda w: (w * VEHICLE + (1 - w) * ROAD)[None, None] / 255.0  # noqa: E731
    assert mm.CLASSES[int(mm.pixel_classes(mix(0.6))[0, 0])] == "vehicle"
    assert mm.CLASSES[int(mm.pixel_classes(mix(0.4))[0, 0])] == "road"
    decoded = np.array([[[1.3, -0.2, 0.1]]], np.float32)               # out of range: clipped
    assert mm.CLASSES[int(mm.pixel_classes(mm.unit_mask(decoded))[0, 0])] == "ego"
    with pytest.raises(ValueError, match="3 channels"):
        mm.pixel_classes(np.zeros((4, 4, 1)))


@pytest.mark.parametrize("xp", [np, jnp])
def test_a_grey_edge_or_blur_is_never_a_vehicle(xp):
    # the road (110) blended with the off-road (0) at a road edge, as the sensors draw it, lies
    # nearer the darkest trail green (0, 64, 0) than any grey; decoded masks blur to such greys
    edge = np.array([[[55, 55, 55], [28, 28, 28], [83, 83, 83], [0, 64, 64]]], np.uint8)
    blur = np.array([[[0.2, 0.22, 0.2], [0.1, 0.12, 0.11]]], np.float32)
    for image in (mm.unit_mask(edge), blur):
        labels = np.asarray(mm.pixel_classes(xp.asarray(image), xp=xp))
        assert not np.any(labels == mm.VEHICLE), [mm.CLASSES[k] for k in labels[0]]
    trails = np.array([[[0, 64, 0], [0, 128, 0], [0, 191, 0], [0, 255, 0], [20, 96, 20]]], np.uint8)
    assert np.all(np.asarray(mm.pixel_classes(xp.asarray(mm.unit_mask(trails)), xp=xp)) == mm.VEHICLE)


def test_ahead_region_follows_the_view_geometry():
    # 1 m/px, ego centre 2 m above the bottom: row i's centre is 5.5 - i m ahead, column j's
    # centre j - 3.5 m to the right.
    region = mm.ahead_region(geometry(), ahead_m=3.0, half_width_m=1.5)
    rows, cols = np.nonzero(region)
    assert sorted(set(rows.tolist())) == [3, 4, 5] and sorted(set(cols.tolist())) == [2, 3, 4, 5]
    assert region.sum() == 12
    assert mm.ego_pixel(geometry()) == (6.0, 4.0)


def hand_made_frames():
    """Two 8x8 frames. Frame 0: true vehicle 2x2 at rows 3-4, cols 3-4, decoded shifted one column
    right; ego 1x2 at row 6 in both. Frame 1: no true vehicle, one decoded vehicle pixel."""
    true = np.broadcast_to(ROAD, (2, 8, 8, 3)).copy()
    decoded = true.copy()
    true[0, 3:5, 3:5] = VEHICLE
    decoded[0, 3:5, 4:6] = VEHICLE
    true[:, 6, 3:5] = decoded[:, 6, 3:5] = EGO
    decoded[1, 0, 0] = VEHICLE
    return true, decoded


def test_class_metrics_against_hand_computed_values():
    true, decoded = hand_made_frames()
    t, d = (mm.pixel_classes(mm.unit_mask(x)) for x in (true, decoded))
    counts = mm.frame_counts(t, d, mm.ahead_region(geometry(), ahead_m=3.0, half_width_m=1.5))
    assert counts.shape == (2, len(mm.REPORTED), 3) and counts.dtype == np.int64
    vehicle = counts[:, mm.REPORTED.index("vehicle")]
    assert vehicle.tolist() == [[2, 4, 4], [0, 0, 1]]
    metrics = mm.class_metrics(counts)
    # vehicles: frame 0 only (frame 1's false pixel is not counted): I=2, T=4, D=4
    assert metrics["mask_iou/vehicle"] == pytest.approx(2 / 6)
    assert metrics["mask_recall/vehicle"] == pytest.approx(0.5)
    assert metrics["mask_frames/vehicle"] == 1.0
    # road: frame 0 true 64-4-2=58, decoded 58, both 56; frame 1 true 62, decoded 61, both 61
    assert metrics["mask_iou/road"] == pytest.approx((56 + 61) / ((58 + 58 - 56) + (62 + 61 - 61)))
    assert metrics["mask_recall/road"] == pytest.approx((56 + 61) / (58 + 62))
    assert metrics["mask_iou/ego"] == 1.0 and metrics["mask_frames/ego"] == 2.0
    # ahead (rows 3-5, cols 2-5): true vehicle pixels (3-4, 3-4) all inside, decoded (3-4, 4-5)
    assert counts[0, mm.REPORTED.index("vehicle_ahead")].tolist() == [2, 4, 4]
    assert "mask_iou/route" not in metrics and metrics["mask_frames/route"] == 0.0


def test_collision_frames_take_the_vehicle_nearest_the_ego():
    true, decoded = hand_made_frames()
    true[0, 0, 7] = VEHICLE                       # a second, far vehicle
    decoded[0] = ROAD
    decoded[0, 0, 7] = VEHICLE                    # only the far one decoded
    t, d = (mm.pixel_classes(mm.unit_mask(x)) for x in (true, decoded))
    in_view, seen, drawn = mm.collision_frames(t, d, geometry())
    assert in_view.tolist() == [True, False] and seen.tolist() == drawn.tolist() == [False, False]
    _, seen, drawn = mm.collision_frames(t, mm.pixel_classes(mm.unit_mask(hand_made_frames()[1])), geometry())
    assert seen.tolist() == [True, False] and drawn.tolist() == [True, False]     # local IoU 2 / 6
    haze = hand_made_frames()[1]
    haze[0] = VEHICLE                             # vehicle everywhere: its 4 pixels among 64
    _, seen, drawn = mm.collision_frames(t, mm.pixel_classes(mm.unit_mask(haze)), geometry())
    assert seen.tolist() == [True, False] and drawn.tolist() == [False, False]
    # collisions: seen 5 frames before impact only (too early), seen and drawn at impact, never in
    # view, in view for the last 3 frames after a gap; in view without a break: 5, 2, 0 and 3 frames
    marks = [(np.ones(5, bool), np.array([1, 0, 0, 0, 0], bool), np.array([1, 0, 0, 0, 0], bool)),
             (np.ones(2, bool), np.array([0, 1], bool), np.array([0, 1], bool)),
             (np.zeros(6, bool), np.zeros(6, bool), np.zeros(6, bool)),
             (np.array([1, 0, 1, 1, 1], bool), np.zeros(5, bool), np.zeros(5, bool))]
    assert mm.collision_metrics(marks) == {"collision_vehicle_in_view_rate": 3 / 4,
                                           "collision_vehicle_decoded_rate": 1 / 4,
                                           "collision_vehicle_drawn_rate": 1 / 4, "collisions": 4.0,
                                           "collision_vehicle_view_frames": 10 / 4}
    assert mm.collision_metrics([]) == {}


def test_e_per_class_against_hand_computed_errors_and_e_itself():
    from jax_interp_drive import evaluation

    true = np.zeros((2, 2, 3), np.uint8)               # off-road
    true[0, 0], true[0, 1], true[1, 0] = VEHICLE, VEHICLE, ROAD
    decoded = true.astype(np.float32) / 255.0
    decoded[0, 0] = 0.0                                 # a vehicle pixel lost: error (0 + 1 + 0) / 3
    decoded[1, 1] = [0.3, 0.0, 0.0]                     # off-road off by 0.3 in one channel: 0.1
    labels = mm.pixel_classes(mm.unit_mask(true))
    sums = mm.class_error_sums(labels, true, decoded)   # (K, 2)
    assert sums.shape == (len(mm.CLASSES), 2) and sums.dtype == np.float64
    metrics = mm.class_error_metrics(np.stack([sums, sums]))
    assert metrics == pytest.approx({"mask_error/vehicle": (1 / 3) / 2, "mask_error/road": 0.0,
                                     "mask_error/offroad": 0.1})
    # pooled over every class, the sums give e
    assert sums[:, 0].sum() / sums[:, 1].sum() == pytest.approx(float(evaluation.mask_error(decoded, true)))
    with pytest.raises(ValueError, match="shapes differ"):
        mm.class_error_sums(labels, true, decoded[:1])


def test_evaluation_summary_keeps_the_class_metrics_and_collision_share():
    from jax_interp_drive import evaluation

    true, decoded = hand_made_frames()
    t, d = (mm.pixel_classes(mm.unit_mask(x)) for x in (true, decoded))
    counts = mm.frame_counts(t, d, mm.ahead_region(geometry(), ahead_m=3.0, half_width_m=1.5))
    episodes = [evaluation.Episode(0.0, 0.0, 2, collision, False, 0.5, [0.1, 0.2], {}, {}, [], [])
                for collision in (True, False)]
    episodes[0].mask_counts = list(counts)
    episodes[1].mask_class_errors = list(mm.class_error_sums(t, true, decoded))
    episodes[0].collision_marks = mm.collision_frames(t, d, geometry())
    summary = evaluation.summarize(episodes)
    assert summary["mask_iou/vehicle"] == pytest.approx(2 / 6) and summary["mask_recall/vehicle_ahead"] == 0.5
    assert summary["collision_vehicle_decoded_rate"] == summary["collision_vehicle_drawn_rate"] == 1.0
    assert summary["collisions"] == 1.0
    errors = mm.class_error_metrics(mm.class_error_sums(t, true, decoded))
    assert errors and all(summary[name] == value for name, value in errors.items())
    assert mm.collision_frames(t, d, geometry())[1].tolist() == [True, False]


def test_collision_strip_labels_each_frame_with_its_mark():
    from jax_interp_drive import viz

    assert viz.vehicle_marks([True, True, True, False], [True, True, False, False], [True, False, False, False]) == [
        "car drawn", "car hazed", "car MISSED", "no car"]
    frames = {"birdeye": np.zeros((3, 8, 8, 3), np.uint8)}
    marked = viz.failure_strip(frames, frames, 2, ["birdeye"], title="t", times=["a", "b", "c"],
                               marks=viz.vehicle_marks([True] * 3, [False] * 3, [False] * 3))
    plain = viz.failure_strip(frames, frames, 2, ["birdeye"], title="t", times=["a", "b", "c"])
    assert marked.shape == plain.shape and not np.array_equal(marked, plain)
    with pytest.raises(ValueError, match="marks need one time label each"):
        viz.failure_strip(frames, frames, 2, ["birdeye"], title="t", times=["a", "b", "c"], marks=["x"])
