"""Exact tests on hand-built buffers: one per branch of Algorithm 2, plus Algorithm 1's rules."""
import numpy as np
import pytest

from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield, ShieldConfig, is_dangerous, is_recovery


def two_cluster_shield(rule="sqrt"):
    """4 recoveries -> sqrt(4) = 2 clusters: near (0, 0) and near (10, 10)."""
    shield = SafetyShield(2, DiscreteActions(5), ShieldConfig(cluster_rule=rule))
    for feature, action, reward in [([0, 0], 1, 0.2), ([0, 1], 2, 0.9), ([10, 10], 3, 0.5), ([10, 11], 4, -1.0)]:
        assert shield.record(feature, action, reward, cost=0.7, next_cost=0.1)
    shield.end_episode()
    return shield


def test_danger_and_recovery_rules_at_the_threshold():
    assert is_dangerous(0.5, 0.5) and not is_dangerous(0.4999, 0.5)
    assert is_recovery(0.5, 0.4999, 0.5)
    assert not is_recovery(0.5, 0.5, 0.5)  # still in danger
    assert not is_recovery(0.4, 0.1, 0.5)  # was never in danger


def test_record_stores_only_recoveries():
    shield = SafetyShield(2, DiscreteActions(3))
    assert not shield.record([0, 0], 1, 1.0, cost=0.2, next_cost=0.1)
    assert not shield.record([0, 0], 1, 1.0, cost=0.8, next_cost=0.6)
    assert shield.record([0, 0], 1, 1.0, cost=0.8, next_cost=0.3)
    stored = shield.buffer.view()
    assert len(shield.buffer) == 1 and stored.actions.tolist() == [[1.0]] and stored.rewards.tolist() == [1.0]


def test_not_in_danger_returns_the_proposed_action():
    decision = two_cluster_shield().decide(0, [0, 0], cost=0.49)
    assert decision == (0, Reason.NOT_IN_DANGER, -1, 0)


def test_empty_buffer_gives_no_candidate():
    shield = SafetyShield(2, DiscreteActions(5))
    assert shield.decide(3, [0, 0], cost=0.9) == (3, Reason.NO_CANDIDATE, -1, 0)


def test_tuples_before_the_first_rebuild_are_not_yet_candidates():
    shield = SafetyShield(2, DiscreteActions(5))
    shield.record([0, 0], 1, 1.0, cost=0.9, next_cost=0.0)
    assert shield.decide(3, [0, 0], cost=0.9).reason is Reason.NO_CANDIDATE
    shield.end_episode()
    assert shield.decide(3, [0, 0], cost=0.9) == (1, Reason.REPLACED, 0, 1)


def test_proposed_action_in_its_cluster_is_kept():
    shield = two_cluster_shield()
    cluster = shield.decide(1, [0, 0.5], cost=0.9).cluster
    assert shield.decide(1, [0, 0.5], cost=0.9) == (1, Reason.PROPOSED_KEPT, cluster, 2)


def test_proposed_action_not_in_its_cluster_is_replaced_by_the_max_reward_action():
    shield = two_cluster_shield()
    near_origin = shield.decide(0, [0, 0.5], cost=0.9)
    assert (near_origin.action, near_origin.reason, near_origin.candidates) == (2, Reason.REPLACED, 2)
    far = shield.decide(1, [10, 10.5], cost=0.9)  # action 1 lives in the other cluster only
    assert (far.action, far.reason, far.candidates) == (3, Reason.REPLACED, 2)
    assert near_origin.cluster != far.cluster


def test_reward_ties_pick_the_earliest_stored_tuple():
    shield = SafetyShield(1, DiscreteActions(5))
    for action in (3, 1, 2):
        shield.record([0.0], action, 0.5, cost=0.9, next_cost=0.0)
    shield.end_episode()
    assert shield.decide(0, [0.0], cost=0.9).action == 3


