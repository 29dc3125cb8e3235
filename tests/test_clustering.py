import numpy as np
import pytest

from safeplan_shield import DiscreteActions, Reason, RecoveryClusters, SafetyShield, n_clusters_for
from safeplan_shield.clustering import build_cluster_index


@pytest.mark.parametrize("n, rule, expected", [
    (0, "sqrt", 0), (1, "sqrt", 1), (2, "sqrt", 1), (3, "sqrt", 2), (100, "sqrt", 10), (100000, "sqrt", 316),
    (1000, "pow_1_10", 2), (100000, "pow_1_10", 3), (1000, "cbrt", 10), (100000, "cbrt", 46),
    (1000, "pow_8_10", 251), (100000, "pow_8_10", 10000), (7, "brute_force", 7)])
def test_cluster_count_rules(n, rule, expected):
    assert n_clusters_for(n, rule) == expected


def test_unknown_rule_lists_the_valid_ones():
    with pytest.raises(ValueError, match="valid rules: pow_1_10, cbrt, sqrt, pow_8_10, brute_force"):
        n_clusters_for(10, "half")


def test_index_groups_members_and_picks_the_max_reward_lowest_index():
    labels = np.array([1, 0, 1, 1, 0])
    keys = np.array([5, 3, 2, 5, 3], dtype=np.uint64)
    rewards = np.array([2.0, 1.0, 0.5, 2.0, 4.0])
    index = build_cluster_index(labels, 3, keys, rewards)
    assert index.offsets.tolist() == [0, 2, 5, 5]
    assert sorted(index.order[0:2].tolist()) == [1, 4]
    assert index.sorted_keys[2:5].tolist() == [2, 5, 5]
    assert index.best.tolist() == [4, 0, -1]  # cluster 1 ties at 2.0 between 0 and 3; cluster 2 empty


def blobs(n, dim=3, seed=0):
    rng = np.random.default_rng(seed)
    means = rng.normal(scale=5.0, size=(8, dim))
    return (means[rng.integers(0, 8, n)] + rng.normal(size=(n, dim))).astype(np.float32)


def test_incremental_rebuild_keeps_centres_equal_to_member_means():
    X = blobs(3000)
    clusters = RecoveryClusters("sqrt", refit_rows=500, refresh_rows=400)
    clusters.rebuild(X[:400])  # full fit
    for end in range(600, 3001, 200):  # incremental: new rows plus a 400-row sweep
        clusters.rebuild(X[:end])
    assert clusters.n_clusters_ == n_clusters_for(3000, "sqrt") == 55
    assert clusters.labels_.shape == (3000,)
    for j in np.unique(clusters.labels_):
        members = X[clusters.labels_ == j]
        np.testing.assert_allclose(clusters.cluster_centers_[j], members.mean(axis=0), rtol=1e-4, atol=1e-4)


def test_incremental_sweep_visits_every_old_row_round_robin():
    clusters = RecoveryClusters("sqrt", refresh_rows=250)
    sweeps = [clusters._sweep_rows(1000) for _ in range(4)]
    assert [s[0] for s in sweeps] == [0, 250, 500, 750]
    assert np.array_equal(np.sort(np.concatenate(sweeps)), np.arange(1000))
    assert np.array_equal(clusters._sweep_rows(1000), np.arange(250))  # wrapped around
    assert np.array_equal(np.sort(clusters._sweep_rows(100)), np.arange(100))  # fewer old rows than the budget: all


def test_warm_started_full_fit_starts_from_the_previous_centres():
    X = blobs(400)
    clusters = RecoveryClusters("sqrt", refit_rows=10_000).rebuild(X[:399])
    before = clusters.cluster_centers_.copy()
    clusters.rebuild(X)  # same k: warm start converges to (nearly) the same centres
    assert clusters.n_clusters_ == before.shape[0] == 20
    assert np.abs(clusters.cluster_centers_ - before).max() < 0.5


def test_lookups_skip_clusters_without_members():
    shield = SafetyShield(2, DiscreteActions(3))
    shield.record([0, 0], 1, 1.0, 0.9, 0.0)
    shield.end_episode()
    # Adopt a second, far centre that no stored tuple is nearest to: it must never be chosen.
    shield._clusters.restore(shield.buffer.view().features, np.array([[0, 0], [50, 50]], np.float32))
    shield._index_tuples(shield.buffer.view())
    assert shield.decide(2, [49, 49], 0.9) == (1, Reason.REPLACED, 0, 1)


def test_duplicate_features_never_leave_a_query_in_an_empty_cluster():
    shield = SafetyShield(1, DiscreteActions(3))
    for _ in range(9):  # 9 identical features -> 3 clusters asked, 1 distinct point
        shield.record([1.0], 2, 1.0, 0.9, 0.0)
    shield.end_episode()
    assert shield._clusters.n_clusters_ == 3
    assert shield.decide(0, [1.0], 0.9) == (2, Reason.REPLACED, shield.decide(0, [1.0], 0.9).cluster, 9)
