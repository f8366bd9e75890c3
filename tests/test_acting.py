"""The episode stepper: the step convention of its records, the random phase, and a state dict
that resumes an episode bit-exactly in a fresh environment."""

import jax
import numpy as np

from jax_interp_drive import acting, envs, sac_state
from jax_interp_drive.envs.urban import STATE_DIM

ENV = {"num_vehicles": 8, "max_ticks": 30, "observe_state": True, "sensors": {"image_size": 16}}


def _stepper(state, seed):
    env = envs.EpisodeRecord(envs.make_env(ENV, action_repeat=4))
    return acting.EpisodeStepper(sac_state, env, sac_state.initial_filter_state(state),
                                 rng=np.random.default_rng(seed), train_stream=(5,), transfer_guard="disallow")


def _same(a, b):
    assert a.keys() == b.keys()
    for name in a:
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)


def test_records_follow_the_step_convention_and_a_state_dict_resumes_exactly():
    state = sac_state.init(jax.random.key(0), {"hidden_dim": 16, "batch_size": 4}, {"state": (STATE_DIM,)}, 2)
    keys = jax.random.split(jax.random.key(1), 40)
    stepper, records, episodes = _stepper(state, 0), [], 0
    for i in range(14):                                  # random phase, then the policy; > 1 episode
        step = stepper.step(state, keys[i], explore=i < 6, side={"policy_version": i})
        records += step.records
        if i < 6:
            assert not np.array_equal(step.action, acting.policy_action(
                sac_state, state, sac_state.initial_filter_state(state), step.observation,
                np.zeros(2, np.float32), True, keys[i])[0])
        episodes += step.episode is not None
        assert (step.episode is not None) == (step.terminated or step.truncated)
    assert episodes >= 1
    starts = [i for i, r in enumerate(records) if r["is_first"]]
    assert starts[0] == 0 and len(starts) == episodes + 1
    for i in starts:
        assert not records[i]["action"].any() and records[i]["reward"] == 0.0
        assert i == 0 or records[i - 1]["is_terminal"] or records[i - 1]["is_truncated"]
    assert [r["policy_version"] for r in records[:2]] == [0, 0]

    resumed = _stepper(state, 99)                        # another generator: the state dict sets it
    resumed.load_state_dict(stepper.state_dict())
    for i in range(14, 28):                              # random again: the generators agree too
        a, b = (s.step(state, keys[i], explore=i % 3 == 0) for s in (stepper, resumed))
        assert len(a.records) == len(b.records) and a.episode == b.episode
        for ra, rb in zip(a.records, b.records):
            _same(ra, rb)
        jax.tree.map(np.testing.assert_array_equal, a.filter_state, b.filter_state)
