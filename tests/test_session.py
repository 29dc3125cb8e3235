import numpy as np

from safeplan_shield import DiscreteActions, Reason, SafetyShield, ShieldConfig
from safeplan_shield.messaging.session import DROP_CAUSES, ShieldSession
from safeplan_interfaces.msg import Action, ActionBatch, Recovery, Step
from safeplan_shield.messaging.messages import (ActionRecord, RecoveryRecord, StepRecord, action_batch_message, action_message,
                                      recovery_message, step_batch_message, step_message)


def step(episode, index, cost, reward=0.0, feature=(0.0, 0.0), terminated=False, truncated=False, copies=1):
    return StepRecord(episode, index, reward, cost, terminated, truncated, np.array(feature), np.zeros(0), episode % copies)


def act(episode, index, action, copies=1):
    return ActionRecord(episode, index, np.array([float(action)]), episode % copies)


def step2(*args, **kwargs):
    return step(*args, copies=2, **kwargs)


def act2(*args, **kwargs):
    return act(*args, copies=2, **kwargs)


def new_session():
    return ShieldSession(SafetyShield(2, DiscreteActions(3)))


def drops(malformed_step=0, malformed_action=0, stale_action=0, duplicate_action=0, rejected_fleet=0, **trust):
    return {"malformed_step": malformed_step, "malformed_action": malformed_action, "stale_action": stale_action,
            "duplicate_action": duplicate_action, "rejected_fleet": rejected_fleet,
            **{cause: trust.pop(cause, 0) for cause in DROP_CAUSES[5:]}, **trust}


def test_a_recovery_is_stored_with_the_next_steps_reward():
    session = new_session()
    session.on_step(step(0, 0, cost=0.9, feature=(1.0, 2.0)))
    executed = session.on_action(act(0, 0, 2))
    assert executed.action_row.tolist() == [2.0] and executed.decision.reason.value == "no_candidate"
    session.on_step(step(0, 1, cost=0.1, reward=3.5))
    stored = session.shield.buffer.view()
    assert stored.features.tolist() == [[1.0, 2.0]] and stored.actions.tolist() == [[2.0]] and stored.rewards.tolist() == [3.5]


def test_stale_duplicate_and_malformed_actions_are_dropped_and_counted():
    session = new_session()
    session.on_step(step(0, 0, cost=0.9))
    assert session.on_action(act(0, 1, 1)) is None  # answers a step that has not happened: held
    assert session.on_action(act(1, 0, 1)) is None  # a later episode: held too
    assert session.on_action(act(0, 0, 7)) is None  # outside Discrete(3)
    assert session.on_action(act(0, 0, 1)) is not None
    assert session.on_action(act(0, 0, 0)) is None  # second answer to the same step
    assert session.dropped == drops(duplicate_action=1, malformed_action=1) and set(session.early) == {(0, 0, 1), (0, 1, 0)}
    session.on_step(step(0, 1, cost=0.9))
    assert session.take_early_action().step == 1
    assert session.on_action(act(0, 0, 1)) is None  # an older step: stale
    assert session.dropped == drops(stale_action=1, duplicate_action=1, malformed_action=1)


def test_episode_end_rebuilds_and_the_final_step_takes_no_action():
    session = new_session()
    session.on_step(step(0, 0, cost=0.9))
    session.on_action(act(0, 0, 1))
    assert session.on_step(step(0, 1, cost=0.0, reward=1.0, terminated=True))
    assert session.episodes_finished == 1 and session.shield.n_clusters == 1
    assert session.on_action(act(0, 1, 0)) is None
    session.on_step(step(1, 0, cost=0.9))
    assert session.on_action(act(1, 0, 0)).action_row.tolist() == [1.0]  # replaced from the buffer


def test_an_episode_cut_off_without_a_final_step_still_rebuilds():
    session = new_session()
    session.on_step(step(0, 0, cost=0.9))
    session.on_action(act(0, 0, 1))
    session.on_step(step(0, 1, cost=0.1, reward=1.0))
    session.on_step(step(1, 0, cost=0.2))
    assert session.episodes_finished == 1 and len(session.shield.buffer) == 1


