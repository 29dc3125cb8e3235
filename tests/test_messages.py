"""messages.py: typed messages <-> records, exact, and refusing malformed input by field."""
import math

import numpy as np
import pytest
from hypothesis import given, strategies as st

from safeplan_interfaces.msg import Action, ActionBatch, Intervention, Recovery, Step, StepBatch
from safeplan_shield import Reason
from safeplan_shield.messaging.messages import (ActionRecord, InterventionRecord, PolicyInfoRecord, RecoveryRecord, StepRecord,
                                      action_batch_message, action_batch_records, intervention_batch_message,
                                      intervention_record, policy_info_batch_message, policy_info_record,
                                      recovery_message, recovery_record, step_batch_message, step_batch_records)


def record(copy=0, cost=0.75, feature=(0.0, 1.0, 0.5), obs=(2.0, -3.0)):
    return StepRecord(7, 3, -0.5, cost, False, True, np.array(feature), np.array(obs), copy)


def test_a_step_batch_round_trips_to_the_same_records():
    records = [record(k) for k in range(3)]
    back = step_batch_records(step_batch_message(records), feature_dim=3, copies=3, obs_dim=2)
    for before, after in zip(records, back):
        assert after[:6] == before[:6] and after.copy == before.copy
        np.testing.assert_array_equal(after.feature, before.feature)
        np.testing.assert_array_equal(after.obs, before.obs)


@pytest.mark.parametrize("change, message", [
    (dict(cost=1.5), "cost must be in [0, 1], got 1.5"),
    (dict(cost=-0.01), "cost must be in [0, 1], got -0.01"),
    (dict(cost=math.nan), "cost must be finite"),
    (dict(reward=math.inf), "reward must be finite"),
    (dict(feature=[0.0, math.nan, 1.0]), "feature must be finite"),
    (dict(feature=[0.0, 1.0]), "feature must have 3 values, got 2"),
    (dict(observation=[1e308 * 10, 0.0]), "observation must be finite"),
])
def test_malformed_steps_are_refused_naming_the_field(change, message):
    msg = step_batch_message([record()])
    for key, value in change.items():
        setattr(msg.steps[0], key, value)
    with pytest.raises(ValueError, match=r"^" + message.replace("[", r"\[").replace("]", r"\]")):
        step_batch_records(msg, feature_dim=3)


def test_batches_must_hold_every_copy_in_order():
    swapped = step_batch_message([record(1), record(0)])
    with pytest.raises(ValueError, match="entry 0 is for copy 1: copies must be 0..K-1 in order"):
        step_batch_records(swapped, feature_dim=3)
    with pytest.raises(ValueError, match="step batch must hold 4 copies, got 2"):
        step_batch_records(step_batch_message([record(0), record(1)]), feature_dim=3, copies=4)
    actions = ActionBatch(actions=[Action(copy=0, action=[1.0]), Action(copy=0, action=[2.0])])
    with pytest.raises(ValueError, match="entry 1 is for copy 0"):
        action_batch_records(actions, action_dim=1)


def test_actions_round_trip_and_refuse_wrong_sizes_and_non_finite_values():
    records = [ActionRecord(5, 9, np.array([0.25, -1.0]), 0), ActionRecord(6, 0, np.array([1.0, 0.0]), 1)]
    back = action_batch_records(action_batch_message(records), action_dim=2, copies=2)
    assert [(a.episode, a.step, a.copy, a.action.tolist()) for a in back] == [(5, 9, 0, [0.25, -1.0]), (6, 0, 1, [1.0, 0.0])]
    with pytest.raises(ValueError, match="action must have 1 values, got 2"):
        action_batch_records(action_batch_message(records), action_dim=1)
    with pytest.raises(ValueError, match="action must be finite"):
        action_batch_records(action_batch_message([ActionRecord(0, 0, np.array([math.inf, 0.0]))]), action_dim=2)


@pytest.mark.parametrize("reason", list(Reason))
def test_interventions_carry_each_reason_as_its_constant(reason):
    rec = InterventionRecord(1, 2, reason, 4, 9, np.array([1.0]), np.array([2.0]), 3)
    msg = intervention_batch_message([rec]).interventions[0]
    assert msg.reason == getattr(Intervention, reason.name)
    back = intervention_record(msg)
    assert back.reason is reason and (back.cluster, back.candidates, back.copy) == (4, 9, 3)


def test_an_unknown_reason_code_is_refused():
    with pytest.raises(ValueError, match=r"reason must be one of \[0, 1, 2, 3, 4, 5\], got 9"):
        intervention_record(Intervention(reason=9))


def test_recoveries_and_policy_info_round_trip_and_refuse_non_finite_values():
    rec = RecoveryRecord(2**48 - 1, 0.125, np.full(4, 0.5), np.array([3.0]))
    back = recovery_record(recovery_message(rec), feature_dim=4, action_dim=1)
    assert (back.source, back.reward, back.feature.tolist(), back.action.tolist()) == (2**48 - 1, 0.125, [0.5] * 4, [3.0])
    with pytest.raises(ValueError, match="reward must be finite"):
        recovery_record(Recovery(source=1, reward=math.nan, feature=[0.0] * 4, action=[0.0]), 4, 1)
    info = policy_info_batch_message([PolicyInfoRecord(1, 2, -1.5, 0.5, 0.25, 7, 0)]).infos[0]
    assert policy_info_record(info) == PolicyInfoRecord(1, 2, -1.5, 0.5, 0.25, 7, 0)
    info.value = math.inf
    with pytest.raises(ValueError, match="value must be finite"):
        policy_info_record(info)


