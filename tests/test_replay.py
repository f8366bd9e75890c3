"""Tests for the host-side sequence replay and its per-actor shards."""

import copy

import numpy as np
import pytest

from jax_interp_drive.replay import SIDE_FIELDS, ActorReplay, SequenceReplay, default_config

SPEC = {"camera": (2, 2, 3), "lidar": (2, 2, 3)}


def make_step(step_id: int, episode_id: int, is_first: bool, is_terminal=False, is_truncated=False):
    """A step whose camera pixels encode its insertion id and episode id (base 256)."""
    camera = np.zeros((2, 2, 3), np.uint8)
    camera[0, 0] = [step_id % 256, (step_id // 256) % 256, step_id // 65536]
    camera[0, 1] = [episode_id % 256, episode_id // 256, 0]
    action = np.zeros(2, np.float32) if is_first else np.array([step_id, -step_id], np.float32)
    return {
        "camera": camera,
        "lidar": np.full((2, 2, 3), step_id % 256, np.uint8),
        "action": action,
        "reward": np.float32(0.0 if is_first else 0.5 * step_id),
        "is_first": is_first,
        "is_terminal": is_terminal,
        "is_truncated": is_truncated,
    }


def decode_ids(camera):
    """(..., 2, 2, 3) uint8 -> step ids (...), episode ids (...)."""
    pixels = camera.astype(np.int64)
    step_ids = pixels[..., 0, 0, 0] + 256 * pixels[..., 0, 0, 1] + 65536 * pixels[..., 0, 0, 2]
    episode_ids = pixels[..., 0, 1, 0] + 256 * pixels[..., 0, 1, 1]
    return step_ids, episode_ids


def fill_episodes(replay, num_steps, seed=0):
    """Adds episodes of random length (1..9 steps) ending terminal or truncated; returns count."""
    rng = np.random.default_rng(seed)
    step_id, episode_id = 0, 0
    while step_id < num_steps:
        length = int(rng.integers(1, 10))
        for t in range(length):
            last = t == length - 1
            terminal = last and bool(rng.integers(2))
            replay.add(make_step(step_id, episode_id, t == 0, terminal, last and not terminal))
            step_id += 1
        episode_id += 1
    return step_id


def test_default_config_capacity():
    assert default_config().capacity == 100_000


def test_nbytes_hand_computed():
    replay = SequenceReplay(10, 3, SPEC, action_dim=2, seed=0)
    # per step: 2 images of 12 bytes + action 8 + reward 4 + 3 flags of 1 byte = 39
    assert replay.nbytes == 10 * 39


def test_sample_shapes_dtypes_and_contents():
    replay = SequenceReplay(20, 4, SPEC, action_dim=2, seed=0)
    assert not replay.can_sample()
    for i in range(3):
        replay.add(make_step(i, 0, i == 0))
    assert not replay.can_sample()
    with pytest.raises(ValueError, match="cannot sample"):
        replay.sample(2)
    replay.add(make_step(3, 0, False))
    assert replay.can_sample() and len(replay) == 4
    batch = replay.sample(5)
    assert batch["camera"].shape == (5, 4, 2, 2, 3) and batch["camera"].dtype == np.uint8
    assert batch["action"].shape == (5, 4, 2) and batch["action"].dtype == np.float32
    assert batch["reward"].shape == (5, 4) and batch["reward"].dtype == np.float32
    for flag in ("is_first", "is_terminal", "is_truncated"):
        assert batch[flag].shape == (5, 4) and batch[flag].dtype == np.bool_
    # only one window exists: steps 0..3
    np.testing.assert_array_equal(decode_ids(batch["camera"])[0], np.tile(np.arange(4), (5, 1)))
    np.testing.assert_array_equal(batch["action"][0, :, 0], [0, 1, 2, 3])
    np.testing.assert_array_equal(batch["reward"][0], [0, 0.5, 1.0, 1.5])
    np.testing.assert_array_equal(batch["is_first"][0], [True, False, False, False])


def test_batch_is_a_copy_owned_by_caller():
    replay = SequenceReplay(8, 2, SPEC, action_dim=2, seed=0)
    fill_episodes(replay, 4)
    batch = replay.sample(3)
    before = batch["camera"].copy()
    fill_episodes(replay, 8, seed=1)  # overwrites the whole ring
    np.testing.assert_array_equal(batch["camera"], before)


def test_windows_never_span_write_head_hand_computed():
    replay = SequenceReplay(7, 3, SPEC, action_dim=2, seed=0)
    for i in range(10):
        replay.add(make_step(i, 0, i == 0))
    # storage rows hold ids [7, 8, 9, 3, 4, 5, 6], head at row 3: valid starts are rows 0, 3, 4
    step_ids = decode_ids(replay.sample(600)["camera"])[0]
    windows, counts = np.unique(step_ids, axis=0, return_counts=True)
    np.testing.assert_array_equal(windows, [[3, 4, 5], [4, 5, 6], [7, 8, 9]])
    assert counts.min() > 150  # uniform: 200 expected each


def test_uniform_over_windows():
    replay = SequenceReplay(60, 5, SPEC, action_dim=2, seed=3)
    for i in range(50):
        replay.add(make_step(i, 0, i == 0))
    first_ids = decode_ids(replay.sample(46_000)["camera"])[0][:, 0]
    counts = np.bincount(first_ids, minlength=46)
    assert counts.size == 46  # starts 0..45, none beyond
    assert counts.min() > 800 and counts.max() < 1200  # 1000 expected each


def test_windows_mark_every_episode_change_with_is_first():
    replay = SequenceReplay(97, 11, SPEC, action_dim=2, seed=1)
    fill_episodes(replay, 350)  # wraps the ring several times
    batch = replay.sample(4000)
    step_ids, episode_ids = decode_ids(batch["camera"])  # (B, L)
    np.testing.assert_array_equal(np.diff(step_ids, axis=1), 1)  # consecutive, never across the head
    changes = episode_ids[:, 1:] != episode_ids[:, :-1]
    assert changes.any()
    assert np.all(batch["is_first"][:, 1:][changes])
    assert np.all(~batch["is_first"][:, 1:][~changes])
    ended = batch["is_terminal"][:, :-1] | batch["is_truncated"][:, :-1]
    np.testing.assert_array_equal(ended, changes)


def test_terminal_fraction_draws_that_share_of_windows_ending_near_a_terminal():
    replay = SequenceReplay(97, 6, SPEC, action_dim=2, seed=2, terminal_fraction=0.25, terminal_span=2)
    fill_episodes(replay, 350)  # wraps the ring: terminals also near the write head and row 0
    uniform = SequenceReplay(97, 6, SPEC, action_dim=2, seed=2)
    uniform.load_state_dict(replay.state_dict())
    near = lambda batch: batch["is_terminal"][:, -2:].any(axis=1)  # (B,) terminal in the last 2 steps
    for _ in range(50):
        batch = replay.sample(16)
        step_ids = decode_ids(batch["camera"])[0]
        np.testing.assert_array_equal(np.diff(step_ids, axis=1), 1)  # valid windows only
        assert near(batch).sum() >= 4  # round(0.25 * 16) rows drawn near a terminal, more by chance
    uniform_share = near(uniform.sample(20_000)).mean()
    assert 0.0 < uniform_share < 0.2
    # a quarter of the rows near a terminal, the other three quarters uniform
    assert abs(near(replay.sample(20_000)).mean() - (0.25 + 0.75 * uniform_share)) < 0.02
    everything = SequenceReplay(97, 6, SPEC, action_dim=2, seed=2, terminal_fraction=1.0, terminal_span=1)
    everything.load_state_dict(replay.state_dict())
    assert everything.sample(64)["is_terminal"][:, -1].all()


def fill_terminal_kinds(replay, num_episodes, collisions=True):
    """Episodes of 3-7 steps; every third ends in a collision (reward -300) where ``collisions``,
    the others in a terminal with reward -1 (leaving the lane)."""
    step = 0
    for episode in range(num_episodes):
        length = 3 + episode % 5
        for i in range(length):
            values = make_step(step, episode, i == 0, is_terminal=i == length - 1)
            if i == length - 1:
                values["reward"] = np.float32(-300.0 if collisions and episode % 3 == 0 else -1.0)
            replay.add(values)
            step += 1


def test_terminal_reward_below_draws_only_windows_ending_near_a_collision():
    collisions = SequenceReplay(200, 5, SPEC, action_dim=2, seed=3, terminal_fraction=1.0,
                                terminal_span=2, terminal_reward_below=-100.0)
    fill_terminal_kinds(collisions, 40)
    batch = collisions.sample(64)
    last = np.where(batch["is_terminal"][:, -2:], batch["reward"][:, -2:], 0.0)  # (B, 2)
    assert (last == -300.0).any(axis=1).all()  # a collision in every window's last 2 steps
    anything = SequenceReplay(200, 5, SPEC, action_dim=2, seed=3, terminal_fraction=1.0, terminal_span=2)
    anything.load_state_dict(collisions.state_dict())
    batch = anything.sample(2000)
    last = np.where(batch["is_terminal"][:, -2:], batch["reward"][:, -2:], 0.0)
    assert 0.5 < (last == -1.0).any(axis=1).mean() < 0.85  # without the threshold: mostly the others


def test_terminal_reward_below_without_collisions_samples_uniformly():
    replays = [SequenceReplay(120, 4, SPEC, action_dim=2, seed=7, terminal_fraction=f, terminal_span=2,
                              terminal_reward_below=-100.0) for f in (0.0, 0.5)]
    for replay in replays:
        fill_terminal_kinds(replay, 20, collisions=False)
    np.testing.assert_array_equal(replays[0].sample(32)["camera"], replays[1].sample(32)["camera"])


def test_terminal_fraction_without_terminals_samples_uniformly():
    replays = [SequenceReplay(50, 4, SPEC, action_dim=2, seed=7, terminal_fraction=f, terminal_span=3)
               for f in (0.0, 0.5)]
    for replay in replays:
        for i in range(40):
            replay.add(make_step(i, 0, i == 0))  # one long episode, no terminal yet
    np.testing.assert_array_equal(replays[0].sample(32)["camera"], replays[1].sample(32)["camera"])


def test_same_seed_same_batches():
    batches = []
    for _ in range(2):
        replay = SequenceReplay(50, 4, SPEC, action_dim=2, seed=7)
        fill_episodes(replay, 80)
        batches.append(replay.sample(16))
    for key in batches[0]:
        np.testing.assert_array_equal(batches[0][key], batches[1][key])


def test_state_dict_restore_gives_identical_future_batches():
    replay = SequenceReplay(50, 4, SPEC, action_dim=2, seed=7)
    fill_episodes(replay, 70)
    replay.sample(8)
    state = copy.deepcopy(replay.state_dict())  # as a checkpoint would hold it
    restored = SequenceReplay(50, 4, SPEC, action_dim=2, seed=12345)
    restored.load_state_dict(state)
    assert len(restored) == len(replay)
    for round_ in range(3):
        expected, got = replay.sample(16), restored.sample(16)
        for key in expected:
            np.testing.assert_array_equal(expected[key], got[key], err_msg=f"round {round_} {key}")
        step = make_step(1000 + round_, 999, True)
        replay.add(step)
        restored.add(step)


def test_state_dict_of_empty_replay_restores():
    replay = SequenceReplay(10, 2, SPEC, action_dim=2, seed=0)
    restored = SequenceReplay(10, 2, SPEC, action_dim=2, seed=1)
    restored.load_state_dict(replay.state_dict())
    assert len(restored) == 0 and not restored.can_sample()


def test_load_state_dict_mismatch_raises():
    replay = SequenceReplay(10, 2, SPEC, action_dim=2, seed=0)
    fill_episodes(replay, 6)
    state = replay.state_dict()
    with pytest.raises(ValueError, match="'capacity' is 10"):
        SequenceReplay(11, 2, SPEC, action_dim=2, seed=0).load_state_dict(state)
    with pytest.raises(ValueError, match="observation_spec"):
        SequenceReplay(10, 2, {"camera": (2, 2, 3), "lidar": (4, 4, 3)}, 2, seed=0).load_state_dict(state)
    bad = dict(state, data=dict(state["data"], action=state["data"]["action"].astype(np.float64)))
    with pytest.raises(ValueError, match=r"data\['action'\]"):
        SequenceReplay(10, 2, SPEC, action_dim=2, seed=0).load_state_dict(bad)
    with pytest.raises(ValueError, match="missing entries"):
        SequenceReplay(10, 2, SPEC, action_dim=2, seed=0).load_state_dict({"capacity": 10})


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda s: s.pop("reward"), "missing \\['reward'\\]"),
        (lambda s: s.update(extra=np.zeros(1)), "unexpected \\['extra'\\]"),
        (lambda s: s.update(action=np.zeros(2, np.float64)), "'action' is float64"),
        (lambda s: s.update(camera=np.zeros((2, 2, 4), np.uint8)), "'camera' is uint8\\[2, 2, 4\\]"),
        (lambda s: s.update(camera=np.zeros((2, 2, 3), np.float32)), "'camera' is float32"),
        (lambda s: s.update(is_terminal=1), "'is_terminal' must be a numpy bool"),
        (lambda s: s.update(reward=np.float32(np.nan)), "non-finite"),
    ],
)
def test_add_rejects_bad_steps(change, message):
    replay = SequenceReplay(10, 2, SPEC, action_dim=2, seed=0)
    replay.add(make_step(0, 0, True))
    step = make_step(1, 0, False)
    change(step)
    with pytest.raises(ValueError, match=message):
        replay.add(step)
    assert len(replay) == 1  # nothing stored


