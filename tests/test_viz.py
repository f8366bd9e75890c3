"""Tests for frame grids, strips, videos and learning-curve plots."""

import warnings

import imageio.v2 as imageio
import numpy as np
import pytest

from jax_interp_drive.viz import (
    failure_strip,
    frame_grid,
    plot_learning_curves,
    prediction_strip,
    save_png,
    side_by_side,
    to_uint8,
    write_mp4,
)

NAMES = ("camera", "lidar", "birdeye")
S = 4  # panel size


def constant_frames(values, names=NAMES, size=S):
    """name -> (N, size, size, 3) uint8 where frame i of name k is filled with values[i][k]."""
    return {
        name: np.stack([np.full((size, size, 3), row[k], np.uint8) for row in values]) for k, name in enumerate(names)
    }


def test_frame_grid_panel_placement():
    true = constant_frames([[10 * i + k + 1 for k in range(3)] for i in range(5)])
    decoded = {  # float decoder outputs in [0, 1]
        name: (100 + 10 * np.arange(5)[:, None, None, None] + k + np.zeros((5, S, S, 3))) / 255.0
        for k, name in enumerate(NAMES)
    }
    grid = frame_grid(true, decoded, blocks_per_row=2, pad=1)
    block_h, block_w, gap = 2 * S + 1, 3 * S + 2, 3
    assert grid.dtype == np.uint8 and grid.shape == (3 * block_h + 2 * gap, 2 * block_w + gap, 3)
    for i in range(5):
        top, left = (i // 2) * (block_h + gap), (i % 2) * (block_w + gap)
        for k in range(3):
            x = left + k * (S + 1)
            np.testing.assert_array_equal(grid[top : top + S, x : x + S], 10 * i + k + 1)
            np.testing.assert_array_equal(grid[top + S + 1 : top + 2 * S + 1, x : x + S], 100 + 10 * i + k)
        assert np.all(grid[top + S, left : left + block_w] == 255)  # pad row between true and decoded
    blank_top, blank_left = 2 * (block_h + gap), block_w + gap  # sixth slot is empty
    assert np.all(grid[blank_top:, blank_left:] == 255)


def test_frame_grid_subset_of_names_and_single_row():
    true = constant_frames([[7]], names=("birdeye",))
    decoded = constant_frames([[9]], names=("birdeye",))
    grid = frame_grid(true, decoded, names=("birdeye",), pad=0)
    assert grid.shape == (2 * S, S, 3)
    np.testing.assert_array_equal(grid[:S], 7)
    np.testing.assert_array_equal(grid[S:], 9)


def test_side_by_side_layout():
    true = constant_frames([[1, 2, 3], [4, 5, 6]])
    decoded = constant_frames([[11, 12, 13], [14, 15, 16]])
    frames = side_by_side(true, decoded, pad=1)
    group_w = 3 * S + 2
    assert frames.shape == (2, S, 2 * group_w + 3, 3) and frames.dtype == np.uint8
    for i in range(2):
        for k in range(3):
            np.testing.assert_array_equal(frames[i, :, k * (S + 1) : k * (S + 1) + S], 3 * i + k + 1)
            x = group_w + 3 + k * (S + 1)
            np.testing.assert_array_equal(frames[i, :, x : x + S], 11 + 3 * i + k)
        assert np.all(frames[i, :, group_w : group_w + 3] == 255)


def test_prediction_strip_layout():
    names = ("camera", "birdeye")
    actual = constant_frames([[10 * t + k for k in range(2)] for t in range(3)], names=names)
    predicted = constant_frames([[50 + 10 * t + k for k in range(2)] for t in range(3)], names=names)
    strip = prediction_strip(actual, predicted, names=names, pad=1)
    pair_h = 2 * S + 1
    assert strip.shape == (2 * pair_h + 3, 3 * S + 2, 3)
    for k in range(2):
        top = k * (pair_h + 3)
        for t in range(3):
            x = t * (S + 1)
            np.testing.assert_array_equal(strip[top : top + S, x : x + S], 10 * t + k)
            np.testing.assert_array_equal(strip[top + S + 1 : top + pair_h, x : x + S], 50 + 10 * t + k)


def test_failure_strip_keeps_last_frames():
    true = constant_frames([[t, t, t] for t in range(5)])
    decoded = constant_frames([[100 + t] * 3 for t in range(5)])
    strip = failure_strip(true, decoded, last_k=2, pad=1)
    assert strip.shape == (3 * (2 * S + 1) + 2 * 3, 2 * S + 1, 3)
    np.testing.assert_array_equal(strip[:S, :S], 3)  # first column is frame T-2
    np.testing.assert_array_equal(strip[:S, S + 1 :], 4)
    np.testing.assert_array_equal(strip[S + 1 : 2 * S + 1, :S], 103)
    assert failure_strip(true, decoded, last_k=50).shape[1] == 5 * S + 4 * 2  # shorter episode: all frames


def test_to_uint8_conversion_and_errors():
    floats = np.array([-0.2, 0.0, 0.5, 1.0, 1.3])
    np.testing.assert_array_equal(to_uint8("x", floats), [0, 0, 128, 255, 255])
    with pytest.raises(ValueError, match="'x' contain NaN"):
        to_uint8("x", np.array([np.nan]))
    with pytest.raises(ValueError, match="uint8 or float"):
        to_uint8("x", np.array([1, 2], np.int32))


def test_mismatched_inputs_raise():
    true = constant_frames([[1, 2, 3]])
    with pytest.raises(ValueError, match=r"decoded frames lack \['birdeye'\]"):
        frame_grid(true, {name: true[name] for name in ("camera", "lidar")})
    small = dict(true, lidar=np.zeros((1, 2, 2, 3), np.uint8))
    with pytest.raises(ValueError, match="true frames 'lidar' have shape"):
        frame_grid(small, true)
    with pytest.raises(ValueError, match=r"must be \(N>=1, H, W, 3\)"):
        frame_grid({name: value[0] for name, value in true.items()}, true)


def test_save_png_roundtrip(tmp_path):
    image = np.random.default_rng(0).integers(0, 256, (9, 7, 3), dtype=np.uint8)
    path = save_png(tmp_path / "sub" / "grid.png", image)
    np.testing.assert_array_equal(imageio.imread(path), image)
    with pytest.raises(ValueError, match="uint8"):
        save_png(tmp_path / "bad.png", image.astype(np.float32))


def test_write_mp4_frame_count_and_content(tmp_path):
    levels = np.linspace(30, 220, 7).astype(np.uint8)
    frames = np.stack([np.full((31, 30, 3), level, np.uint8) for level in levels])  # odd height
    path = write_mp4(tmp_path / "episode.mp4", frames, fps=10)
    with imageio.get_reader(path, format="FFMPEG") as reader:
        decoded = np.stack(list(reader.iter_data()))
        assert reader.get_meta_data()["fps"] == 10
    assert decoded.shape == (7, 32, 30, 3)
    np.testing.assert_allclose(decoded[:, :31].mean(axis=(1, 2, 3)), levels, atol=4)
    with pytest.raises(ValueError, match="uint8"):
        write_mp4(tmp_path / "bad.mp4", frames.astype(np.float32), fps=10)


def test_write_mp4_after_jax_started_warns_nothing(tmp_path):
    """ffmpeg is started from a process whose JAX runtime is up (as in the training loop's
    evaluations); JAX's at-fork RuntimeWarning must not reach the user's console."""
    import jax.numpy as jnp

    float(jnp.ones(3).sum())  # the runtime and its threads are up
    frames = np.zeros((2, 8, 8, 3), np.uint8)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        write_mp4(tmp_path / "episode.mp4", frames, fps=10)
    assert [str(w.message) for w in caught] == []


def test_plot_learning_curves(tmp_path):
    steps = np.array([0, 1000, 2000, 3000])
    returns_a = np.array([[0.0, 1.0, 2.0, 3.0], [2.0, 3.0, 4.0, 5.0]])
    curves = {"latent SAC": (steps, returns_a), "DQN": (steps, np.zeros((3, 4)))}
    figure = plot_learning_curves(curves, tmp_path / "plots" / "returns.png")
    axes = figure.axes[0]
    assert len(axes.lines) == 2 and len(axes.collections) == 2  # one mean line + one band per method
    np.testing.assert_allclose(axes.lines[0].get_ydata(), [1.0, 2.0, 3.0, 4.0])
    assert [text.get_text() for text in axes.get_legend().get_texts()] == ["latent SAC (n=2)", "DQN (n=3)"]
    for suffix in (".png", ".svg"):
        path = tmp_path / "plots" / f"returns{suffix}"
        assert path.exists() and path.stat().st_size > 1000
    assert "<svg" in (tmp_path / "plots" / "returns.svg").read_text()
    with pytest.raises(ValueError, match="'bad': need steps"):
        plot_learning_curves({"bad": (steps, np.zeros(4))}, tmp_path / "bad")