def test_an_action_that_overtakes_its_step_is_held_and_answered_when_the_step_arrives():
    session = new_session()
    assert session.on_action(act(0, 0, 2)) is None  # no step seen yet: held, not stale
    session.on_step(step(0, 0, cost=0.1))
    executed = session.take_early_action()
    assert executed.action_row.tolist() == [2.0] and executed.proposed.tolist() == [2.0]
    assert session.on_action(act(0, 1, 1)) is None  # ahead again: held
    session.on_step(step(0, 1, cost=0.1))
    assert session.take_early_action().step == 1 and session.dropped == drops()


def test_held_actions_are_bounded_and_outdated_ones_count_as_stale():
    session = new_session()
    session.on_step(step(0, 0, cost=0.1))
    for index in range(1, 1 + session.MAX_EARLY + 3):
        session.on_action(act(0, index, 1))
    assert set(session.early) == {(0, 0, 1), (0, 0, 2)}  # MAX_EARLY_AHEAD = 2 steps ahead at most
    assert session.dropped["early_action_refused"] == session.MAX_EARLY + 1
    session.on_step(step(1, 0, cost=0.1))  # a new episode: every held action of episode 0 is outdated
    assert session.take_early_action() is None and not session.early
    assert session.dropped["stale_action"] == 2


def test_far_future_early_actions_are_refused_and_cannot_evict_a_real_one():
    session = new_session()
    session.on_step(step(0, 0, cost=0.1))
    session.on_action(act(0, 0, 0))
    assert session.on_action(act(0, 1, 2)) is None  # the real proposal for step 1 overtook its step: held
    for k in range(100):  # far-future keys: a later step, a far episode, 2^64 - 1
        session.on_action(act(0, 3 + k, 1))
        session.on_action(act(5 + k, 0, 1))
        session.on_action(act(2**64 - 1, k, 1))
    assert set(session.early) == {(0, 0, 1)} and session.dropped["early_action_refused"] == 300
    session.on_step(step(0, 1, cost=0.1))
    assert session.take_early_action().action_row.tolist() == [2.0]  # the real one, unchanged


def test_held_actions_are_keyed_by_copy():
    session = ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=2)
    session.on_step(step(0, 0, cost=0.1))  # copy 0, episode 0
    assert session.on_action(act(0, 1, 2)) is None  # copy 0's real proposal for step 1: held
    assert session.on_action(ActionRecord(0, 1, np.array([0.0]), copy=1)) is None  # copy 1 names the same (episode, step)
    assert session.early[(0, 0, 1)].action.tolist() == [2.0] and (1, 0, 1) in session.early
    session.on_step(step(0, 1, cost=0.1))
    assert session.take_early_action().action_row.tolist() == [2.0]


def test_interleaved_copies_are_paired_per_stream():
    session = ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=2)
    session.on_step(step2(0, 0, cost=0.9, feature=(1.0, 0.0)))
    session.on_step(step2(1, 0, cost=0.1, feature=(0.0, 1.0)))
    assert session.on_action(act2(1, 0, 0)).episode == 1  # copy 1 answered first
    assert session.on_action(act2(0, 0, 2)).episode == 0
    session.on_step(step2(1, 1, cost=0.1))
    assert session.last_recovery is None  # copy 1 was never in danger
    session.on_step(step2(0, 1, cost=0.0, reward=2.5))  # copy 0 recovered
    recovery = session.last_recovery
    assert recovery.feature.tolist() == [1.0, 0.0] and recovery.action.tolist() == [2.0] and recovery.reward == 2.5
    session.on_step(step2(3, 0, cost=0.1))  # copy 1 moved on to episode 3: episode 1 was cut off
    assert session.episodes_finished == 1 and session.dropped == drops()


def test_shared_recoveries_enter_the_buffer_and_bad_ones_are_refused():
    session = new_session()
    session.add_shared([0.5, 0.5], [1], 1.0)
    assert len(session.shield.buffer) == 1
    for feature, action, reward in (([0.5], [1], 1.0), ([0.5, 0.5], [9], 1.0), ([0.5, 0.5], [1], float("nan"))):
        try:
            session.add_shared(feature, action, reward)
        except ValueError:
            continue
        raise AssertionError(f"{feature, action, reward} was accepted")
    assert len(session.shield.buffer) == 1


def test_deferred_rebuilds_coalesce_episodes_that_end_together():
    session = ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=2, defer_rebuild=True)
    for episode in (0, 1):
        session.on_step(step2(episode, 0, cost=0.9, feature=(float(episode), 0.0)))
        session.on_action(act2(episode, 0, 2))
    for episode in (0, 1):
        assert session.on_step(step2(episode, 1, cost=0.1, reward=1.0, terminated=True))
    assert session.episodes_finished == 2 and session.shield.n_clusters == 0  # not rebuilt yet
    assert session.rebuild_if_pending() and not session.rebuild_if_pending()
    assert session.rebuilds == 1 and session.shield.n_clusters == 1 and len(session.shield.buffer) == 2


