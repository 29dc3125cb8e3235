"""Hypothesis properties of Algorithm 2 on random buffers."""
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, GridActions, Reason, SafetyShield, ShieldConfig

RULES = ["sqrt", "pow_1_10", "cbrt", "pow_8_10", "brute_force"]


@st.composite
def filled_shield(draw, continuous=False, match="grid"):
    n = draw(st.integers(1, 40))
    dim = draw(st.integers(1, 4))
    rule = draw(st.sampled_from(RULES))
    seed = draw(st.integers(0, 2**16))
    rng = np.random.default_rng(seed)
    # Few distinct feature values so duplicates and ties occur.
    features = rng.integers(-2, 3, size=(n, dim)).astype(float)
    rewards = rng.integers(-3, 4, size=n).astype(float)
    if continuous:
        space = GridActions((-1.0,) * 2, (1.0,) * 2, bins=3)
        actions = rng.uniform(-1, 1, size=(n, 2))
    else:
        space = DiscreteActions(4)
        actions = rng.integers(0, 4, size=(n, 1)).astype(float)
    tolerance = draw(st.sampled_from([0.05, 0.1, 0.3, 1.0]))
    shield = SafetyShield(dim, space, ShieldConfig(cluster_rule=rule, seed=seed, action_match=match, match_tolerance=tolerance))
    for feature, action, reward in zip(features, actions, rewards):
        shield.record(feature, action if continuous else int(action[0]), reward, 0.9, 0.1)
    shield.end_episode()
    query = rng.integers(-2, 3, size=dim).astype(float) + rng.normal(scale=0.3, size=dim)
    proposed = rng.uniform(-1, 1, size=2) if continuous else int(rng.integers(0, 4))
    return shield, query, proposed


def cluster_members(shield, decision, feature):
    """The tuples of b_t's cluster, recomputed independently of the shield's index."""
    stored = shield.buffer.view()
    if shield.config.cluster_rule == "brute_force":
        distances = ((stored.features.astype(float) - np.float32(feature)) ** 2).sum(axis=1)
        return np.flatnonzero(distances == distances.min())  # integer features: exact in float64
    clusters = shield._clusters
    nearest = clusters.nearest(np.asarray(feature, np.float32))
    assert nearest == decision.cluster
    return np.flatnonzero(clusters.labels_ == nearest)


def check(shield, feature, proposed):
    decision = shield.decide(proposed, feature, 0.9)
    members = cluster_members(shield, decision, feature)
    stored = shield.buffer.view()
    proposed_row = shield.action_space.validate(proposed)
    if shield.config.action_match == "distance" and isinstance(shield.action_space, GridActions):
        rms = np.sqrt((((stored.actions[members] - proposed_row) / 2.0) ** 2).mean(axis=1))  # box [-1, 1]^2
        in_cluster = bool((rms <= shield.config.match_tolerance).any())
    else:
        buckets = shield.action_space.buckets(stored.actions[members])
        in_cluster = bool((buckets == shield.action_space.buckets(proposed_row[None, :])).all(axis=1).any())
    executed = np.atleast_1d(np.asarray(decision.action, float))
    assert decision.candidates == members.size
    assert members.size > 0  # a non-empty buffer always yields a non-empty candidate set
    if decision.reason is Reason.PROPOSED_KEPT:
        assert in_cluster and np.array_equal(executed, proposed_row)
    else:
        assert decision.reason is Reason.REPLACED and not in_cluster
        # The executed action is a stored action of b_t's cluster with the largest reward there.
        matches = members[(stored.actions[members] == executed).all(axis=1)]
        assert matches.size > 0
        assert stored.rewards[matches].max() == stored.rewards[members].max()


@settings(max_examples=150, deadline=None)
@given(filled_shield())
def test_discrete_executed_action_is_proposed_or_best_of_its_cluster(case):
    check(*case)


@settings(max_examples=100, deadline=None)
@given(filled_shield(continuous=True))
def test_continuous_executed_action_is_proposed_or_best_of_its_cluster(case):
    check(*case)


@settings(max_examples=100, deadline=None)
@given(filled_shield(continuous=True, match="distance"))
def test_distance_matched_action_is_proposed_within_tolerance_or_best_of_its_cluster(case):
    check(*case)


@settings(max_examples=50, deadline=None)
@given(filled_shield(match="distance"))
def test_discrete_actions_ignore_distance_matching(case):
    check(*case)


@settings(max_examples=50, deadline=None)
@given(st.floats(-10, 10), st.floats(0, 1), st.floats(0, 1))
def test_only_recoveries_enter_the_buffer(reward, cost, next_cost):
    shield = SafetyShield(1, DiscreteActions(2))
    stored = shield.record([0.0], 1, reward, cost, next_cost)
    assert stored == (cost >= 0.5 and next_cost < 0.5) == (len(shield.buffer) == 1)
