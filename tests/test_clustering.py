import numpy as np
import pytest

from safeplan_shield import DiscreteActions, Reason, RecoveryClusters, SafetyShield, n_clusters_for

from safeplan_shield.core import clustering
from safeplan_shield.core.clustering import build_cluster_index, member_sums, nearest_centers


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


def assert_bookkeeping_exact(clusters, X):
    """Running sums and counts equal those of the current labels."""
    sums, counts = member_sums(X, clusters.labels_, clusters.n_clusters_)
    assert np.array_equal(clusters._counts, counts)
    np.testing.assert_allclose(clusters._sums, sums, rtol=1e-9, atol=1e-6)


def test_incremental_rebuilds_leave_every_label_exact_while_the_sweep_covers_the_buffer():
    X = blobs(3000)
    clusters = RecoveryClusters("sqrt", refit_rows=100, refresh_rows=4096)
    clusters.rebuild(X[:90])
    for end in range(200, 3001, 110):  # incremental (and full fits at 180 -> 360 -> 720 -> 1440 -> 2880 rows)
        clusters.rebuild(X[:end])
        nearest = nearest_centers(X[:end], clusters.cluster_centers_, clusters._sq_norms)
        assert np.array_equal(clusters.labels_, nearest)  # no stale label
        assert_bookkeeping_exact(clusters, X[:end])
    assert clusters.n_clusters_ == n_clusters_for(2950, "sqrt") == 54


def test_rebuilding_without_new_rows_reaches_a_lloyd_fixed_point():
    X = blobs(3000)
    clusters = RecoveryClusters("sqrt", refit_rows=500, refresh_rows=400)
    clusters.rebuild(X[:400])
    for end in range(600, 3001, 200):  # above refresh_rows: the sweep covers 400 old rows per rebuild
        clusters.rebuild(X[:end])
        assert_bookkeeping_exact(clusters, X[:end])
    for _ in range(200):  # each call is one M-step and a 400-row E-step (converged after ~120 here)
        clusters.rebuild(X)
    assert np.array_equal(clusters.labels_, nearest_centers(X, clusters.cluster_centers_, clusters._sq_norms))
    for j in np.unique(clusters.labels_):
        np.testing.assert_allclose(clusters.cluster_centers_[j], X[clusters.labels_ == j].mean(axis=0), rtol=1e-5, atol=1e-5)


def test_a_full_fit_keeps_the_fresh_seeding_when_the_warm_start_is_stuck():
    """Blobs at 0, 10 and 20; from centres -0.1, 0.1 and 15 Lloyd stops at inertia 0.005 + 150.04."""
    X = np.array([[c + o] for c in (0.0, 10.0, 20.0) for o in (-0.1, 0.0, 0.1)], dtype=np.float32)
    clusters = RecoveryClusters("sqrt").restore(X, np.array([[-0.1], [0.1], [15.0]], np.float32))
    centers, labels, _, _, inertia = clusters._lloyd(X, clusters.cluster_centers_)
    assert labels.tolist() == [0, 0, 1, 2, 2, 2, 2, 2, 2] and inertia == pytest.approx(150.045, rel=1e-5)
    clusters.rebuild(X)  # N = 9 <= refit_rows: warm start and fresh k-means++, the lower inertia wins
    assert sorted(np.round(clusters.cluster_centers_[:, 0], 4).tolist()) == [0.0, 10.0, 20.0]
    assert clusters.inertia(X) == pytest.approx(3 * 2 * 0.1**2, rel=1e-5)


def test_fresh_seedings_follow_the_growth_schedule(monkeypatch):
    monkeypatch.setattr(clustering, "SCRATCH_MAX_ROWS", 40)
    X = blobs(100)
    clusters = RecoveryClusters("sqrt", refit_rows=8)
    seen = []
    for end in range(4, 101, 4):
        clusters.rebuild(X[:end])
        seen.append(clusters.n_scratch_)
    # full fits up to refit_rows (4, 8), then each time N doubles (16, 32), never above 40 rows
    assert sorted(set(seen)) == [4, 8, 16, 32] and seen[-1] == 32 and seen[2] == 8


