import numpy as np
import pytest

from safeplan_shield.messaging.messages import ActionRecord
from safeplan_sim.lockstep import DROP_CAUSES, LockstepSim


def answer(batch, values):
    """The answer to a step batch: entry k answers batch[k] with values[k]."""
    return [ActionRecord(r.episode, r.step, np.atleast_1d(np.asarray(v, dtype=np.float64)), r.copy)
            for r, v in zip(batch, values)]


def drops(malformed=0, stale=0, duplicate=0):
    return {"malformed": malformed, "stale": stale, "duplicate": duplicate}


def test_copies_step_in_lockstep_with_unique_episode_ids_and_copy_order():
    sim = LockstepSim("goal_nav", copies=2, seed=1)
    first = sim.reset()
    assert [(r.copy, r.episode, r.step) for r in first] == [(0, 0, 0), (1, 1, 0)]
    nxt = sim.apply(answer(first, [1, 1]))
    assert [(r.copy, r.episode, r.step) for r in nxt] == [(0, 0, 1), (1, 1, 1)]
    assert nxt[0].feature.shape == (66,) and nxt[0].obs.shape == (35,)
    assert sim.batches_applied == 1 and sim.dropped == drops() and tuple(sim.dropped) == DROP_CAUSES


def test_incomplete_out_of_order_stale_and_duplicate_batches_are_dropped_whole():
    sim = LockstepSim("goal_nav", copies=3)
    batch = sim.reset()
    qpos = [env.data.qpos.copy() for env in sim.envs]
    good = answer(batch, [1, 1, 1])
    assert sim.apply(good[:2]) is None  # 2 of 3 entries
    assert sim.apply([good[1], good[0], good[2]]) is None  # out of copy order
    assert sim.apply(good + good[:1]) is None  # 4 entries
    wrong_step = list(good)
    wrong_step[2] = ActionRecord(2, 5, np.array([1.0]), 2)
    assert sim.apply(wrong_step) is None  # copy 2 answers a step that is not its current one
    assert sim.dropped == drops(malformed=3, stale=1)
    for k, env in enumerate(sim.envs):
        np.testing.assert_array_equal(env.data.qpos, qpos[k])
    nxt = sim.apply(good)
    assert [r.step for r in nxt] == [1, 1, 1]
    assert sim.apply(good) is None  # the same answer again: a duplicate of the batch just applied
    assert sim.apply(answer(nxt, [1, 1, 1])[:1] + good[1:]) is None  # mixes this batch and the last: stale
    assert sim.dropped == drops(malformed=3, stale=2, duplicate=1) and sim.batches_applied == 1


@pytest.mark.parametrize("bad", [[7.0], [1.5], [np.nan], [-1.0], [1.0, 2.0]])
def test_one_malformed_entry_refuses_the_whole_batch_before_any_physics(bad):
    sim = LockstepSim("goal_nav", copies=2)
    batch = sim.reset()
    qpos = sim.envs[0].data.qpos.copy()
    entries = answer(batch, [1, 1])
    entries[1] = entries[1]._replace(action=np.array(bad))
    assert sim.apply(entries) is None
    np.testing.assert_array_equal(sim.envs[0].data.qpos, qpos)  # copy 0's valid entry was not applied either
    assert sim.dropped == drops(malformed=1) and [r.step for r in sim.current] == [0, 0]


def test_the_safe_default_steps_every_copy_and_is_counted_once_per_batch():
    sim = LockstepSim("goal_nav", copies=2)
    first = sim.reset()
    batch = sim.apply_default()
    assert [(r.episode, r.step) for r in batch] == [(0, 1), (1, 1)] and sim.defaults_applied == 1
    assert sim.apply(answer(first, [1, 1])) is None  # the answer came too late: it is the last batch's
    assert sim.dropped == drops(duplicate=1)


def test_a_final_record_is_published_and_its_copy_resets_in_the_next_batch():
    sim = LockstepSim("goal_nav", copies=2, overrides={"max_episode_steps": 2})
    batch = sim.reset()
    for _ in range(2):
        batch = sim.apply(answer(batch, [0, 0]))
    assert [(r.episode, r.step, r.truncated) for r in batch] == [(0, 2, True), (1, 2, True)]
    fresh = sim.apply(answer(batch, [0, 0]))  # entries for final records are required but not applied
    assert [(r.copy, r.episode, r.step, r.reward, r.truncated) for r in fresh] == [(0, 2, 0, 0.0, False), (1, 3, 0, 0.0, False)]