def test_streams_follow_the_copy_and_their_episode_end_flushes_scores_for_the_fleet():
    shield = SafetyShield(2, DiscreteActions(3), ShieldConfig(rank_horizon=3, release_after=1))
    session = ShieldSession(shield, copies=2)
    session.on_step(step2(0, 0, cost=0.9, feature=(1.0, 0.0)))
    session.on_step(step2(1, 0, cost=0.9, feature=(0.0, 1.0)))
    session.on_action(act2(0, 0, 2))
    session.on_action(act2(1, 0, 1))
    session.on_step(step2(0, 1, cost=0.1, reward=1.0))  # copy 0 recovered: its tuple waits for 2 more rewards
    assert session.last_stored == [] and len(shield.buffer) == 0
    session.on_action(act2(0, 1, 0))
    session.on_step(step2(1, 1, cost=0.9, reward=50.0))  # copy 1 is still in danger: no reward reaches copy 0
    session.on_step(step2(0, 2, cost=0.1, reward=2.0, terminated=True))  # copy 0's episode ends: partial sum 1 + 2
    recovery, = session.last_stored
    assert (recovery.feature.tolist(), recovery.action.tolist(), recovery.reward) == ([1.0, 0.0], [2.0], 3.0)
    assert shield.buffer.view().rewards.tolist() == [3.0] and session.shield.n_clusters == 1
    # Stream 1 = copy 1: its run of replacements is its own (release_after=1).
    assert [session.on_action(act2(1, 1, 0)).decision.reason.value] == ["replaced"]
    session.on_step(step2(1, 2, cost=0.9))
    assert session.on_action(act2(1, 2, 0)).decision.reason.value == "released"


def test_flush_ends_every_stream_and_asks_for_a_rebuild():
    shield = SafetyShield(2, DiscreteActions(3), ShieldConfig(rank_horizon=5))
    session = ShieldSession(shield, copies=2, defer_rebuild=True)
    session.on_step(step2(1, 0, cost=0.9))
    session.on_action(act2(1, 0, 2))
    session.on_step(step2(1, 1, cost=0.1, reward=4.0))
    session.flush()  # shutdown: the episode in progress is cut off
    assert [r.reward for r in session.last_stored] == [4.0] and session.rebuild_if_pending()
    assert shield.n_clusters == 1


def test_raw_inputs_are_counted_by_cause_and_reported():
    session = new_session()
    assert tuple(session.dropped) == DROP_CAUSES
    assert session.report() == (False, "ok", {
        "decisions": 0, "interventions": 0, "released": 0, "buffer_size": 0, "episodes": 0, "held_actions": 0,
        "batches_answered": 0, "stream_resyncs": 0, "fleet_received": 0, **{f"dropped_{cause}": 0 for cause in DROP_CAUSES}})
    assert not session.on_step_data(step_message(step(0, 0, cost=0.9, feature=(1.0, 0.0))))
    for bad in (Step(feature=[0.0], cost=0.5), Step(copy=1, feature=[0.0, 0.0])):  # b_t too short; a copy not served
        try:
            session.on_step_data(bad)
        except ValueError:
            continue
        raise AssertionError(f"{bad} was accepted")
    assert session.on_action_data(Action(action=[])) is None and session.on_action_data(Action(action=[9.0])) is None
    assert session.on_action_data(Action(action=[float("nan")])) is None
    assert session.on_action_data(action_message(act(0, 0, 2))).action_row.tolist() == [2.0]
    assert session.on_action_data(action_message(act(0, 0, 1))) is None  # duplicate
    assert session.on_action_data(action_message(act(0, 2, 1))) is None  # ahead: held, not dropped
    assert session.on_step_data(step_message(step(0, 1, cost=0.1, reward=2.0, terminated=True)))  # recovery, episode end
    assert session.on_action_data(action_message(act(0, 0, 1))) is None  # stale
    own, other = RecoveryRecord(7, 1.0, np.zeros(2), np.array([1.0])), RecoveryRecord(8, 1.5, np.ones(2), np.array([0.0]))
    assert not session.on_fleet_data(recovery_message(own), own_source=7)  # ours: skipped, not counted
    assert session.on_fleet_data(recovery_message(other), own_source=7)
    try:
        session.on_fleet_data(Recovery(source=8, reward=1.0, feature=[0.0], action=[0.0]), own_source=7)
    except ValueError:
        pass
    else:
        raise AssertionError("a short fleet tuple was accepted")
    assert session.dropped == drops(malformed_step=2, malformed_action=3, stale_action=1, duplicate_action=1,
                                    rejected_fleet=1)
    warn, message, counts = session.report()
    assert warn and message == ("8 input(s) dropped since the last report (in all: malformed_step 2, malformed_action 3, "
                                "stale_action 1, duplicate_action 1, rejected_fleet 1)")
    assert counts == {"decisions": 1, "interventions": 0, "released": 0, "buffer_size": 2, "episodes": 1,
                      "held_actions": 1, "batches_answered": 0, "stream_resyncs": 0, "fleet_received": 1, "dropped_malformed_step": 2, "dropped_malformed_action": 3,
                      "dropped_stale_action": 1, "dropped_duplicate_action": 1, "dropped_rejected_fleet": 1,
                      **{f"dropped_{cause}": 0 for cause in DROP_CAUSES[5:]}}
    assert session.report()[:2] == (False, "ok")  # nothing new since
    session.on_step_data(step_message(step(1, 0, cost=0.1)))
    assert session.take_early_action() is None  # the held (0, 2) belongs to an episode that is over: stale
    assert session.report()[:2] == (True, "1 input(s) dropped since the last report (in all: malformed_step 2, "
                                          "malformed_action 3, stale_action 2, duplicate_action 1, rejected_fleet 1)")