def test_add_enforces_step_convention():
    replay = SequenceReplay(10, 2, SPEC, action_dim=2, seed=0)
    with pytest.raises(ValueError, match="empty replay must have is_first"):
        replay.add(make_step(0, 0, False))
    bad_first = make_step(0, 0, True)
    bad_first["action"] = np.ones(2, np.float32)
    with pytest.raises(ValueError, match="zero action and zero reward"):
        replay.add(bad_first)
    replay.add(make_step(0, 0, True))
    replay.add(make_step(1, 0, False, is_truncated=True))
    with pytest.raises(ValueError, match="after a terminal or truncated step"):
        replay.add(make_step(2, 0, False))
    replay.add(make_step(2, 1, True))
    assert len(replay) == 3


def test_memory_error_states_bytes():
    with pytest.raises(MemoryError, match=r"needs 123030000000000 bytes .* available"):
        SequenceReplay(10**10, 11, {"camera": (64, 64, 3)}, action_dim=2, seed=0)


def test_constructor_rejects_bad_arguments():
    with pytest.raises(ValueError, match="capacity"):
        SequenceReplay(5, 11, SPEC, 2, seed=0)
    with pytest.raises(ValueError, match="reserved"):
        SequenceReplay(20, 2, {"reward": (2, 2, 3)}, 2, seed=0)
    with pytest.raises(ValueError, match="positive ints"):
        SequenceReplay(20, 2, {"camera": (0, 2, 3)}, 2, seed=0)
    with pytest.raises(ValueError, match=r"terminal_fraction must be in \[0, 1\], got 1.5"):
        SequenceReplay(20, 2, SPEC, 2, seed=0, terminal_fraction=1.5)
    with pytest.raises(ValueError, match=r"terminal_span must be an int in \[1, seq_len=2\]"):
        SequenceReplay(20, 2, SPEC, 2, seed=0, terminal_span=3)
    with pytest.raises(ValueError, match="terminal_reward_below must be a finite float or None, got nan"):
        SequenceReplay(20, 2, SPEC, 2, seed=0, terminal_reward_below=float("nan"))