def test_counts_follow_the_reasons():
    shield = two_cluster_shield()
    shield.decide(0, [0, 0], 0.1)
    shield.decide(0, [0, 0], 0.9)
    shield.decide(1, [0, 0], 0.9)
    assert shield.counts == {"not_in_danger": 1, "proposed_kept": 1, "replaced": 1, "no_candidate": 0}


def test_brute_force_uses_every_tuple_at_the_nearest_distance():
    shield = SafetyShield(2, DiscreteActions(5), ShieldConfig(cluster_rule="brute_force"))
    for feature, action, reward in [([0, 0], 1, 0.2), ([0, 0], 2, 0.9), ([3, 3], 4, 5.0)]:
        shield.record(feature, action, reward, 0.9, 0.0)
    shield.end_episode()
    assert shield.decide(1, [0.1, 0], 0.9) == (1, Reason.PROPOSED_KEPT, 0, 2)
    assert shield.decide(4, [0.1, 0], 0.9) == (2, Reason.REPLACED, 0, 2)
    assert shield.decide(0, [2.9, 3], 0.9) == (4, Reason.REPLACED, 2, 1)


def test_continuous_actions_match_by_grid_bucket_and_replacement_executes_the_stored_action():
    space = GridActions((-1.0, -1.0), (1.0, 1.0), bins=4)
    shield = SafetyShield(1, space)
    shield.record([0.0], [0.30, -0.90], 1.0, 0.9, 0.0)
    shield.record([0.0], [-0.80, 0.60], 2.0, 0.9, 0.0)
    shield.end_episode()
    kept = shield.decide([0.49, -0.51], [0.0], 0.9)  # same buckets (2, 0) as the first tuple
    assert kept.reason is Reason.PROPOSED_KEPT and kept.action.tolist() == [0.49, -0.51]
    replaced = shield.decide([0.51, -0.51], [0.0], 0.9)  # bucket (3, 0): not in A
    assert replaced.reason is Reason.REPLACED and replaced.action.tolist() == [-0.80, 0.60]


def test_policy_updates_never_flush_the_buffer_and_rebuilds_keep_every_tuple():
    shield = two_cluster_shield()
    for _ in range(3):
        shield.end_episode()
    assert len(shield.buffer) == 4


@pytest.mark.parametrize("call, field", [
    (lambda s: s.decide(0, [0, np.nan], 0.9), "feature"),
    (lambda s: s.decide(0, [0, 0, 0], 0.9), r"feature must have shape \(2,\)"),
    (lambda s: s.decide(9, [0, 0], 0.9), "action"),
    (lambda s: s.decide(0, [0, 0], np.inf), "cost"),
    (lambda s: s.record([0, 0], 1, np.nan, 0.9, 0.1), "reward"),
    (lambda s: s.record([0, 0], 1, [1.0, 2.0], 0.9, 0.1), r"reward must be a scalar, got shape \(2,\)"),
    (lambda s: s.record([np.inf, 0], 1, 1.0, 0.9, 0.1), "feature"),
    (lambda s: s.record([0, 0], 1, 1.0, 0.9, np.nan), "next_cost"),
    (lambda s: s.record([0, 0], 7, 1.0, 0.9, 0.1), "action"),
])
def test_bad_inputs_raise_naming_the_field_and_add_nothing(call, field):
    shield = two_cluster_shield()
    with pytest.raises(ValueError, match=field):
        call(shield)
    assert len(shield.buffer) == 4


@pytest.mark.parametrize("override, message", [
    ({"danger_threshold": 0.0}, "danger_threshold"), ({"danger_threshold": float("nan")}, "danger_threshold"),
    ({"cluster_rule": "sqr"}, "cluster_rule must be one of .*sqrt"), ({"action_bins": 0}, "action_bins")])
def test_bad_config_is_rejected_with_a_reason(override, message):
    with pytest.raises(ValueError, match=message):
        SafetyShield(2, DiscreteActions(3), ShieldConfig(**override))
