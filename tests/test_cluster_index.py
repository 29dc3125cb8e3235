"""Incremental cluster index and group-pruned assignment (issue 14, item 3): same results as from scratch."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import DiscreteActions, GridActions, RecoveryClusters, SafetyShield, ShieldConfig, n_clusters_for

from safeplan_shield.core import center_groups
from safeplan_shield.core.center_groups import CenterGroups
from safeplan_shield.core.cluster_index import ClusterIndexer, Relabelled, build_cluster_index
from safeplan_shield.core.clustering import nearest_centers


def assert_same_index(got, want):
    for name in ("order", "offsets", "sorted_keys", "best"):
        assert np.array_equal(getattr(got, name), getattr(want, name)), name
    assert got.order.dtype == np.int64 and got.sorted_keys.dtype == want.sorted_keys.dtype


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 6), st.sampled_from([3, 40, 2**20]))
def test_updated_index_equals_a_fresh_build_after_every_rebuild(seed, rebuilds, key_range):
    """Appends, relabels (some of each cluster's best rows), growing k and repeated rewards: the
    updated index is exactly build_cluster_index's, and falls back to it when the packing changes."""
    rng = np.random.default_rng(seed)
    n, k = int(rng.integers(1, 40)), int(rng.integers(1, 6))
    labels = rng.integers(0, k, n)
    keys = rng.integers(0, key_range, n).astype(np.uint64)
    rewards = rng.choice([-1.0, 0.0, 0.5, 2.0], n)
    indexer = ClusterIndexer()
    assert_same_index(indexer.update(labels, k, keys, rewards, None), build_cluster_index(labels, k, keys, rewards))
    for _ in range(rebuilds):
        added = int(rng.integers(0, 30))
        k += int(rng.integers(0, 3))
        best = indexer.index.best
        candidates = np.unique(np.concatenate([best[best >= 0], rng.integers(0, n, 5)]))
        moved = rng.choice(candidates, size=int(rng.integers(0, candidates.size + 1)), replace=False)
        new_labels = labels.copy()
        new_labels[moved] = rng.integers(0, k, moved.size)
        moved = moved[new_labels[moved] != labels[moved]]
        new_rows = np.arange(n, n + added)
        new_labels = np.concatenate([new_labels, rng.integers(0, k, added)])
        keys = np.concatenate([keys, rng.integers(0, key_range, added).astype(np.uint64)])
        rewards = np.concatenate([rewards, rng.choice([-1.0, 0.0, 0.5, 2.0], added)])
        rows = np.concatenate([moved, new_rows])
        change = Relabelled(rows, np.concatenate([labels[moved], np.full(added, -1)]), new_labels[rows])
        labels, n = new_labels, n + added
        assert_same_index(indexer.update(labels, k, keys, rewards, change), build_cluster_index(labels, k, keys, rewards))


def test_index_updates_in_place_of_a_build_between_powers_of_two():
    rng = np.random.default_rng(0)
    labels, keys, rewards = rng.integers(0, 4, 1100), rng.integers(0, 8, 1100).astype(np.uint64), rng.normal(size=1100)
    indexer = ClusterIndexer()
    indexer.update(labels[:520], 4, keys[:520], rewards[:520], None)
    indexer.update(labels[:600], 4, keys[:600], rewards[:600], Relabelled(np.arange(520, 600), np.full(80, -1), labels[520:600]))
    assert indexer.full_builds == 1  # 520 and 600 rows both pack in 10 index bits
    moved = labels[:600].copy()
    moved[3] = (moved[3] + 1) % 4
    got = indexer.update(moved, 4, keys[:600], rewards[:600], Relabelled(np.array([3]), labels[[3]], moved[[3]]))
    assert indexer.full_builds == 1
    assert_same_index(got, build_cluster_index(moved, 4, keys[:600], rewards[:600]))
    grown = np.concatenate([moved, labels[600:]])  # 1,100 rows need 11 index bits: packed again from scratch
    got = indexer.update(grown, 4, keys, rewards, Relabelled(np.arange(600, 1100), np.full(500, -1), labels[600:]))
    assert indexer.full_builds == 2
    assert_same_index(got, build_cluster_index(grown, 4, keys, rewards))


def blob_rows(rng, n, dim, modes, spread=3.0):
    means = rng.normal(scale=spread, size=(modes, dim))
    return (means[rng.integers(0, modes, n)] + rng.normal(size=(n, dim))).astype(np.float32)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 300), st.integers(1, 24), st.sampled_from([0.0, 0.3, 3.0, 30.0]),
       st.booleans())