def test_growing_clusters_over_duplicate_features_never_samples_more_rows_than_lie_off_the_centres():
    """5 distinct features x 20 -> 10 clusters (5 live); 59 more copies and one new point -> 13 clusters.

    Before the fix numpy raised "Fewer non-zero entries in p than size" (1 non-zero weight, 3 picks)."""
    points = np.arange(5, dtype=np.float32)[:, None] * 10
    old = np.repeat(points, 20, axis=0)
    new = np.concatenate([np.repeat(points, 12, axis=0)[:59], [[100.0]]]).astype(np.float32)
    for refit_rows in (1, 1000):  # incremental path, and the warm start of a full fit
        clusters = RecoveryClusters("sqrt", refit_rows=refit_rows).rebuild(old)
        assert clusters.n_clusters_ == 10
        grown = clusters._grow_centers(np.concatenate([old, new]), clusters.cluster_centers_, 13)
        assert grown.shape == (13, 1) and 100.0 in grown[10:, 0]  # the one off-centre row, then repeats
        clusters.rebuild(np.concatenate([old, new]))
        assert clusters.n_clusters_ == 13
        assert sorted(np.unique(clusters.cluster_centers_[clusters._counts > 0]).tolist()) == [0, 10, 20, 30, 40, 100]


def test_kmeans_plusplus_on_fewer_distinct_points_than_clusters_returns_k_rows_of_x():
    X = np.repeat(np.array([[0.0], [5.0]], np.float32), 4, axis=0)
    centers = clustering.kmeans_plusplus(X, 3, np.random.default_rng(0))
    assert centers.shape == (3, 1) and set(centers[:, 0].tolist()) <= {0.0, 5.0} and {0.0, 5.0} <= set(centers[:, 0].tolist())


def test_incremental_sweep_visits_every_old_row_round_robin():
    clusters = RecoveryClusters("sqrt", refresh_rows=250)
    sweeps = [clusters._sweep_rows(1000) for _ in range(4)]
    assert [s[0] for s in sweeps] == [0, 250, 500, 750]
    assert np.array_equal(np.sort(np.concatenate(sweeps)), np.arange(1000))
    assert np.array_equal(clusters._sweep_rows(1000), np.arange(250))  # wrapped around
    assert np.array_equal(np.sort(clusters._sweep_rows(100)), np.arange(100))  # fewer old rows than the budget: all


def test_a_full_fit_is_never_worse_than_its_warm_start():
    X = blobs(400)
    clusters = RecoveryClusters("sqrt", refit_rows=10_000).rebuild(X[:399])
    before = clusters.cluster_centers_.copy()
    warm_centers, _, _, _, warm_inertia = clusters._lloyd(X, before)  # the warm candidate of the next rebuild
    assert np.abs(warm_centers - before).max() < 0.5  # one more row: it converges next to the old centres
    clusters.rebuild(X)
    assert clusters.n_clusters_ == before.shape[0] == 20
    assert clusters.inertia(X) <= warm_inertia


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


def test_member_sums_match_a_row_by_row_sum_across_chunks():
    rng = np.random.default_rng(0)
    X = rng.normal(size=(20000, 3)).astype(np.float32)  # more rows than one 8192-row chunk
    labels = rng.integers(0, 7, 20000)
    sums, counts = member_sums(X, labels, 9)
    expected = np.zeros((9, 3))
    np.add.at(expected, labels, X.astype(np.float64))
    np.testing.assert_allclose(sums, expected, rtol=1e-12, atol=1e-9)
    assert counts.tolist() == np.bincount(labels, minlength=9).tolist() and counts[7:].tolist() == [0, 0]