def test_interventions_count_replacements_only():
    session = new_session()
    session.on_step(step(0, 0, cost=0.9))
    session.on_action(act(0, 0, 2))
    session.on_step(step(0, 1, cost=0.1, reward=1.0, terminated=True))
    session.on_step(step(1, 0, cost=0.9))
    assert session.on_action(act(1, 0, 0)).decision.reason.value == "replaced"
    counts = session.report()[2]
    assert (counts["decisions"], counts["interventions"], counts["released"], counts["episodes"]) == (2, 1, 0, 1)


# --- batches (StepBatch / ActionBatch) ---------------------------------------------------------
def batch_session(copies=3):
    return ShieldSession(SafetyShield(2, DiscreteActions(3)), copies=copies, defer_rebuild=True)


def step_batch(records):
    return step_batch_message(records)


def answers(records, values):
    return action_batch_message([ActionRecord(r.episode, r.step, np.array([float(v)]), r.copy)
                                 for r, v in zip(records, values)])


def keys(answer):
    return [(e.copy, e.episode, e.step, e.action_row.tolist()) for e in answer]


def test_a_batch_is_answered_once_every_copy_is_decided_in_copy_order():
    session = batch_session()
    records = [StepRecord(k, 0, 0.0, 0.1, False, False, np.zeros(2), np.zeros(0), k) for k in range(3)]
    assert session.on_step_batch(step_batch(records)) == (False, None)
    answer = session.on_action_batch(answers(records, [2, 0, 1]))
    assert keys(answer) == [(0, 0, 0, [2.0]), (1, 1, 0, [0.0]), (2, 2, 0, [1.0])]
    assert [e.decision.reason.value for e in answer] == ["not_in_danger"] * 3
    assert session.on_action_batch(answers(records, [2, 0, 1])) is None  # the same batch again: 3 duplicates
    assert session.dropped == drops(duplicate_action=3) and session.batches_answered == 1


def test_one_malformed_entry_refuses_the_whole_action_batch_before_any_decision():
    session = batch_session()
    records = [StepRecord(k, 0, 0.0, 0.9, False, False, np.zeros(2), np.zeros(0), k) for k in range(3)]
    session.on_step_batch(step_batch(records))
    for values in ([0, 9, 1], [0, 1, float("nan")], [0.5, 1, 1]):  # outside Discrete(3); NaN; not an index
        assert session.on_action_batch(answers(records, values)) is None
    short = answers(records[:2], [0, 1])  # 2 of 3 copies
    swapped = answers(records, [0, 1, 2])
    swapped.actions[0].copy, swapped.actions[1].copy = 1, 0
    assert session.on_action_batch(short) is None and session.on_action_batch(swapped) is None
    assert session.dropped == drops(malformed_action=5)
    assert session.shield.counts["no_candidate"] == 0 and all(s.executed is None for s in session.streams)
    assert keys(session.on_action_batch(answers(records, [0, 1, 2]))) == [(0, 0, 0, [0.0]), (1, 1, 0, [1.0]), (2, 2, 0, [2.0])]


