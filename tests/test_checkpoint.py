"""Tests for Orbax checkpoints of agent pytree + host state."""

import json
import shutil
from pathlib import Path

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np
import optax
import orbax.checkpoint as ocp
import pytest

from jax_interp_drive import checkpoint
from jax_interp_drive.checkpoint import Checkpointer, CheckpointError
from jax_interp_drive.replay import SequenceReplay


class TinyAgent(flax.struct.PyTreeNode):
    params: dict
    opt_state: optax.OptState
    step: jax.Array


def make_agent(seed: int, hidden: int = 4) -> TinyAgent:
    key_kernel, key_bias = jax.random.split(jax.random.key(seed))
    params = {
        "dense": {"kernel": jax.random.normal(key_kernel, (3, hidden)), "bias": jax.random.normal(key_bias, (hidden,))},
        "log_alpha": jnp.zeros(()),
    }
    optimizer = optax.adam(1e-3)
    opt_state = optimizer.init(params)
    grads = jax.tree.map(jnp.ones_like, params)
    _, opt_state = optimizer.update(grads, opt_state, params)  # non-trivial moments and count
    return TinyAgent(params=params, opt_state=opt_state, step=jnp.asarray(seed, jnp.int32))


def make_host_state(seed: int) -> dict:
    replay = SequenceReplay(12, 3, {"camera": (2, 2, 3)}, action_dim=2, seed=seed)
    rng = np.random.default_rng(seed)
    for t in range(8):
        replay.add(
            {
                "camera": rng.integers(0, 256, (2, 2, 3), dtype=np.uint8),
                "action": np.zeros(2, np.float32) if t == 0 else rng.normal(size=2).astype(np.float32),
                "reward": np.float32(0.0 if t == 0 else t),
                "is_first": t == 0,
                "is_terminal": False,
                "is_truncated": False,
            }
        )
    env_rng = np.random.default_rng(seed + 1)
    env_rng.random(3)
    return {
        "replay": replay.state_dict(),
        "env_rng": json.dumps(env_rng.bit_generator.state),
        "counters": {"env_steps": 1234, "episodes": np.int64(7), "best_return": float("nan")},
        "config": json.dumps({"agent": {"lr": 1e-4}}),
        "empty": np.zeros((0, 3), np.float32),
    }


def assert_trees_equal(expected, got):
    assert jax.tree.structure(expected) == jax.tree.structure(got)
    for a, b in zip(jax.tree.leaves(expected), jax.tree.leaves(got), strict=True):
        assert type(a) is type(b) or (isinstance(a, jax.Array) and isinstance(b, jax.Array))
        assert np.asarray(a).dtype == np.asarray(b).dtype
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_roundtrip_is_identical(tmp_path):
    agent, host = make_agent(1), make_host_state(1)
    with Checkpointer(tmp_path / "ckpt") as checkpointer:
        assert checkpointer.latest_step() is None
        checkpointer.save(100, agent, host)
        assert checkpointer.latest_step() == 100
        step, restored_agent, restored_host = checkpointer.restore(make_agent(2))
    assert step == 100
    assert_trees_equal(agent, restored_agent)
    assert isinstance(restored_agent.params["dense"]["kernel"], jax.Array)
    assert restored_host["counters"]["env_steps"] == 1234 and isinstance(restored_host["counters"]["env_steps"], int)
    assert restored_host["counters"]["episodes"] == 7 and isinstance(restored_host["counters"]["episodes"], np.int64)
    assert np.isnan(restored_host["counters"]["best_return"])
    assert restored_host["config"] == host["config"] and restored_host["env_rng"] == host["env_rng"]
    assert restored_host["empty"].shape == (0, 3) and restored_host["empty"].dtype == np.float32
    for key, value in host["replay"].items():
        if key != "data":
            assert restored_host["replay"][key] == value
    for key, value in host["replay"]["data"].items():
        np.testing.assert_array_equal(restored_host["replay"]["data"][key], value)
        assert restored_host["replay"]["data"][key].dtype == value.dtype
    # the restored replay and env rng continue exactly as the originals
    original, resumed = (SequenceReplay(12, 3, {"camera": (2, 2, 3)}, 2, seed=s) for s in (0, 99))
    original.load_state_dict(host["replay"])
    resumed.load_state_dict(restored_host["replay"])
    np.testing.assert_array_equal(original.sample(5)["camera"], resumed.sample(5)["camera"])
    env_rng = np.random.default_rng()
    env_rng.bit_generator.state = json.loads(restored_host["env_rng"])
    expected_rng = np.random.default_rng()
    expected_rng.bit_generator.state = json.loads(host["env_rng"])
    assert env_rng.random() == expected_rng.random()


