"""cmd_vel mode core (twist_filter.py): mappings, staleness, filtering, refusals, recoveries. No rclpy."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield, ShieldConfig
from safeplan_shield.messaging.twist_filter import (DEFAULT_MAX_ANGULAR, DEFAULT_MAX_LINEAR, NAV_MOVE_NAMES, NAV_MOVES, REFUSAL_CAUSES,
                                         GridMapping, TableMapping, TwistFilter, check_limits, limits_note, mapping_reach)
from safeplan_interfaces.msg import Step, StepBatch
from safeplan_shield.messaging.messages import StepRecord, step_message

STOP, FORWARD, BACKWARD, LEFT, RIGHT = range(5)
FEATURE = np.array([0.5, -0.5])


def twist(linear_x=0.0, angular_z=0.0):
    return np.array([linear_x, 0.0, 0.0, 0.0, 0.0, angular_z])


def state(episode=0, step=0, cost=0.0, reward=0.0, terminated=False, feature=FEATURE):
    return step_message(StepRecord(episode, step, reward, cost, terminated, False, np.asarray(feature, float), np.zeros(3)))


def table_filter(recoveries=(), timeout=0.5, **limits):
    """A table-mapped filter (navigation moves at 1 m/s, 3 rad/s); ``recoveries``: (feature, action, reward) in D;
    ``limits``: max_linear, max_angular (default 1.0, 3.0)."""
    mapping = TableMapping.navigation(1.0, 3.0)
    shield = SafetyShield(2, mapping.action_space, ShieldConfig(cluster_rule="brute_force"))
    for feature, action, reward in recoveries:
        shield.buffer.add(feature, action, reward)
    shield.end_episode()
    return TwistFilter(shield, mapping, timeout, **limits)


def grid_filter(recoveries=(), **limits):
    """A grid-mapped filter (box +-1 m/s x +-3 rad/s, 10 bins) with ``recoveries`` in D."""
    mapping = GridMapping((-1.0, -3.0), (1.0, 3.0), bins=10)
    shield = SafetyShield(2, mapping.action_space, ShieldConfig(cluster_rule="brute_force"))
    for feature, action, reward in recoveries:
        shield.buffer.add(feature, action, reward)
    shield.end_episode()
    return TwistFilter(shield, mapping, **limits)


def bits(values):
    return np.asarray(values, dtype=np.float64).tobytes()


def test_the_table_is_the_navigation_tasks_moves_in_their_action_order():
    navigation = pytest.importorskip("safeplan_sim.navigation")
    assert np.array_equal(NAV_MOVES, navigation.ACTIONS) and NAV_MOVE_NAMES == navigation.ACTION_NAMES
    assert TableMapping.navigation(1.0, 3.0).table.tolist() == [[0, 0], [1, 0], [-1, 0], [0, 3], [0, -3]]


def test_table_mapping_round_trips_every_move_exactly():
    mapping = TableMapping.navigation(0.26, 1.82)
    assert mapping.action_space == DiscreteActions(5)
    for k, (v, w) in enumerate(mapping.table):
        assert mapping.twist_of(k) == (v, w)
        assert mapping.action_of(*mapping.twist_of(k)).tolist() == [k]


@pytest.mark.parametrize("v, w, nearest", [
    (0.9, 0.2, FORWARD), (-0.6, 0.0, BACKWARD), (0.1, 2.0, LEFT), (0.2, -2.0, RIGHT), (-0.4, 0.0, STOP),  # 1 m/s weighs like 3 rad/s
    (5.0, 0.0, FORWARD), (1e308, -1e308, FORWARD), (0.5, 0.0, STOP)])  # out of the table's range; a tie goes to the lower index
def test_a_twist_maps_to_the_nearest_move(v, w, nearest):
    assert TableMapping.navigation(1.0, 3.0).action_of(v, w).tolist() == [nearest]


def test_grid_mapping_round_trips_the_two_vector():
    mapping = GridMapping((-1.0, -3.0), (1.0, 3.0), bins=4)
    assert mapping.action_space == GridActions((-1.0, -3.0), (1.0, 3.0), 4)
    for v, w in ((0.3, -2.5), (1.0, 3.0), (-7.0, 0.0)):
        assert mapping.action_of(v, w).tolist() == [v, w] and mapping.twist_of(mapping.action_of(v, w)) == (v, w)


@pytest.mark.parametrize("table", [[[0, 0], [0, 0]], [[0, np.nan]], np.zeros((0, 2)), [[1, 2, 3]]])
def test_bad_tables_are_refused(table):
    with pytest.raises(ValueError, match="twist table"):
        TableMapping(table)


def test_no_state_and_a_stale_state_give_a_zero_twist_with_the_timeout_itself_still_fresh():
    f = table_filter(timeout=0.5)
    answer = f.on_twist(twist(1.0), now=3.0)
    assert answer.stale and answer.twist.tolist() == [0.0] * 6 and answer.decision is None
    assert f.on_state(state(cost=0.0), now=10.0) is None
    assert f.on_twist(twist(1.0), now=10.5).twist.tolist() == twist(1.0).tolist()  # age exactly 0.5: fresh
    late = f.on_twist(twist(1.0), now=np.nextafter(10.5, 11.0))
    assert late.stale and late.twist.tolist() == [0.0] * 6
    assert f.on_twist(twist(1.0), now=9.0).stale  # a receive time in the future is not trusted either
    assert f.counts == {"stale": 3, "safe": 1, "shielded": 0, "refused": 0, "disabled": 0}


def test_in_danger_a_forward_twist_becomes_the_only_recovery_and_backward_is_kept():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    f.on_state(state(cost=0.8), now=0.0)
    replaced = f.on_twist(twist(1.0, 0.0), now=0.1)
    assert replaced.twist.tolist() == twist(-1.0).tolist()
    assert replaced.decision.reason is Reason.REPLACED and replaced.decision.action == BACKWARD
    assert f.report(replaced) == {"episode": 0, "step": 0, "reason": "replaced", "cluster": 0, "candidates": 1,
                                  "proposed": [1.0], "executed": [2.0]}
    kept = f.on_twist(twist(-0.9, 0.1), now=0.2)  # nearest move: backward, which A holds: sent exactly as it came
    assert kept.decision.reason is Reason.PROPOSED_KEPT and kept.twist.tolist() == twist(-0.9, 0.1).tolist()


def test_a_safe_state_passes_every_twist_through_unchanged_and_never_asks_the_shield():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    f.on_state(state(cost=0.49), now=0.0)
    odd = np.array([0.7, 0.1, -0.2, 0.3, 0.4, 1.1])
    answer = f.on_twist(odd, now=0.0)
    assert answer.status == "safe" and answer.twist.tolist() == odd.tolist()
    assert answer.decision.reason is Reason.NOT_IN_DANGER and answer.executed.tolist() == [FORWARD]
    assert sum(f.shield.counts.values()) == 0


def test_refused_inputs_are_counted_by_cause_and_never_reach_the_shield():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    assert f.on_state(state(cost=0.9), now=0.0) is None
    assert f.on_state(state(step=1, cost=1.5), now=0.1) == "cost_range"
    no_obs = state(step=1, cost=0.9)
    no_obs.observation = []
    assert f.on_state(no_obs, now=0.1) is None  # b_t and no observation
    short = state(step=2, cost=0.9)
    short.feature = [0.5]
    assert f.on_state(short, now=0.2) == "feature_size"  # b_t cut short
    assert f.on_state(state(step=2, feature=[np.nan, 0.0]), now=0.2) == "state_non_finite"
    assert f.on_state(state(step=2, feature=[1e39, 0.0]), now=0.2) == "state_non_finite"  # inf as float32
    assert f.on_state(state(step=2, reward=np.inf), now=0.2) == "state_non_finite"
    assert f.on_state(state(step=1, cost=0.1), now=0.2) == "state_order"  # step 1 again
    nan = f.on_twist(twist(np.nan), now=0.2)
    assert nan.status == "refused" and nan.refused == "twist_non_finite" and nan.twist.tolist() == [0.0] * 6
    assert f.on_twist(np.zeros(3), now=0.2).refused == "twist_shape"
    assert f.refused == {**dict.fromkeys(REFUSAL_CAUSES, 0), "cost_range": 1, "feature_size": 1, "state_non_finite": 3,
                         "state_order": 1, "twist_non_finite": 1, "twist_shape": 1}
    assert sum(f.shield.counts.values()) == 0 and len(f.shield.buffer) == 1
    assert (f.state.step, f.received_at) == (1, 0.1)  # the last accepted state is kept, aging


def test_a_recovery_is_stored_with_the_executed_action_and_used_after_the_episode():
    f = table_filter()
    f.on_state(state(cost=0.9, feature=[1.0, 1.0]), now=0.0)
    proposed = f.on_twist(twist(0.0, -2.5), now=0.01)  # D empty: no candidate, the turn right goes out
    assert proposed.decision.reason is Reason.NO_CANDIDATE and proposed.executed.tolist() == [RIGHT]
    f.on_state(state(step=1, cost=0.2, reward=0.75, feature=[0.0, 0.0]), now=0.05)  # c 0.9 -> 0.2: a recovery
    stored = f.shield.buffer.view()
    assert stored.features.tolist() == [[1.0, 1.0]] and stored.actions.tolist() == [[RIGHT]] and stored.rewards.tolist() == [0.75]
    assert [a.tolist() for _, a, _ in f.last_stored] == [[RIGHT]]
    f.on_state(state(step=2, cost=0.9, terminated=True), now=0.1)  # no Twist since step 1: nothing to record
    assert len(f.shield.buffer) == 1 and f.episodes_finished == 1
    f.on_state(state(episode=1, cost=0.9, feature=[1.0, 1.0]), now=0.2)
    assert f.on_twist(twist(1.0), now=0.3).twist.tolist() == twist(0.0, -3.0).tolist()  # the clusters were rebuilt


def test_a_new_episode_id_ends_an_episode_that_never_ended():
    f = table_filter()
    f.on_state(state(episode=4, step=7, cost=0.1), now=0.0)
    f.on_state(state(episode=5, step=0, cost=0.1), now=0.1)
    assert f.episodes_finished == 1


def test_grid_mapping_replaces_with_the_stored_two_vector():
    mapping = GridMapping((-1.0, -3.0), (1.0, 3.0), bins=10)
    shield = SafetyShield(2, mapping.action_space, ShieldConfig(cluster_rule="brute_force"))
    shield.buffer.add(FEATURE, [-0.5, 1.5], 1.0)
    shield.end_episode()
    f = TwistFilter(shield, mapping)
    f.on_state(state(cost=0.7), now=0.0)
    assert f.on_twist(twist(0.8, 0.0), now=0.0).twist.tolist() == twist(-0.5, 1.5).tolist()
    assert f.on_twist(twist(-0.45, 1.4), now=0.0).decision.reason is Reason.PROPOSED_KEPT  # same grid bucket


@pytest.mark.parametrize("timeout", [0.0, -1.0, float("nan"), float("inf"), True, "0.5"])
def test_a_bad_state_timeout_is_refused(timeout):
    with pytest.raises(ValueError, match="state_timeout"):
        table_filter(timeout=timeout)


def test_a_mapping_of_another_space_is_refused():
    shield = SafetyShield(2, DiscreteActions(3))
    with pytest.raises(ValueError, match="differs"):
        TwistFilter(shield, TableMapping.navigation())


finite = st.floats(allow_nan=False, allow_infinity=False)
anything = st.floats(allow_nan=True, allow_infinity=True)


@settings(max_examples=200, deadline=None)
@given(v=finite, w=finite, speed=st.floats(0.01, 10.0), rate=st.floats(0.01, 10.0))
def test_any_finite_twist_maps_to_a_table_entry(v, w, speed, rate):
    mapping = TableMapping.navigation(speed, rate)
    (k,) = mapping.action_of(v, w)
    assert k in range(5) and mapping.twist_of(k) in [tuple(row) for row in mapping.table.tolist()]


@settings(max_examples=200, deadline=None)
@given(v=st.floats(-100, 100), w=st.floats(-100, 100))
def test_the_chosen_move_is_the_nearest_in_table_units(v, w):
    mapping = TableMapping.navigation(1.0, 3.0)
    distances = np.linalg.norm((mapping.table - [v, w]) / [1.0, 3.0], axis=1)
    (k,) = mapping.action_of(v, w)
    assert distances[int(k)] <= distances.min() * (1 + 1e-12) + 1e-300


@settings(max_examples=200, deadline=None)
@given(values=st.lists(anything, min_size=6, max_size=6), cost=st.floats(0.0, 1.0), now=st.floats(0.0, 1.0))
def test_the_published_twist_is_always_finite(values, cost, now):
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    f.on_state(state(cost=cost), now=0.0)
    answer = f.on_twist(values, now=now)
    assert answer.twist.shape == (6,) and np.isfinite(answer.twist).all()
    clamped = np.clip(values, [-1.0] * 3 + [-3.0] * 3, [1.0] * 3 + [3.0] * 3).tolist()
    allowed = ([0.0] * 6,) if answer.status in ("refused", "stale") else (clamped, twist(-1.0).tolist())
    assert answer.twist.tolist() in allowed


# -- output limits (issue 20): max_linear / max_angular ------------------------------------------
HUGE = 1e300
CAPS = [DEFAULT_MAX_LINEAR] * 3 + [DEFAULT_MAX_ANGULAR] * 3  # [1, 1, 1, 3, 3, 3]


def test_the_default_caps_are_the_default_mappings_reach():
    assert (DEFAULT_MAX_LINEAR, DEFAULT_MAX_ANGULAR) == (1.0, 3.0)
    assert mapping_reach(TableMapping.navigation()) == (1.0, 3.0) == mapping_reach(GridMapping())
    assert mapping_reach(TableMapping.navigation(0.26, 1.82)) == (0.26, 1.82)
    assert mapping_reach(GridMapping((-0.5, -4.0), (2.0, 1.0))) == (2.0, 4.0)
    assert limits_note(TableMapping.navigation(), 1.0, 3.0) is None  # defaults: nothing the mapping commands is cut
    assert limits_note(TableMapping.navigation(), 5.0, 9.0) is None
    assert limits_note(GridMapping(), 0.5, 3.0) == "max_linear 0.5 is below the mapping's 1 m/s: those commands go out clamped"
    assert limits_note(TableMapping.navigation(), 0.5, 2.0) == ("max_linear 0.5 is below the mapping's 1 m/s; max_angular 2 "
                                                                "is below the mapping's 3 rad/s: those commands go out clamped")


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_huge_twist_in_a_safe_state_goes_out_exactly_at_the_caps(sign):
    f = table_filter()
    f.on_state(state(cost=0.1), now=0.0)
    answer = f.on_twist([sign * HUGE] * 6, now=0.0)
    assert answer.status == "safe" and answer.clamped and answer.twist.tolist() == [sign * c for c in CAPS]
    assert answer.proposed.tolist() == [FORWARD if sign > 0 else BACKWARD]  # judged clamped: (1, 3) ties forward/left
    assert f.clamped == 1 and f.counts["safe"] == 1


@pytest.mark.parametrize("sign, move", [(1.0, FORWARD), (-1.0, BACKWARD)])
def test_a_huge_kept_proposal_goes_out_exactly_at_the_caps(sign, move):
    f = table_filter(recoveries=[(FEATURE, FORWARD, 1.0), (FEATURE, BACKWARD, 1.0)])
    f.on_state(state(cost=0.9), now=0.0)
    answer = f.on_twist([sign * HUGE] * 6, now=0.0)
    assert answer.status == "shielded" and answer.decision.reason is Reason.PROPOSED_KEPT
    assert answer.twist.tolist() == [sign * c for c in CAPS] and answer.executed.tolist() == [move]
    assert answer.clamped and f.clamped == 1


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_huge_twist_in_the_grid_mapping_is_judged_clamped_and_goes_out_at_the_caps(sign):
    f = grid_filter(recoveries=[(FEATURE, [sign * 0.45, sign * 1.9], 1.0)], max_linear=0.5, max_angular=2.0)
    f.on_state(state(cost=0.9), now=0.0)
    kept = f.on_twist([sign * HUGE] * 6, now=0.0)  # clamped to (0.5, 2.0): the stored move's bucket (not the edge's)
    assert kept.decision.reason is Reason.PROPOSED_KEPT and kept.proposed.tolist() == [sign * 0.5, sign * 2.0]
    assert kept.twist.tolist() == [sign * 0.5] * 3 + [sign * 2.0] * 3 and kept.clamped


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_a_stale_zero_stays_zero_and_a_refused_huge_twist_is_zero(sign):
    f = table_filter(max_linear=0.25, max_angular=0.5)
    stale = f.on_twist([sign * HUGE] * 6, now=0.0)
    assert stale.stale and bits(stale.twist) == bits([0.0] * 6) and not stale.clamped
    refused = f.on_twist([sign * HUGE] * 5 + [sign * np.inf], now=0.0)
    assert refused.refused == "twist_non_finite" and bits(refused.twist) == bits([0.0] * 6)
    assert f.clamped == 0


def test_a_replacement_beyond_a_lowered_cap_goes_out_clamped_as_the_shields_move():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)], max_linear=0.4, max_angular=3.0)
    f.on_state(state(cost=0.9), now=0.0)
    answer = f.on_twist(twist(0.3, 2.9), now=0.0)  # in the limits; nearest move: left, not in A
    assert answer.decision.reason is Reason.REPLACED and answer.twist.tolist() == twist(-0.4).tolist()
    assert answer.executed.tolist() == [BACKWARD] and answer.clamped and f.clamped == 1  # the backward move, slowed
    f.on_state(state(step=1, cost=0.1, reward=0.5), now=0.1)
    assert [a.tolist() for _, a, _ in f.last_stored] == [[BACKWARD]]  # a_t is the shield's move


@pytest.mark.parametrize("values", [
    [0.5, -0.0, 5e-324, -0.999999, 0.0, 2.999999],
    [1.0, -1.0, 1.0, -3.0, 3.0, -3.0],  # exactly at the caps: in the limits
    [np.nextafter(1.0, 0.0), 0.1, -0.2, 0.3, -np.nextafter(3.0, 0.0), 1.1]])
@pytest.mark.parametrize("cost", [0.1, 0.9])
def test_a_twist_within_the_limits_goes_out_bit_identical(values, cost):
    f = table_filter(recoveries=[(FEATURE, move, 1.0) for move in range(5)])  # every move in A: kept in danger
    f.on_state(state(cost=cost), now=0.0)
    answer = f.on_twist(values, now=0.0)
    assert answer.status == ("safe" if cost < 0.5 else "shielded") and answer.decision.intervened is False
    assert bits(answer.twist) == bits(values) and not answer.clamped and f.clamped == 0


def test_lowered_caps_apply_from_the_next_twist_and_a_refused_set_changes_nothing():
    f = table_filter()
    f.on_state(state(cost=0.1), now=0.0)
    assert f.on_twist(twist(0.8, -2.0), now=0.0).twist.tolist() == twist(0.8, -2.0).tolist()
    f.set_limits(0.5, 1.5)
    assert f.on_twist(twist(0.8, -2.0), now=0.0).twist.tolist() == twist(0.5, -1.5).tolist()
    with pytest.raises(ValueError, match="max_angular"):
        f.set_limits(0.2, 0.0)
    assert (f.max_linear, f.max_angular) == (0.5, 1.5)
    assert f.on_twist([HUGE] * 6, now=0.0).twist.tolist() == [0.5] * 3 + [1.5] * 3 and f.clamped == 2


BAD_LIMITS = [0.0, -0.0, -1.0, -1e-300, float("nan"), float("inf"), float("-inf"), True, "1.0", None]


@pytest.mark.parametrize("value", BAD_LIMITS)
@pytest.mark.parametrize("name", ["max_linear", "max_angular"])
def test_a_bad_limit_is_refused_in_one_line(name, value):
    limits = {"max_linear": 1.0, "max_angular": 3.0, name: value}
    for attempt in (lambda: check_limits(**limits), lambda: table_filter(**limits)):
        with pytest.raises(ValueError, match=f"^{name} must be a finite number of ") as error:
            attempt()
        assert "\n" not in str(error.value)
    assert check_limits(2, np.float32(0.5)) == (2.0, 0.5)


huge_or_finite = st.one_of(finite, st.sampled_from([HUGE, -HUGE, 1e308, -1e308, 5e-324, -0.0]))


@settings(max_examples=300, deadline=None)
@given(values=st.lists(huge_or_finite, min_size=6, max_size=6), cost=st.floats(0.0, 1.0),
       max_linear=st.floats(1e-3, 1e3), max_angular=st.floats(1e-3, 1e3), kind=st.sampled_from(["table", "grid"]),
       now=st.sampled_from([0.0, 0.4, 0.6]))
def test_every_output_is_within_the_limits_and_is_the_clamped_input_unless_replaced(values, cost, max_linear, max_angular,
                                                                                   kind, now):
    if kind == "table":
        f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)], max_linear=max_linear, max_angular=max_angular)
    else:
        f = grid_filter(recoveries=[(FEATURE, [-0.5, 1.5], 1.0)], max_linear=max_linear, max_angular=max_angular)
    f.on_state(state(cost=cost), now=0.0)
    answer = f.on_twist(values, now=now)
    cap = np.array([max_linear] * 3 + [max_angular] * 3)
    assert (np.abs(answer.twist) <= cap).all()
    clamped = np.clip(values, -cap, cap)
    if answer.stale:
        assert bits(answer.twist) == bits([0.0] * 6)
    elif not answer.decision.intervened:
        assert bits(answer.twist) == bits(clamped)
        assert answer.proposed.tolist() == f.mapping.action_of(clamped[0], clamped[5]).tolist()
    else:
        expected = np.zeros(6)
        expected[[0, 5]] = f.mapping.twist_of(answer.decision.action)
        assert bits(answer.twist) == bits(np.clip(expected, -cap, cap))
        assert answer.executed.tolist() == np.atleast_1d(answer.decision.action).tolist()  # the shield's action
    replacement_cut = answer.decision is not None and answer.decision.intervened and bool(
        (np.abs(f.mapping.twist_of(answer.decision.action)) > cap[[0, 5]]).any())
    assert answer.clamped == (not answer.stale and (bool((np.abs(values) > cap).any()) or replacement_cut))
    assert f.clamped == answer.clamped


def test_the_state_is_taken_from_its_copy_of_a_step_batch():
    f = table_filter()
    batch = StepBatch(steps=[state(episode=k, cost=0.1 * k) for k in range(3)])
    for k, entry in enumerate(batch.steps):
        entry.copy = k
    assert f.on_state_batch(batch, 2, now=0.0) is None and (f.state.episode, f.state.cost, f.state.copy) == (2, 0.2, 2)
    assert f.on_state_batch(batch, 3, now=0.1) == "batch_copy"  # no entry 3
    batch.steps[1].copy = 0
    assert f.on_state_batch(batch, 1, now=0.1) == "batch_copy"  # out of copy order
    assert f.refused["batch_copy"] == 2 and f.received_at == 0.0


# --- issue 23: no lock-out, and an off switch ------------------------------------------------
def test_a_new_episode_whose_first_states_were_lost_is_adopted_after_three_consistent_states():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    for step in range(3):
        assert f.on_state(state(episode=0, step=step, cost=0.1), now=0.01 * step) is None
    # episode 1's first delivered state is step 3: refused twice, adopted at the third consistent one
    assert f.on_state(state(episode=1, step=3, cost=0.8), now=0.1) == "state_order"
    assert f.on_state(state(episode=1, step=4, cost=0.8), now=0.2) == "state_order"
    assert f.state.episode == 0 and f.resyncs == 0
    assert f.on_state(state(episode=1, step=6, cost=0.8), now=0.3) is None  # skipping ahead still follows
    assert (f.state.episode, f.state.step, f.resyncs, f.refused["state_order"], f.episodes_finished) == (1, 6, 1, 2, 1)
    assert f.on_twist(twist(1.0), now=0.35).decision.reason is Reason.REPLACED  # filtering again, not stale
    assert f.on_state(state(episode=1, step=7, cost=0.8), now=0.4) is None and f.resyncs == 1


def test_a_restarted_state_source_is_adopted_and_no_transition_spans_the_restart():
    f = table_filter()
    for step in range(10):
        f.on_state(state(episode=0, step=step, cost=0.9), now=0.01 * step)
        f.on_twist(twist(0.0, -2.5), now=0.01 * step + 0.005)
    assert [f.on_state(state(episode=0, step=step, cost=0.1), now=0.2 + step) for step in range(3)] == \
        ["state_order", "state_order", None]
    assert f.resyncs == 1 and f.episodes_finished == 1 and f.state.step == 2
    assert len(f.shield.buffer) == 0  # 0.9 -> 0.1 across the restart is not a recovery


def test_a_broken_run_of_refused_states_does_not_resync():
    f = table_filter()
    f.on_state(state(episode=0, step=5, cost=0.1), now=0.0)
    causes = [f.on_state(state(episode=0, step=s, cost=0.1), now=0.1) for s in (1, 3, 2, 1)]
    assert causes == ["state_order"] * 4 and f.resyncs == 0 and f.state.step == 5


def test_switched_off_the_twist_goes_out_unchanged_and_a_malformed_one_is_still_refused():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    f.on_state(state(cost=0.8), now=0.0)
    f.set_enabled(False)
    fast = twist(5.0, 9.0)  # beyond both caps, and forward in danger: passed exactly as it came
    answer = f.on_twist(fast, now=0.1)
    assert answer.status == "disabled" and answer.decision is None and bits(answer.twist) == bits(fast)
    assert f.state_report(answer) == {"status": "disabled", "reason": "disabled", "refused": None, "clamped": False,
                                      "enabled": False, "episode": 0, "step": 0, "cluster": -1, "candidates": 0}
    assert f.on_twist(twist(float("nan")), now=0.2).status == "refused"
    assert f.on_twist(fast, now=9.0).status == "disabled"  # no staleness either: the filter is out of the loop
    assert f.counts["disabled"] == 2 and f.shield.counts["replaced"] == 0
    f.set_enabled(True)
    back = f.on_twist(twist(1.0), now=0.3)
    assert back.decision.reason is Reason.REPLACED and f.state_report(back)["reason"] == "replaced"


def test_a_toggle_can_switch_filtering_off_only_when_allowed():
    f = table_filter(recoveries=[(FEATURE, BACKWARD, 1.0)])
    assert f.request_enabled(False, allow_off=False) == (
        False, "refused: allow_toggle is false, so ~/toggle cannot switch filtering off "
               "(start with -p allow_toggle:=true)")
    assert f.enabled and f.toggles_refused == 1
    assert f.request_enabled(True, allow_off=False) == (True, "cmd_vel shield enabled")  # on is always allowed
    assert f.enabled and f.toggles_refused == 1
    assert f.request_enabled(False, allow_off=True) == (True, "cmd_vel shield disabled")
    assert not f.enabled and f.toggles_refused == 1