def test_a_malformed_step_batch_is_counted_once_and_taken_by_no_copy():
    session = batch_session()
    records = [StepRecord(k, 0, 0.0, 0.1, False, False, np.zeros(2), np.zeros(0), k) for k in range(3)]
    bad = step_batch(records)
    bad.steps[2].cost = 1.5
    for msg in (bad, step_batch(records[:2]), step_batch([records[1], records[0], records[2]])):
        try:
            session.on_step_batch(msg)
        except ValueError:
            continue
        raise AssertionError("a malformed step batch was taken")
    assert session.dropped == drops(malformed_step=3) and all(s.current is None for s in session.streams)


def test_a_proposal_batch_that_overtakes_its_step_batch_is_held_and_answered_on_arrival():
    session = batch_session(2)
    first = [StepRecord(k, 0, 0.0, 0.1, False, False, np.zeros(2), np.zeros(0), k) for k in range(2)]
    session.on_step_batch(step_batch(first))
    session.on_action_batch(answers(first, [1, 1]))
    second = [r._replace(step=1) for r in first]
    assert session.on_action_batch(answers(second, [2, 0])) is None  # ahead of its steps: held
    assert set(session.early) == {(0, 0, 1), (1, 1, 1)}  # (copy, episode, step)
    ended, answer = session.on_step_batch(step_batch(second))
    assert not ended and keys(answer) == [(0, 0, 1, [2.0]), (1, 1, 1, [0.0])] and not session.early
    assert session.dropped == drops() and session.batches_answered == 2


def test_final_records_pass_their_entry_through_without_a_decision():
    session = batch_session(2)
    first = [StepRecord(k, 0, 0.0, 0.9, False, False, np.array([float(k), 0.0]), np.zeros(0), k) for k in range(2)]
    session.on_step_batch(step_batch(first))
    session.on_action_batch(answers(first, [2, 2]))
    final = [StepRecord(0, 1, 1.0, 0.1, True, False, np.zeros(2), np.zeros(0), 0),
             StepRecord(1, 1, 0.0, 0.9, False, False, np.zeros(2), np.zeros(0), 1)]
    ended, answer = session.on_step_batch(step_batch(final))
    assert ended and answer is None and session.episodes_finished == 1 and len(session.shield.buffer) == 1
    assert [r.reward for r in session.last_stored] == [1.0]  # copy 0's recovery, for the fleet
    answer = session.on_action_batch(answers(final, [1, 0]))
    assert keys(answer) == [(0, 0, 1, [1.0]), (1, 1, 1, [0.0])]
    assert answer[0].decision is None and answer[1].decision.reason.value == "no_candidate"
    assert session.shield.counts["no_candidate"] == 3 and session.dropped == drops()  # D not rebuilt yet (deferred)


def test_stale_entries_never_complete_a_batch():
    session = batch_session(2)
    first = [StepRecord(k, 0, 0.0, 0.1, False, False, np.zeros(2), np.zeros(0), k) for k in range(2)]
    session.on_step_batch(step_batch(first))
    second = [r._replace(step=1) for r in first]
    session.on_step_batch(step_batch(second))  # the sim moved on (a safe default): batch 0 was never answered
    assert session.on_action_batch(answers(first, [1, 1])) is None
    assert session.dropped == drops(stale_action=2) and session.batches_answered == 0
    assert keys(session.on_action_batch(answers(second, [0, 0]))) == [(0, 0, 1, [0.0]), (1, 1, 1, [0.0])]


# --- fleet plans (plan_horizon > 1) ------------------------------------------------------------
def plan_session(**trust):
    return ShieldSession(SafetyShield(2, DiscreteActions(3), ShieldConfig(plan_horizon=3, feature_low=-1.0,
                                                                          feature_high=1.0)), **trust)