def test_sample_into_out_matches_fresh_sample_and_validates():
    replays = [SequenceReplay(40, 3, SPEC, action_dim=2, seed=5) for _ in range(2)]
    for replay in replays:
        fill_episodes(replay, 40)
    out = replays[1].sample(6)
    replays[0].sample(6)
    fresh = replays[0].sample(6)
    reused = replays[1].sample(6, out=out)
    assert reused is out
    for key in fresh:
        np.testing.assert_array_equal(fresh[key], reused[key])
    with pytest.raises(ValueError, match=r"out\['camera'\] must be a uint8 array of shape \(4, 3, 2, 2, 3\)"):
        replays[1].sample(4, out=out)
    with pytest.raises(ValueError, match="out= has fields"):
        replays[1].sample(6, out={"camera": out["camera"]})


def test_float_observations_keep_their_dtype():
    replay = SequenceReplay(10, 2, {"state": (3,)}, action_dim=2, seed=0,
                            observation_dtypes={"state": np.float32})
    step = {"action": np.zeros(2, np.float32), "reward": 0.0, "is_first": True,
            "is_terminal": False, "is_truncated": False}
    replay.add({**step, "state": np.array([0.5, -1.25, 3.0], np.float32)})
    replay.add({**step, "state": np.array([1.5, 2.0, -0.5], np.float32), "is_first": False})
    batch = replay.sample(2)
    assert batch["state"].dtype == np.float32
    np.testing.assert_array_equal(batch["state"][0], [[0.5, -1.25, 3.0], [1.5, 2.0, -0.5]])
    with pytest.raises(ValueError, match="'state' is float64"):
        replay.add({**step, "state": np.zeros(3), "is_first": False})
    with pytest.raises(ValueError, match=r"observation_dtypes names \['radar'\]"):
        SequenceReplay(10, 2, {"state": (3,)}, 2, 0, observation_dtypes={"radar": np.float32})