def test_abstract_template_from_eval_shape(tmp_path):
    agent = make_agent(3)
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(5, agent, {"note": "x"})
        _, restored, host = checkpointer.restore(jax.eval_shape(lambda: make_agent(0)))
    assert_trees_equal(agent, restored)
    assert host == {"note": "x"}


def test_max_to_keep_and_step_selection(tmp_path):
    with Checkpointer(tmp_path, max_to_keep=3) as checkpointer:
        for step in (10, 20, 30, 40):
            checkpointer.save(step, make_agent(step), {"step": step})
        assert checkpointer.all_steps() == [20, 30, 40]
        step, agent, host = checkpointer.restore(make_agent(0), step=30)
        assert step == 30 and host == {"step": 30} and int(agent.step) == 30
        with pytest.raises(CheckpointError, match=r"no checkpoint for step 10 .*\[20, 30, 40\]"):
            checkpointer.restore(make_agent(0), step=10)
        with pytest.raises(ValueError, match="step 40 >= 40 already exists"):
            checkpointer.save(40, make_agent(1), {})
        with pytest.raises(ValueError, match="step 40 >= 35 already exists"):
            checkpointer.save(35, make_agent(1), {})


def test_reopened_directory_sees_checkpoints(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(7, make_agent(7), {"a": np.arange(3)})
    with Checkpointer(tmp_path) as reopened:
        step, agent, host = reopened.restore(make_agent(0))
    assert step == 7 and int(agent.step) == 7
    np.testing.assert_array_equal(host["a"], np.arange(3))


def test_no_checkpoint_error(tmp_path):
    with Checkpointer(tmp_path) as checkpointer, pytest.raises(CheckpointError, match="no checkpoint found"):
        checkpointer.restore(make_agent(0))


def test_mismatched_template_names_leaf(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1, hidden=4), {})
        with pytest.raises(CheckpointError, match=r"\.params\['dense'\]\['bias'\] is float32\[4\] .* float32\[8\]"):
            checkpointer.restore(make_agent(0, hidden=8))
        wrong_dtype = make_agent(0).replace(step=jnp.asarray(0.0, jnp.float32))
        with pytest.raises(CheckpointError, match=r"leaf \.step is int32\[\] .* float32\[\]"):
            checkpointer.restore(wrong_dtype)
        extra = make_agent(0)
        extra = extra.replace(params={**extra.params, "extra": jnp.zeros(2)})
        with pytest.raises(CheckpointError, match=r"another tree structure.*\.params\['extra'\]"):
            checkpointer.restore(extra)


def _step_dir(directory: Path, step: int) -> Path:
    return directory / str(step)


def _data_files(directory: Path) -> list[Path]:
    """The array chunk files of an orbax item (every copy under its ``d/`` folders)."""
    return [path for path in directory.rglob("*") if path.is_file() and path.parent.name == "d"]