@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3),
       st.floats(allow_nan=True, allow_infinity=True))
def test_a_decoded_step_is_always_finite_with_cost_in_range(feature, cost):
    msg = StepBatch(steps=[Step(copy=0, cost=cost, feature=feature, observation=[])])
    try:
        (rec,) = step_batch_records(msg, feature_dim=3)
    except ValueError:
        return
    assert 0.0 <= rec.cost <= 1.0 and np.all(np.isfinite(rec.feature))


def test_interventions_carry_plan_id_and_plan_step_and_default_to_none():
    from safeplan_interfaces.msg import Intervention as Msg
    plan = InterventionRecord(1, 2, Reason.PLAN_STEP, 4, 2, np.array([1.0]), np.array([3.0]), 0, 7, 2)
    msg = intervention_batch_message([plan]).interventions[0]
    assert (msg.reason, msg.plan_id, msg.plan_step) == (Msg.PLAN_STEP, 7, 2)
    assert intervention_record(msg) == plan._replace(proposed=msg.proposed, executed=msg.executed)
    assert intervention_record(msg)[-2:] == (7, 2)
    plain = intervention_batch_message([InterventionRecord(1, 2, Reason.REPLACED, 4, 9, np.array([1.0]),
                                                           np.array([2.0]))]).interventions[0]
    assert (plain.plan_id, plain.plan_step) == (-1, -1) and intervention_record(plain)[-2:] == (-1, -1)
    assert (Msg().plan_id, Msg().plan_step) == (0, 0)  # a bare message: 0 / 0 is a valid plan step
    for bad in ((-1, 0), (3, -1), (-2, -2)):
        with pytest.raises(ValueError, match=f"plan_id and plan_step must both be -1 or both >= 0, got {bad[0]}, {bad[1]}"):
            intervention_record(Msg(reason=5, plan_id=bad[0], plan_step=bad[1]))


def test_recovery_plans_round_trip_and_refuse_malformed_ones():
    from safeplan_interfaces.msg import RecoveryPlan
    from safeplan_shield.messaging.messages import RecoveryPlanRecord, recovery_plan_message, recovery_plan_record
    rec = RecoveryPlanRecord(2**48 - 1, -0.5, np.array([0.25, 0.75]), np.array([[1.0, -1.0], [0.5, 0.0], [0.0, 1.0]]))
    msg = recovery_plan_message(rec)
    assert (msg.source, msg.plan_return, msg.length) == (2**48 - 1, -0.5, 3)
    assert msg.actions.tolist() == [1.0, -1.0, 0.5, 0.0, 0.0, 1.0]  # row-major
    back = recovery_plan_record(msg, feature_dim=2, action_dim=2)
    assert (back.source, back.plan_return, back.feature.tolist(), back.actions.tolist()) == (
        2**48 - 1, -0.5, [0.25, 0.75], [[1.0, -1.0], [0.5, 0.0], [0.0, 1.0]])
    good = dict(source=1, plan_return=0.0, length=2, start_feature=[0.0, 0.0], actions=[0.0, 1.0])
    for change, message in (({"length": 0}, "length must be >= 1, got 0"),
                            ({"length": 3}, "actions must have 3 values, got 2"),
                            ({"start_feature": [0.0]}, "start_feature must have 2 values, got 1"),
                            ({"plan_return": math.inf}, "plan_return must be finite"),
                            ({"actions": [0.0, math.nan]}, "actions must be finite")):
        with pytest.raises(ValueError, match=message):
            recovery_plan_record(RecoveryPlan(**{**good, **change}), feature_dim=2, action_dim=1)


def test_every_step_carries_its_own_stamp_through_a_batch_and_back():
    """Issue 23: the Step inside a StepBatch is stamped, not only the batch header."""
    from builtin_interfaces.msg import Time

    from safeplan_shield.messaging.messages import step_batch_message, step_batch_records

    own = StepRecord(1, 2, 0.0, 0.0, False, False, np.zeros(2), np.zeros(0), 1, stamp_ns=5_000_000_007)
    plain = StepRecord(0, 2, 0.0, 0.0, False, False, np.zeros(2), np.zeros(0), 0)
    batch = step_batch_message([plain, own], Time(sec=12, nanosec=345))
    assert [(s.header.stamp.sec, s.header.stamp.nanosec) for s in batch.steps] == [(12, 345), (5, 7)]
    assert [r.stamp_ns for r in step_batch_records(batch, 2, 2)] == [12_000_000_345, 5_000_000_007]
    assert step_batch_message([plain]).steps[0].header.stamp.sec == 0  # no stamp given: none invented