ACTOR_SPEC = {"camera": (2, 2, 3)}


def actor_step(actor, t, is_first=False, version=0):
    return {"camera": np.full((2, 2, 3), t % 256, np.uint8),
            "action": np.zeros(2, np.float32) if is_first else np.full(2, 0.5, np.float32),
            "reward": np.float32(0.0 if is_first else 1.0), "is_first": is_first,
            "is_terminal": False, "is_truncated": False,
            "policy_version": np.int32(version), "actor": np.int16(actor)}


def test_side_fields_are_stored_sampled_and_required():
    replay = SequenceReplay(16, 3, ACTOR_SPEC, 2, seed=0, side_fields=SIDE_FIELDS)
    replay.add(actor_step(1, 0, is_first=True, version=7))
    for t in range(1, 5):
        replay.add(actor_step(1, t, version=7 + t))
    batch = replay.sample(8)
    assert batch["policy_version"].dtype == np.int32 and batch["policy_version"].shape == (8, 3)
    np.testing.assert_array_equal(batch["policy_version"] - 7, batch["camera"][:, :, 0, 0, 0])
    missing = actor_step(1, 5)
    del missing["policy_version"]
    with pytest.raises(ValueError, match="policy_version"):
        replay.add(missing)
    with pytest.raises(ValueError, match="clashes"):
        SequenceReplay(16, 3, ACTOR_SPEC, 2, seed=0, side_fields={"reward": np.float32})