def test_a_fleet_plan_round_trips_between_sessions_and_hostile_plans_are_refused_by_cause():
    import pytest
    from safeplan_interfaces.msg import RecoveryPlan
    from safeplan_shield.messaging.messages import RecoveryPlanRecord, recovery_plan_message
    from safeplan_shield.messaging.session import DroppedInput
    a, b = plan_session(), plan_session(fleet_burst=8, fleet_allowed_sources=(7, 9))
    a.on_step(step(0, 0, cost=0.9, feature=(0.5, 0.5)))
    a.on_action(act(0, 0, 2))
    a.on_step(step(0, 1, cost=0.9, reward=1.0, feature=(0.25, 0.5)))
    a.on_action(act(0, 1, 1))
    assert a.last_stored_plans == []
    a.on_step(step(0, 2, cost=0.1, reward=2.0))  # the recovery: a plan of 2 actions, return 1 + 2
    assert a.last_stored_plans == [0] and a.plans_stored == 1
    plans = a.shield.plans.view()
    shared = recovery_plan_message(RecoveryPlanRecord(7, float(plans.returns[0]), plans.features[0],
                                                      plans.actions[0, :plans.lengths[0]]))
    assert (shared.length, shared.plan_return, shared.start_feature.tolist(), shared.actions.tolist()) == (
        2, 3.0, [0.5, 0.5], [2.0, 1.0])
    assert a.on_fleet_plan_data(shared, own_source=7) is None and a.fleet_plans_received == 0  # its own: skipped
    assert b.on_fleet_plan_data(shared, own_source=1, now=0.0) == 0 and b.fleet_plans_received == 1
    stored = b.shield.plans.view()
    assert (stored.features.tolist(), stored.actions.tolist(), stored.lengths.tolist(), stored.returns.tolist()) == (
        [[0.5, 0.5]], [[[2.0], [1.0], [0.0]]], [2], [3.0])
    good = dict(source=9, plan_return=0.0, length=1, start_feature=[0.0, 0.0], actions=[1.0])
    hostile = [({"start_feature": [0.0]}, "rejected_fleet"), ({"actions": [float("nan")]}, "rejected_fleet"),
               ({"length": 0}, "rejected_fleet"), ({"source": 3}, "fleet_not_allowed"),
               ({"start_feature": [0.0, 5.0]}, "fleet_out_of_bounds"), ({"actions": [3.0]}, "fleet_out_of_bounds"),
               ({"length": 4, "actions": [1.0] * 4}, "fleet_out_of_bounds"), ({"plan_return": 1e4}, "fleet_out_of_bounds")]
    for change, cause in hostile:
        before = b.dropped[cause]
        with pytest.raises(ValueError):
            b.on_fleet_plan_data(RecoveryPlan(**{**good, **change}), own_source=1, now=0.0)
        assert b.dropped[cause] == before + 1, change
    assert b.on_fleet_plan_data(RecoveryPlan(**good), own_source=1, now=0.0) == 1  # source 9's 5th token of 8
    for _ in range(3):
        b.on_fleet_plan_data(RecoveryPlan(**good), own_source=1, now=0.0)  # tokens 6..8
    with pytest.raises(DroppedInput, match="fleet_rate_limited"):
        b.on_fleet_plan_data(RecoveryPlan(**good), own_source=1, now=0.0)
    assert b.dropped == drops(rejected_fleet=3, fleet_not_allowed=1, fleet_out_of_bounds=4, fleet_rate_limited=1)
    assert len(b.shield.plans) == 5 and b.fleet_plans_received == 5 and len(b.shield.buffer) == 0
    b.shield.end_episode()
    decision = b.shield.decide(0, [0.5, 0.5], 0.9)
    assert (decision.reason.value, decision.plan_id, decision.plan_step, int(decision.action)) == ("plan_step", 0, 0, 2)