def test_corrupt_data_file_raises(tmp_path):
    host = {"big": np.random.default_rng(0).normal(size=(64, 64)).astype(np.float32)}
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), host)
        for data_file in _data_files(_step_dir(tmp_path, 1) / "host"):
            raw = bytearray(data_file.read_bytes())
            for offset in range(len(raw) // 3, len(raw) // 3 + 64):
                raw[offset] ^= 0xFF
            data_file.write_bytes(bytes(raw))
        with pytest.raises(CheckpointError, match="checkpoint step 1 .*(corrupt|truncated)"):
            checkpointer.restore(make_agent(0))


def test_truncated_checkpoint_raises(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), {"big": np.random.default_rng(0).normal(size=1000)})
        for data_file in _data_files(_step_dir(tmp_path, 1) / "host"):
            data_file.write_bytes(data_file.read_bytes()[: data_file.stat().st_size // 2])
        with pytest.raises(CheckpointError, match="corrupt or truncated"):
            checkpointer.restore(make_agent(0))


def test_corrupt_manifest_raises(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), {})
        manifest_file = _step_dir(tmp_path, 1) / "manifest" / "metadata"
        manifest_file.write_text(manifest_file.read_text()[:40])
        with pytest.raises(CheckpointError, match="cannot read its manifest"):
            checkpointer.restore(make_agent(0))


def test_interrupted_save_keeps_previous_checkpoint(tmp_path, monkeypatch):
    agent, host = make_agent(1), make_host_state(1)
    with Checkpointer(tmp_path, max_to_keep=1) as checkpointer:
        checkpointer.save(1, agent, host)

        def interrupted_finalize(*args, **kwargs):
            raise KeyboardInterrupt  # Ctrl-C after the data is written, before the rename

        monkeypatch.setattr(ocp.path.atomicity.AtomicRenameTemporaryPath, "finalize", interrupted_finalize)
        with pytest.raises(KeyboardInterrupt):
            checkpointer.save(2, make_agent(2), make_host_state(2))
        monkeypatch.undo()
    assert any(".orbax-checkpoint-tmp" in path.name for path in tmp_path.iterdir())
    with Checkpointer(tmp_path, max_to_keep=1) as reopened:
        assert reopened.all_steps() == [1]
        step, restored_agent, restored_host = reopened.restore(make_agent(0))
        assert step == 1
        assert_trees_equal(agent, restored_agent)
        np.testing.assert_array_equal(restored_host["replay"]["data"]["camera"], host["replay"]["data"]["camera"])
        reopened.save(2, make_agent(2), {})  # the step can be written again after the failure
        assert reopened.all_steps() == [2]
    assert not any(".orbax-checkpoint-tmp" in path.name for path in tmp_path.iterdir())


def test_half_written_tmp_dir_is_ignored(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), {"x": np.arange(10)})
    partial = tmp_path / "2.orbax-checkpoint-tmp-1700000000"
    shutil.copytree(_step_dir(tmp_path, 1), partial)
    for data_file in _data_files(partial):
        data_file.write_bytes(data_file.read_bytes()[:10])
    with Checkpointer(tmp_path) as reopened:
        assert reopened.latest_step() == 1
        step, agent, host = reopened.restore(make_agent(0))
    assert step == 1 and int(agent.step) == 1
    np.testing.assert_array_equal(host["x"], np.arange(10))


def test_bad_host_state_names_path(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        with pytest.raises(ValueError, match=r"host_state\['counters'\]\['history'\] is a list"):
            checkpointer.save(1, make_agent(1), {"counters": {"history": [1, 2]}})
        with pytest.raises(ValueError, match="non-negative int"):
            checkpointer.save(-1, make_agent(1), {})
        with pytest.raises(ValueError, match=r"leaf \['key'\] is a typed PRNG key"):
            checkpointer.save(1, {"key": jax.random.key(0)}, {})
        assert checkpointer.latest_step() is None


def test_checksum_mismatch_raises(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), {"replay": {"big": np.arange(50.0)}})
        manifest_file = _step_dir(tmp_path, 1) / "manifest" / "metadata"
        manifest = json.loads(manifest_file.read_text())
        manifest["host"]["dict"]["replay"]["dict"]["big"]["crc32"] ^= 1  # stands in for silent bit rot
        manifest_file.write_text(json.dumps(manifest))
        with pytest.raises(CheckpointError, match=r"host_state\['replay'\]\['big'\] fails its checksum"):
            checkpointer.restore(make_agent(0))


def _flip_checksum(directory: Path, step: int) -> None:
    manifest_file = _step_dir(directory, step) / "manifest" / "metadata"
    manifest = json.loads(manifest_file.read_text())
    manifest["agent"][0]["crc32"] ^= 1
    manifest_file.write_text(json.dumps(manifest))