def test_actor_replay_windows_never_mix_actors():
    replay = ActorReplay(2, 40, 4, ACTOR_SPEC, 2, seed=np.random.default_rng(0))
    # Interleaved arrival, as from two concurrent actors; actor 1 restarts mid-way.
    for t in range(20):
        for actor in (0, 1):
            replay.add(actor, actor_step(actor, t, is_first=(t == 0 or (actor == 1 and t == 9))))
    assert len(replay) == 40
    with pytest.raises(ValueError, match="shard 0"):
        replay.add(0, actor_step(1, 21))
    batch = replay.sample(256)
    assert batch["camera"].shape == (256, 4, 2, 2, 3)
    changes = batch["actor"][:, 1:] != batch["actor"][:, :-1]
    assert not changes.any()                                  # one actor per window
    frames = batch["camera"][:, :, 0, 0, 0].astype(int)      # the step index t
    contiguous = np.diff(frames, axis=1) == 1
    assert (contiguous | batch["is_first"][:, 1:]).all()
    assert 0.35 < (batch["actor"][:, 0] == 0).mean() < 0.65   # both shards sampled, uniformly
    restored = ActorReplay(2, 40, 4, ACTOR_SPEC, 2, seed=np.random.default_rng(5))
    restored.load_state_dict(replay.state_dict())
    np.testing.assert_array_equal(restored.sample(8)["camera"], replay.sample(8)["camera"])
    with pytest.raises(ValueError, match="num_actors"):
        ActorReplay(3, 60, 4, ACTOR_SPEC, 2, seed=np.random.default_rng(0)).load_state_dict(
            replay.state_dict())
