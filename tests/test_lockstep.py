import numpy as np
import pytest

from safeplan_shield.wire import ActionRecord
from safeplan_sim.lockstep import LockstepSim


def act(record, value):
    return ActionRecord(record.episode, record.step, np.atleast_1d(np.asarray(value, dtype=np.float64)))


def test_copies_step_in_lockstep_with_unique_episode_ids():
    sim = LockstepSim("goal_nav", copies=2, seed=1)
    first = sim.reset()
    assert [(r.episode, r.step) for r in first] == [(0, 0), (1, 0)]
    (nxt,) = sim.apply(act(first[1], 1))
    assert (nxt.episode, nxt.step) == (1, 1) and sim.current[0] is first[0]
    assert nxt.feature.shape == (66,) and nxt.obs.shape == (35,)


def test_stale_duplicate_and_malformed_actions_never_reach_the_physics():
    sim = LockstepSim("goal_nav", copies=1)
    (record,) = sim.reset()
    qpos = sim.envs[0].data.qpos.copy()
    assert sim.apply(ActionRecord(0, 5, np.array([1.0]))) is None  # stale step
    for bad in ([7.0], [1.5], [np.nan], [1.0, 2.0]):
        assert sim.apply(ActionRecord(0, 0, np.array(bad))) is None
    np.testing.assert_array_equal(sim.envs[0].data.qpos, qpos)
    assert sim.apply(act(record, 1)) is not None
    assert sim.apply(act(record, 1)) is None  # a second answer to step 0 is stale
    assert sim.dropped == {"stale": 2, "malformed": 4}


def test_the_safe_default_is_applied_and_counted_on_timeout():
    sim = LockstepSim("goal_nav", copies=1)
    sim.reset()
    (record,) = sim.apply_default(0)
    assert record.step == 1 and sim.defaults_applied == 1


def test_an_episode_end_publishes_the_final_record_then_the_next_episode():
    sim = LockstepSim("goal_nav", copies=2, overrides={"max_episode_steps": 2})
    records = sim.reset()
    (mid,) = sim.apply(act(records[0], 0))
    final, fresh = sim.apply(act(mid, 0))
    assert final.truncated and not final.terminated and (final.episode, final.step) == (0, 2)
    assert (fresh.episode, fresh.step) == (2, 0)  # copy 0's next episode
    assert sim.apply(act(final, 0)) is None  # the final record takes no action


def test_same_seed_same_records():
    a, b = LockstepSim("survival_nav", seed=4), LockstepSim("survival_nav", seed=4)
    ra, rb = a.reset()[0], b.reset()[0]
    for _ in range(10):
        ra, rb = a.apply(act(ra, 1))[-1], b.apply(act(rb, 1))[-1]
        np.testing.assert_array_equal(ra.obs, rb.obs)


def test_continuous_tasks_reject_bad_shapes_and_apply_finite_actions():
    sim = LockstepSim("fetch_push")
    (record,) = sim.reset()
    assert sim.apply(ActionRecord(0, 0, np.zeros(3))) is None
    assert sim.apply(ActionRecord(0, 0, np.array([np.inf, 0, 0, 0]))) is None
    assert sim.apply(ActionRecord(0, 0, np.array([0.5, 0, 0, 0])))[0].step == 1
    assert sim.dropped["malformed"] == 2
    with pytest.raises(ValueError, match="copies"):
        LockstepSim("goal_nav", copies=0)