def test_copies_that_end_at_different_steps_keep_the_batch_complete():
    sim = LockstepSim("goal_nav", copies=2, overrides={"max_episode_steps": 3})
    batch = sim.reset()
    batch = sim.apply(answer(batch, [0, 0]))
    sim.envs[1].config.max_episode_steps = 2  # copy 1 ends one step earlier
    batch = sim.apply(answer(batch, [0, 0]))
    assert [(r.episode, r.step, r.truncated) for r in batch] == [(0, 2, False), (1, 2, True)]
    assert sim.apply(answer(batch, [0, 9])) is None  # copy 1's entry is not applied, but an invalid one is refused
    assert sim.dropped == drops(malformed=1)
    batch = sim.apply(answer(batch, [0, 0]))
    assert [(r.episode, r.step, r.truncated) for r in batch] == [(0, 3, True), (3, 0, False)]


def test_same_seed_same_records():
    a, b = LockstepSim("survival_nav", seed=4), LockstepSim("survival_nav", seed=4)
    ra, rb = a.reset(), b.reset()
    for _ in range(10):
        ra, rb = a.apply(answer(ra, [1])), b.apply(answer(rb, [1]))
        np.testing.assert_array_equal(ra[0].obs, rb[0].obs)


def test_continuous_tasks_reject_bad_shapes_and_apply_finite_actions():
    sim = LockstepSim("fetch_push")
    batch = sim.reset()
    assert sim.apply(answer(batch, [np.zeros(3)])) is None
    assert sim.apply(answer(batch, [np.array([np.inf, 0, 0, 0])])) is None
    assert sim.apply(answer(batch, [np.array([0.5, 0, 0, 0])]))[0].step == 1
    assert sim.dropped == drops(malformed=2)
    with pytest.raises(ValueError, match="copies"):
        LockstepSim("goal_nav", copies=0)


def per_copy_advance(sim, values):
    """The reference: every copy stepped alone with env.step (the code before the vectorised step)."""
    batch = []
    for k, value in enumerate(values):
        current = sim.current[k]
        if current.terminated or current.truncated:
            batch.append(sim._start(k))
            continue
        obs, reward, terminated, truncated, info = sim.envs[k].step(value)
        batch.append(sim._record(k, current.episode, current.step + 1, reward, info, obs, terminated, truncated))
    return batch


@pytest.mark.parametrize("task, copies", [("goal_nav", 3), ("survival_nav", 4), ("pen", 2)])
def test_the_vectorised_step_gives_exactly_each_copys_own_env_step(task, copies):
    """Copies end at different steps (failures and a per-copy time limit), so the steps mix all-copy
    vectorised steps, subsets and resets; every record equals the per-copy reference bit for bit."""
    fast, slow = (LockstepSim(task, copies=copies, seed=7, overrides={"max_episode_steps": 9}) for _ in range(2))
    slow._advance_all = lambda values: per_copy_advance(slow, values)
    for sim in (fast, slow):
        sim.envs[-1].config.max_episode_steps = 5
    rng = np.random.default_rng(0)
    a, b = fast.reset(), slow.reset()
    space = fast.envs[0].action_space
    resets = 0
    for t in range(30):
        values = ([int(v) for v in rng.integers(0, space.n, copies)] if hasattr(space, "n")
                  else list(rng.uniform(space.low, space.high, (copies,) + space.shape)))
        a, b = (fast.apply_default() if t % 7 == 6 else fast.apply(answer(a, values)),
                slow.apply_default() if t % 7 == 6 else slow.apply(answer(b, values)))
        resets += sum(r.step == 0 for r in a)
        for x, y in zip(a, b):
            assert x[:6] == y[:6] and x.copy == y.copy
            np.testing.assert_array_equal(x.obs, y.obs)
            np.testing.assert_array_equal(x.feature, y.feature)
    assert resets >= copies  # every copy ended an episode at least once
    assert fast.defaults_applied == slow.defaults_applied == 4