def test_group_pruned_search_equals_the_full_product(seed, k, dim, spread, duplicate):
    """Any centres (spread 0: all rows near one point; duplicate: repeated centres and rows on
    centres, so exact ties): a nearest centre for every row, as nearest_centers, which picks
    the same one except between centres tied to float32 rounding."""
    rng = np.random.default_rng(seed)
    centers = blob_rows(rng, k, dim, max(1, k // 8), spread)
    X = blob_rows(rng, 400, dim, max(1, k // 8), spread)
    if duplicate:
        centers[k // 2:] = centers[:k - k // 2]
        X[:k] = centers
    norms = np.einsum("ij,ij->i", centers, centers)
    labels, distances = CenterGroups(centers, norms, rng=rng).nearest(X, with_distances=True)
    want, want_distances = nearest_centers(X, centers, norms, with_distances=True)
    exact = ((X[:, None, :].astype(np.float64) - centers[None, :, :]) ** 2).sum(axis=2)
    nearest = exact.min(axis=1)
    tolerance = 1e-4 * (1.0 + np.einsum("ij,ij->i", X, X) + float(norms.max()))
    rows = np.arange(X.shape[0])
    assert (exact[rows, labels] <= nearest + tolerance).all()  # a nearest centre, up to float32 rounding
    differ = labels != want
    assert differ.mean() <= 0.02 or duplicate or spread == 0.0  # only near-ties differ from the full product
    assert (np.abs(exact[rows, labels] - exact[rows, want]) <= tolerance)[differ].all()
    assert np.allclose(distances, want_distances, rtol=1e-4, atol=1e-3 * (1 + float(norms.max())))


def test_groups_skip_most_centres_on_separated_modes():
    """The pruning does prune: with 16 separated modes of 16 centres each, a row is compared with
    its own mode's centres and the group centroids, not with all 256 centres."""
    rng = np.random.default_rng(1)
    means = rng.normal(scale=6.0, size=(16, 16))
    centers = (np.repeat(means, 16, axis=0) + rng.normal(scale=0.5, size=(256, 16))).astype(np.float32)
    X = (means[rng.integers(0, 16, 5000)] + rng.normal(size=(5000, 16))).astype(np.float32)
    norms = np.einsum("ij,ij->i", centers, centers)
    groups = CenterGroups(centers, norms)
    compared = []
    search = groups._search
    groups._search = lambda X, group, best_val, best_id, rows: (
        compared.append(X[rows].shape[0] * groups.members[group].size), search(X, group, best_val, best_id, rows))
    assert np.array_equal(groups.nearest(X), nearest_centers(X, centers, norms))
    assert sum(compared) / X.shape[0] < 0.25 * 256


@pytest.mark.parametrize("space", [DiscreteActions(5), GridActions([-1.0, -1.0], [1.0, 1.0], bins=3)])
def test_incremental_shield_index_equals_a_fresh_index(monkeypatch, space):
    """Many incremental rebuilds (k >= MIN_CENTERS, so group-pruned): the shield's clusters equal those of
    the unpruned assignment, and its index and presence table equal ones built from scratch each time."""
    monkeypatch.setattr(center_groups, "MIN_CENTERS", 64)
    rng = np.random.default_rng(2)
    dim, total = 8, 4200
    features = blob_rows(rng, total, dim, 12)
    actions = rng.integers(0, 5, (total, 1)).astype(np.float64) if space.dim == 1 else rng.uniform(-1, 1, (total, 2))
    rewards = rng.choice([0.0, 1.0, 2.5], total)
    config = ShieldConfig(cluster_rule="pow_8_10", refit_rows=64, refresh_rows=300, max_iter=20)
    pruned, plain = SafetyShield(dim, space, config), SafetyShield(dim, space, config)
    for shield in (pruned, plain):
        shield.buffer.extend(features[:2100], actions[:2100], rewards[:2100])
        shield.end_episode()
    for start in range(2100, total, 150):
        for shield in (pruned, plain):
            shield.buffer.extend(features[start:start + 150], actions[start:start + 150], rewards[start:start + 150])
        pruned.end_episode()
        with monkeypatch.context() as patch:
            patch.setattr(center_groups, "MIN_CENTERS", 10**9)
            plain.end_episode()
        assert pruned._clusters._groups is not None and plain._clusters._groups is None
        assert np.array_equal(pruned._clusters.labels_, plain._clusters.labels_)
        assert np.array_equal(pruned._clusters.cluster_centers_, plain._clusters.cluster_centers_)
        stored = pruned.buffer.view()
        keys = space.keys(space.buckets(stored.actions))
        assert_same_index(pruned._index, build_cluster_index(pruned._clusters.labels_, pruned.n_clusters, keys, stored.rewards))
        if space.dim == 1:
            presence = np.zeros((pruned.n_clusters, 5), dtype=bool)
            presence[pruned._clusters.labels_, stored.actions[:, 0].astype(int)] = True
            assert np.array_equal(pruned._presence, presence)
    if space.dim == 1:
        assert pruned._indexer.full_builds < 4  # the first fit and the power-of-two crossing at 4096 rows
    else:  # hashed grid keys do not pack into 64 bits: every rebuild sorts from scratch (lexsort)
        assert pruned._indexer.full_builds == 1 + len(range(2100, total, 150))


def test_two_threads_give_the_one_thread_result(monkeypatch):
    rng = np.random.default_rng(3)
    centers = blob_rows(rng, 300, 12, 20)
    X = blob_rows(rng, 3001, 12, 20)
    groups = CenterGroups(centers, np.einsum("ij,ij->i", centers, centers))
    monkeypatch.setattr(center_groups, "PARALLEL_MIN_ROWS", 100)
    labels, distances = center_groups.nearest_in_parallel(groups, X)
    want_labels, want_distances = groups.nearest(X, with_distances=True)
    assert np.array_equal(labels, want_labels)  # BLAS blocks the halves differently: distances agree to rounding
    assert np.allclose(distances, want_distances, rtol=1e-5)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 50), st.integers(0, 60), st.integers(0, 49), st.integers(0, 20))
def test_pool_rows_copied_as_slices_equal_fancy_indexing(n_old, sweep, cursor, new):
    """The sweep (wrapping around the old rows) then the new rows, as _incremental builds them."""
    from safeplan_shield.core.clustering import _rows_of
    X = np.arange((n_old + new) * 2, dtype=np.float32).reshape(-1, 2)
    count = min(sweep, n_old)
    rows = np.concatenate([(cursor + np.arange(count)) % n_old, np.arange(n_old, n_old + new)]).astype(np.int64)
    assert np.array_equal(_rows_of(X, rows), X[rows])


def test_unstructured_data_falls_back_to_the_full_product(monkeypatch):
    """Gaussian noise has no groups to prune: the search computes the full product instead (same
    labels) and the clusters skip the groups for the next rebuilds, then try them again."""
    rng = np.random.default_rng(4)
    X = rng.normal(size=(6000, 32)).astype(np.float32)
    centers = X[rng.choice(6000, 400, replace=False)]
    norms = np.einsum("ij,ij->i", centers, centers)
    groups = CenterGroups(centers, norms)
    assert np.array_equal(groups.nearest(X), nearest_centers(X, centers, norms))
    assert groups.compared_fraction > center_groups.FALLBACK_FRACTION
    monkeypatch.setattr(center_groups, "MIN_CENTERS", 16)
    monkeypatch.setattr(center_groups, "PLAIN_REBUILDS_AFTER_FALLBACK", 2)
    clusters = RecoveryClusters("sqrt", refit_rows=64, refresh_rows=500, max_iter=5).rebuild(X[:3000])
    used = []
    for stop in range(3100, 3800, 100):
        clusters.rebuild(X[:stop])
        used.append(clusters._groups is not None)
    assert used[:4] == [True, False, False, True]


# -- issue 21, item 1: no crash at any size ---------------------------------------------
def five_features_and_copies(dim, seed=0):
    """5 distinct features and 256 centres: the 5, then 251 copies of the last (as a fit pads them)."""
    points = np.random.default_rng(seed).normal(size=(5, dim)).astype(np.float32)
    return points, np.concatenate([points, np.repeat(points[-1:], 251, axis=0)])


@pytest.mark.parametrize("dim", [1, 8, 64])
def test_groups_over_duplicate_centres_have_members_and_search_like_the_full_product(dim):
    """k = 256 centres with 5 distinct values: the grouping's k-means++ seeds repeat centres, so
    before the fix 11 of its 16 groups had no centre, and a row whose float32 distances ranked
    an empty group first crashed nearest() ("attempt to get argmin of an empty sequence")."""
    points, centers = five_features_and_copies(dim)
    X = points[np.arange(2000) % 5]
    norms = np.einsum("ij,ij->i", centers, centers)
    groups = CenterGroups(centers, norms, rng=np.random.default_rng(0))
    assert all(ids.size > 0 for ids in groups.members) and len(groups.members) == len(groups.centroids) <= 5
    labels = groups.nearest(X)
    assert np.array_equal(labels, np.arange(2000) % 5)  # each row's own feature, the lowest of its copies
    assert np.array_equal(labels, nearest_centers(X, centers, norms))


def test_incremental_rebuild_over_duplicate_centres_succeeds_with_exact_labels():
    """The same crash through RecoveryClusters: 256 restored centres (5 distinct), then an
    incremental rebuild at k >= MIN_CENTERS (N^(8/10) = 605 clusters for 3,000 rows)."""
    points, centers = five_features_and_copies(8)
    X = points[np.arange(3000) % 5]
    clusters = RecoveryClusters("pow_8_10", refit_rows=16).restore(X[:2900], centers)
    clusters.rebuild(X)
    assert clusters._groups is not None and clusters.n_clusters_ == 605
    assert np.array_equal(clusters.labels_, np.arange(3000) % 5)
    assert sorted(clusters._live_ids.tolist()) == [0, 1, 2, 3, 4]
    assert clusters.nearest(points[3]) == 3


def test_a_warm_started_grouping_drops_groups_its_lloyd_step_empties():
    """Centres that moved since the last grouping can leave a group without members: it is dropped."""
    rng = np.random.default_rng(7)
    centers = blob_rows(rng, 320, 6, 20)
    first = CenterGroups(centers, np.einsum("ij,ij->i", centers, centers), rng=rng)
    moved = np.repeat(centers[:1], 320, axis=0) + rng.normal(scale=1e-3, size=(320, 6)).astype(np.float32)
    norms = np.einsum("ij,ij->i", moved, moved)
    groups = CenterGroups(moved, norms, previous=first)  # all centres collapse near one old centroid
    assert all(ids.size > 0 for ids in groups.members) and len(groups.members) < len(first.members)
    X = blob_rows(rng, 500, 6, 20)
    assert np.array_equal(groups.nearest(X), nearest_centers(X, moved, norms))


def rows_for(kind, n, dim, rng):
    if kind == "blobs":
        return blob_rows(rng, n, dim, int(rng.integers(1, 40)), float(rng.choice([0.5, 3.0, 30.0])))
    if kind == "duplicates":  # a handful of distinct features, each stored many times
        points = blob_rows(rng, int(rng.integers(1, 12)), dim, 4)
        return points[rng.integers(0, points.shape[0], n)]
    rows = blob_rows(rng, n, dim, int(rng.integers(2, 20)))  # blobs, half of the rows copies of a few
    copies = rng.random(n) < 0.5
    rows[copies] = rows[rng.integers(0, 8, int(copies.sum()))]
    return rows


MAX_ROWS = {"pow_1_10": 100_000, "cbrt": 100_000, "sqrt": 100_000, "pow_8_10": 12_000}  # N * k <= ~3e7 distances


@settings(max_examples=30, deadline=None)
@given(st.sampled_from(sorted(MAX_ROWS)), st.floats(0.0, 1.0), st.sampled_from(["blobs", "duplicates", "mixed"]),
       st.sampled_from([2, 8, 33]), st.sampled_from([16, 256]), st.sampled_from([64, 16384]), st.integers(0, 2**32 - 1))
def test_every_rebuild_and_query_succeeds_with_the_unpruned_labels(rule, size, kind, dim, min_centers, refresh_rows, seed):
    """Rules, N up to 1e5 (log-uniform), blobs, heavy duplication or both: every rebuild and query
    succeeds, and every row a rebuild assigned (all of them while the sweep covers the buffer)
    carries the label of the unpruned E-step (nearest_centers, the full product) for the centres
    in use. Starts from restored centres (rows of X) so that large N needs no full fit."""
    from unittest import mock
    rng = np.random.default_rng(seed)
    n = int(round(np.exp(np.log(300) + size * (np.log(MAX_ROWS[rule]) - np.log(300)))))
    X = rows_for(kind, n, dim, rng)
    start = int(n * 0.9)
    k = n_clusters_for(start, rule)
    with mock.patch.object(center_groups, "MIN_CENTERS", min_centers):
        clusters = RecoveryClusters(rule, refit_rows=64, refresh_rows=refresh_rows, max_iter=20, random_state=seed % 7)
        clusters.restore(X[:start], X[rng.choice(start, k, replace=False)])
        for end in np.linspace(start, n, 4).astype(int)[1:]:
            cursor, n_old = clusters._sweep_cursor, clusters.n_seen_
            clusters.rebuild(X[:end])
            if end <= refresh_rows:
                rows = np.arange(end)
            else:
                rows = np.concatenate([(cursor + np.arange(min(refresh_rows, n_old))) % n_old, np.arange(n_old, end)])
            want = nearest_centers(X[rows], clusters.cluster_centers_, clusters._sq_norms)
            assert np.array_equal(clusters.labels_[rows], want)
            counts = np.bincount(clusters.labels_, minlength=clusters.n_clusters_)
            assert np.array_equal(clusters._counts, counts) and clusters.n_clusters_ == n_clusters_for(end, rule)
            for feature in X[rng.integers(0, end, 5)]:
                assert counts[clusters.nearest(feature)] > 0


def test_distinct_centers_keeps_the_lowest_id_of_each_copy_set():
    rng = np.random.default_rng(4)
    points = rng.normal(size=(6, 5)).astype(np.float32)
    centers = points[[0, 1, 0, 2, 1, 1, 3, 4, 5, 0]]
    keep, twins = center_groups.distinct_centers(centers, with_twins=True)
    assert np.flatnonzero(keep).tolist() == [0, 1, 3, 6, 7, 8]
    assert np.flatnonzero(twins).tolist() == [0, 1, 2, 4, 5, 9]
    assert center_groups.distinct_centers(points).all()