def test_latest_falls_back_to_the_newest_valid_checkpoint(tmp_path, capsys):
    directory = tmp_path / "checkpoints"
    with Checkpointer(directory) as checkpointer:
        for step in (1, 2, 3):
            checkpointer.save(step, make_agent(step), {"step": step})
        _flip_checksum(directory, 3)
        step, agent, host = checkpointer.restore(make_agent(0))
        assert step == 2 and host == {"step": 2} and int(agent.step) == 2
        warning = capsys.readouterr().err.strip().splitlines()
        assert len(warning) == 1 and "skipped corrupt checkpoint step 3" in warning[0]
        assert "fails its checksum" in warning[0] and "restored step 2" in warning[0]
        assert checkpointer.all_steps() == [1, 2] and (tmp_path / "checkpoints_corrupt" / "3").is_dir()
        checkpointer.save(3, make_agent(3), {"step": 3})      # the skipped step can be written again
        assert checkpointer.restore(make_agent(0))[0] == 3
        with pytest.raises(CheckpointError, match="mismatch|another tree structure"):
            checkpointer.restore({"other": jnp.zeros(2)})   # a template mismatch is never skipped
        assert checkpointer.all_steps() == [1, 2, 3]


def test_no_valid_checkpoint_raises_and_moves_nothing(tmp_path):
    with Checkpointer(tmp_path) as checkpointer:
        for step in (1, 2):
            checkpointer.save(step, make_agent(step), {})
            _flip_checksum(tmp_path, step)
        with pytest.raises(CheckpointError, match=r"no valid checkpoint .*\[1, 2\].*step 2 .*checksum"):
            checkpointer.restore(make_agent(0))
        assert checkpointer.all_steps() == [1, 2]


def test_plain_orbax_restores_the_agent_by_name(tmp_path):
    agent = make_agent(4)
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(3, agent, make_host_state(4))
    named = ocp.StandardCheckpointer().restore(_step_dir(tmp_path, 3) / "agent")
    np.testing.assert_array_equal(named["params"]["dense"]["kernel"], agent.params["dense"]["kernel"])
    np.testing.assert_array_equal(named["opt_state"]["0"]["mu"]["dense"]["bias"], agent.opt_state[0].mu["dense"]["bias"])
    assert int(named["opt_state"]["0"]["count"]) == 1 and int(named["step"]) == 4
    assert not any(key.startswith("leaf_") for key in named)


def test_agent_alone_from_a_read_only_directory_with_a_template_from_info(tmp_path):
    agent = make_agent(5, hidden=6)
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(9, agent, make_host_state(5), info={"hidden": 6})
    before = sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*"))
    with Checkpointer(tmp_path, read_only=True) as reader:
        step, restored, host = reader.restore(lambda info: make_agent(0, hidden=info["hidden"]), host=False)
        with pytest.raises(ValueError, match="read-only"):
            reader.save(10, agent, {})
    assert step == 9 and host == {}
    assert_trees_equal(agent, restored)
    assert sorted((str(p), p.stat().st_mtime_ns) for p in tmp_path.rglob("*")) == before   # nothing written
    with pytest.raises(CheckpointError, match="no checkpoint directory"):
        Checkpointer(tmp_path / "absent", read_only=True)
    assert not (tmp_path / "absent").exists()


def test_another_format_is_refused_by_name_and_never_skipped(tmp_path, monkeypatch):
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(1, make_agent(1), {})
    monkeypatch.setattr(checkpoint, "FORMAT_VERSION", 1)
    with Checkpointer(tmp_path) as checkpointer:
        checkpointer.save(2, make_agent(2), {})
    monkeypatch.undo()
    with Checkpointer(tmp_path) as checkpointer:
        with pytest.raises(CheckpointError) as error:
            checkpointer.restore(make_agent(0))                   # the newest is not skipped
        assert checkpointer.all_steps() == [1, 2]
    message = str(error.value)
    assert "checkpoint format 1, this code reads format 2 only" in message and "\n" not in message
