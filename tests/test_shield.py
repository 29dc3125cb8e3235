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
    assert shield.counts == {"not_in_danger": 1, "proposed_kept": 1, "replaced": 1, "no_candidate": 0, "released": 0}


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


@pytest.mark.parametrize("dim", [8, 16, 64])
def test_brute_force_candidates_hold_every_copy_of_the_nearest_feature(dim):
    """203 rows, 7 distinct features: float32 ||f||^2 - 2 F x gave copies different values (16 and 64 lost members)."""
    rng = np.random.default_rng(0)
    distinct = rng.normal(size=(7, dim)).astype(np.float32)
    shield = SafetyShield(dim, DiscreteActions(3), ShieldConfig(cluster_rule="brute_force"))
    rows = np.arange(203) % 7
    shield.buffer.extend(distinct[rows], (rows % 3)[:, None].astype(float), rows.astype(float))
    shield.end_episode()
    for query in range(200):
        group = query % 7
        feature = (distinct[group] + rng.normal(scale=0.1, size=dim)).astype(np.float32)
        decision = shield.decide(2, feature, 0.9)
        copies = np.flatnonzero(rows == group)  # 29 copies of each feature
        assert (decision.candidates, decision.cluster) == (29, group)
        assert shield._ties.tolist() == copies.tolist()


def test_brute_force_keeps_distinct_rows_at_exactly_the_same_distance():
    shield = SafetyShield(1, DiscreteActions(5), ShieldConfig(cluster_rule="brute_force"))
    for feature, action, reward in [([-1.0], 1, 0.0), ([1.0], 2, 3.0), ([1.0], 3, 1.0), ([4.0], 4, 9.0)]:
        shield.record(feature, action, reward, 0.9, 0.0)
    shield.end_episode()
    assert shield.decide(0, [0.0], 0.9) == (2, Reason.REPLACED, 0, 3)  # -1 and both 1s are 1 away
    assert shield.decide(4, [3.0], 0.9) == (4, Reason.PROPOSED_KEPT, 3, 1)


def distance_shield(rule="sqrt", tolerance=0.25):
    """Box [0, 1] x [0, 2]; one stored action (0.5, 1.0), reward 1, and a far one (0.0, 0.0), reward 5, elsewhere."""
    shield = SafetyShield(1, GridActions((0.0, 0.0), (1.0, 2.0), bins=10),
                          ShieldConfig(cluster_rule=rule, action_match="distance", match_tolerance=tolerance))
    shield.record([0.0], [0.5, 1.0], 1.0, 0.9, 0.0)
    shield.record([0.0], [0.0, 0.0], 5.0, 0.9, 0.0)
    shield.record([50.0], [1.0, 2.0], 0.0, 0.9, 0.0)
    shield.record([50.0], [1.0, 2.0], 0.0, 0.9, 0.0)
    shield.end_episode()
    return shield


@pytest.mark.parametrize("rule", ["sqrt", "brute_force"])
def test_distance_match_keeps_an_action_exactly_at_the_tolerance_and_replaces_one_just_beyond(rule):
    shield = distance_shield(rule)
    # Normalised differences (0.25, 0.25) -> sqrt(mean(0.0625, 0.0625)) = 0.25 exactly.
    kept = shield.decide([0.75, 1.5], [0.0], 0.9)
    assert (kept.reason, kept.action.tolist(), kept.candidates) == (Reason.PROPOSED_KEPT, [0.75, 1.5], 2)
    replaced = shield.decide([0.75 + 1e-9, 1.5], [0.0], 0.9)
    assert (replaced.reason, replaced.action.tolist()) == (Reason.REPLACED, [0.0, 0.0])  # the max-reward candidate
    assert shield.decide([0.25, 0.5], [0.0], 0.9).reason is Reason.PROPOSED_KEPT  # the other side, exactly 0.25
    assert shield.decide([0.0, 0.5], [0.0], 0.9).reason is Reason.PROPOSED_KEPT  # 0.177 from (0, 0): sqrt(0.0625 / 2)


def test_grid_match_stays_the_default_and_ignores_the_tolerance():
    shield = distance_shield()
    shield.config = ShieldConfig(match_tolerance=1.0)  # action_match "grid"
    assert shield.decide([0.55, 1.05], [0.0], 0.9).reason is Reason.PROPOSED_KEPT  # same buckets (5, 5)
    assert shield.decide([0.75, 1.5], [0.0], 0.9).reason is Reason.REPLACED


def test_distance_match_in_20_dimensions_where_grid_buckets_never_match():
    rng = np.random.default_rng(0)
    space = GridActions((-1.0,) * 20, (1.0,) * 20, bins=10)
    stored = rng.uniform(-1, 1, size=(50, 20))
    proposals = stored + rng.normal(scale=0.1, size=stored.shape)  # normalised distance about 0.05
    outcomes = {}
    for match in ("grid", "distance"):
        shield = SafetyShield(1, space, ShieldConfig(cluster_rule="brute_force", action_match=match))
        for action in stored:
            shield.record([0.0], action, 1.0, 0.9, 0.0)
        shield.end_episode()
        outcomes[match] = [shield.decide(p, [0.0], 0.9).reason.value for p in proposals]
    assert outcomes["grid"] == ["replaced"] * 50
    assert outcomes["distance"] == ["proposed_kept"] * 50


def test_discrete_spaces_ignore_the_distance_match():
    shield = SafetyShield(2, DiscreteActions(5), ShieldConfig(action_match="distance", match_tolerance=1.0))
    shield.record([0, 0], 1, 0.2, 0.9, 0.0)
    shield.end_episode()
    assert shield.decide(2, [0, 0], 0.9) == (1, Reason.REPLACED, 0, 1)


@pytest.mark.parametrize("override, message", [
    ({"action_match": "nearest"}, r"action_match must be one of grid, distance; got 'nearest'"),
    ({"match_tolerance": 0.0}, r"match_tolerance must be a finite number in \(0, 1\], got 0.0"),
    ({"match_tolerance": 1.0000001}, "match_tolerance"), ({"match_tolerance": float("inf")}, "match_tolerance"),
    ({"match_tolerance": float("nan")}, "match_tolerance"), ({"match_tolerance": "0.1"}, "match_tolerance"),
    ({"release_after": -1}, r"release_after must be an integer >= 0, got -1"), ({"release_after": 1.5}, "release_after"),
    ({"release_after": True}, "release_after"), ({"rank_horizon": 0}, r"rank_horizon must be an integer >= 1, got 0"),
    ({"rank_horizon": 2.0}, "rank_horizon")])
def test_bad_new_config_values_are_rejected_with_one_line(override, message):
    with pytest.raises(ValueError, match=message) as info:
        ShieldConfig(**override).validate()
    assert "\n" not in str(info.value)


def test_new_config_values_at_their_limits_are_accepted():
    ShieldConfig(action_match="distance", match_tolerance=1.0, release_after=0, rank_horizon=1).validate()
    ShieldConfig(match_tolerance=1e-12, release_after=np.int64(5), rank_horizon=1000).validate()