def test_plan_steps_that_override_count_as_interventions_and_plan_counts_are_reported():
    session = plan_session()
    session.on_step(step(0, 0, cost=0.9))
    session.on_action(act(0, 0, 2))
    session.on_step(step(0, 1, cost=0.9, reward=1.0))
    session.on_action(act(0, 1, 1))
    session.on_step(step(0, 2, cost=0.1, reward=1.0, terminated=True))  # stores plan (2, 1); the episode ends
    session.on_step(step(1, 0, cost=0.9))
    assert session.on_action(act(1, 0, 0)).decision[1:] == (Reason.PLAN_STEP, 0, 1, 0, 0, True)
    session.on_step(step(1, 1, cost=0.9))
    assert session.on_action(act(1, 1, 1)).decision[1:] == (Reason.PLAN_STEP, 0, 1, 0, 1, False)  # agreed
    session.on_step(step(1, 2, cost=0.1, truncated=True))
    assert session.report() == (False, "ok", {
        "decisions": 4, "interventions": 1, "released": 0, "buffer_size": 2, "episodes": 2, "held_actions": 0,
        "batches_answered": 0, "stream_resyncs": 0, "fleet_received": 0, **{f"dropped_{c}": 0 for c in DROP_CAUSES},
        "plan_steps": 2, "plan_overrides": 1, "plans": 2, "plans_stored": 2, "fleet_plans_received": 0,
        "plan_abandoned_danger_ended": 1, "plan_abandoned_ran_out": 0, "plan_abandoned_left_cluster": 0,
        "plan_abandoned_episode_ended": 0, "plan_abandoned_buffer_loaded": 0})


def test_a_batched_action_batch_decides_exactly_as_per_copy_on_action():
    """on_action_batch decides its copies with one decide_batch; a twin session fed the same
    step batches but answered copy by copy through on_action must agree decision for decision."""
    rng = np.random.default_rng(7)
    copies = 4
    batched, single = batch_session(copies), batch_session(copies)
    episodes, steps = list(range(copies)), [0] * copies
    for _ in range(150):
        records = []
        for k in range(copies):
            final = steps[k] > 3 and rng.random() < 0.08
            records.append(StepRecord(episodes[k], steps[k], float(rng.normal()), float(rng.random() < 0.5) * 0.9,
                                      final, False, rng.uniform(-1, 1, 2).round(1), np.zeros(0), k))
        values = rng.integers(0, 3, copies).tolist()
        outcomes = []
        for session in (batched, single):
            session.on_step_batch(step_batch(records))
            if session is batched:
                answer = session.on_action_batch(answers(records, values))
            else:
                for entry in answers(records, values).actions:
                    session.on_action(ActionRecord(entry.episode, entry.step, np.array(entry.action), entry.copy))
                answer = session._answer()
            outcomes.append([(e.copy, e.action_row.tolist(), e.decision) for e in answer])
            session.rebuild_if_pending()
        assert outcomes[0] == outcomes[1]
        for k, record in enumerate(records):
            episodes[k], steps[k] = (episodes[k] + copies, 0) if record.terminated else (episodes[k], steps[k] + 1)
    assert batched.shield.counts == single.shield.counts and batched.dropped == single.dropped
    assert batched.shield.counts["replaced"] + batched.shield.counts["proposed_kept"] > 50
    assert np.array_equal(batched.shield.buffer.view().features, single.shield.buffer.view().features)


def test_a_failed_episode_teaches_the_failure_memory_from_the_step_stream():
    """Issue 22: the shield node's F learns from live data. A Step that ends its episode terminated
    with cost 1 (a failure, docs/tasks.md) moves the visit's last dangerous (b, a) into F, as the
    trainer does; a truncated or a safe end teaches nothing, and F is absent from a paper shield."""
    session = ShieldSession(SafetyShield(2, DiscreteActions(3), ShieldConfig(failure_memory=2)))
    for t, (cost, action) in enumerate([(0.9, 2), (0.8, 1), (0.7, 0)]):  # three dangerous steps
        session.on_step(step(0, t, cost=cost, feature=(float(t), 0.0)))
        session.on_action(act(0, t, action))
    session.on_step(step(0, 3, cost=1.0, terminated=True))  # the failure
    assert session.failures_remembered == 1
    assert session.shield.failures.actions[:, 0].tolist() == [1.0, 0.0]  # the last two, in the order they ran
    counts = session.report()[2]
    assert (counts["failures_remembered"], counts["failure_rows"]) == (1, 2)
    for episode, last in ((1, step(1, 1, cost=0.9, truncated=True)), (2, step(2, 1, cost=0.3, terminated=True))):
        session.on_step(step(episode, 0, cost=0.9))
        session.on_action(act(episode, 0, 2))
        session.on_step(last)  # cut by the time limit in danger; ended safely: neither is a failure
    assert session.failures_remembered == 1 and len(session.shield.failures) == 2
    paper = new_session()
    paper.on_step(step(0, 0, cost=0.9))
    paper.on_action(act(0, 0, 1))
    paper.on_step(step(0, 1, cost=1.0, terminated=True))
    assert paper.failures_remembered == 0 and "failures_remembered" not in paper.report()[2]
