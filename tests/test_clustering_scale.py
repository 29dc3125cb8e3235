"""Exact checks of the faster rebuild paths (issue 14): packed index sort, folded -2 E-step, sweeps."""
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from safeplan_shield import RecoveryClusters

from safeplan_shield.core import center_groups, clustering
from safeplan_shield.core.center_groups import tie_window
from safeplan_shield.core.clustering import build_cluster_index, member_sums, nearest_centers


def reference_index(labels, n_clusters, keys, rewards):
    """The index as built before issue 14: lexsort, then max reward / lowest index per cluster."""
    order = np.lexsort((keys, labels))
    counts = np.bincount(labels, minlength=n_clusters)
    offsets = np.concatenate([[0], np.cumsum(counts)])
    best = np.full(n_clusters, -1, dtype=np.int64)
    for j in range(n_clusters):
        members = np.flatnonzero(labels == j)
        if members.size:
            best[j] = members[np.flatnonzero(rewards[members] == rewards[members].max())[0]]
    return order, offsets, keys[order], best


def assert_index_equal(labels, n_clusters, keys, rewards):
    index = build_cluster_index(labels, n_clusters, keys, rewards)
    order, offsets, sorted_keys, best = reference_index(labels, n_clusters, keys, rewards)
    assert np.array_equal(index.order, order) and index.order.dtype == np.int64
    assert np.array_equal(index.offsets, offsets)
    assert np.array_equal(index.sorted_keys, sorted_keys) and index.sorted_keys.dtype == keys.dtype
    assert np.array_equal(index.best, best)


@settings(max_examples=200, deadline=None)
@given(st.integers(1, 12).flatmap(lambda k: st.tuples(
    st.just(k),
    st.lists(st.tuples(st.integers(0, k - 1), st.integers(0, 9), st.sampled_from([-1.0, 0.0, 0.5, 2.0])),
             min_size=1, max_size=60))),
    st.sampled_from([0, 1, 2**20, 2**40, 2**63]))
def test_packed_index_equals_lexsort_and_the_row_by_row_best(case, key_scale):
    """Small keys take the packed sort, keys up to 2**63 * 9 the lexsort fallback: same index either way."""
    n_clusters, rows = case
    labels = np.array([row[0] for row in rows], dtype=np.int64)
    keys = np.array([row[1] for row in rows], dtype=np.uint64) * np.uint64(max(key_scale, 1))
    rewards = np.array([row[2] for row in rows])
    assert_index_equal(labels, n_clusters, keys, rewards)


def test_packed_index_at_scale_with_signed_and_hashed_keys():
    rng = np.random.default_rng(3)
    labels = rng.integers(0, 300, 50_000)
    rewards = rng.integers(0, 5, 50_000).astype(np.float64)  # many ties
    for keys in (rng.integers(0, 8, 50_000).astype(np.uint64),  # Discrete: packed
                 rng.integers(0, 2**63, 50_000, dtype=np.uint64) * np.uint64(2) + np.uint64(1),  # hashed: lexsort
                 rng.integers(-4, 4, 50_000)):  # signed keys: lexsort
        assert_index_equal(labels, 300, keys, rewards)


@pytest.mark.parametrize("chunk", [1, 7, 8192])
def test_nearest_centers_matches_the_unfolded_formula_bit_for_bit(monkeypatch, chunk):
    """Folding -2 into the centres scales every partial sum by a power of two: same distances, same
    labels, except at near ties (a runner-up within the tie window), which are settled exactly."""
    monkeypatch.setattr(center_groups, "_ASSIGN_CHUNK_ROWS", chunk)
    rng = np.random.default_rng(1)
    X = (rng.normal(size=(500, 33)) * 4).astype(np.float32)
    centers = np.concatenate([X[:40], X[:3]])  # duplicate centres: the lower id is the nearest
    sq_norms = np.einsum("ij,ij->i", centers, centers)
    distances = np.concatenate([X[start:start + chunk] @ centers.T for start in range(0, 500, chunk)])
    distances *= -2.0  # the pre-issue-14 formula, same chunks (a product's rounding depends on its shape)
    distances += sq_norms
    distances[:, 40:] = np.inf  # duplicates of centres 0-2 never win
    labels, nearest = nearest_centers(X, centers, sq_norms, with_distances=True)
    row_sq = np.einsum("ij,ij->i", X, X)
    window = tie_window(row_sq, float(sq_norms.max()), 33)
    ordered = np.sort(distances, axis=1)
    clear = ordered[:, 1] > ordered[:, 0] + window
    assert clear.sum() >= 450  # most rows are clear of a near tie
    assert np.array_equal(labels[clear], distances.argmin(axis=1)[clear])
    assert np.array_equal(nearest[clear], np.maximum(distances.min(axis=1) + row_sq, 0.0)[clear])
    exact = ((X[:, None, :].astype(np.float64) - centers[None, :40, :]) ** 2).sum(axis=2)
    assert np.array_equal(labels[~clear], exact.argmin(axis=1)[~clear])  # the first of the exact minima
    assert np.array_equal(nearest_centers(X, centers, sq_norms), labels)
    assert labels[:3].tolist() == [0, 1, 2]  # rows on a duplicated centre: the lower id


def test_running_sums_and_swept_labels_stay_exact_over_many_incremental_rebuilds():
    """A sweep much smaller than the buffer, k growing: sums/counts equal a from-scratch member sum after
    every rebuild, and every row swept or added in that rebuild carries its nearest centre."""
    rng = np.random.default_rng(5)
    means = rng.normal(scale=3.0, size=(16, 8))
    X = (means[rng.integers(0, 16, 6000)] + rng.normal(size=(6000, 8))).astype(np.float32)
    clusters = RecoveryClusters("sqrt", refit_rows=64, refresh_rows=300, random_state=2)
    clusters.rebuild(X[:3000])
    for end in range(3050, 6001, 50):
        cursor, n_old = clusters._sweep_cursor, clusters.n_seen_
        clusters.rebuild(X[:end])
        swept = np.concatenate([(cursor + np.arange(min(300, n_old))) % n_old, np.arange(n_old, end)])
        nearest = nearest_centers(X[swept], clusters.cluster_centers_, clusters._sq_norms)
        assert np.array_equal(clusters.labels_[swept], nearest)
        sums, counts = member_sums(X[:end], clusters.labels_, clusters.n_clusters_)
        assert np.array_equal(clusters._counts, counts)
        np.testing.assert_allclose(clusters._sums, sums, rtol=1e-9, atol=1e-6)
    assert clusters.n_clusters_ == 77


@pytest.mark.parametrize("k", [1, 2, 5, 16, 17, 40])
def test_nearest_centers_is_the_exact_nearest_lowest_id_first_for_few_and_many_centres(k):
    """Up to 16 centres the distances are laid out by centre (a loop over them), above by row: either
    way each label is the exactly nearest centre, the lowest id among identical ones."""
    rng = np.random.default_rng(k)
    centers = (rng.normal(size=(k, 6)) * 3).astype(np.float32)
    centers[k // 2:] = centers[:k - k // 2]  # copies of the first half
    X = np.concatenate([(rng.normal(size=(3000, 6)) * 3).astype(np.float32), centers])
    labels, distances, runner_up = nearest_centers(X, centers, np.einsum("ij,ij->i", centers, centers), with_second=True)
    exact = ((X[:, None, :].astype(np.float64) - centers[None, :, :]) ** 2).sum(axis=2)
    assert np.array_equal(labels, exact.argmin(axis=1))
    np.testing.assert_allclose(distances, exact.min(axis=1), rtol=1e-4, atol=1e-3)
    others = np.where(np.arange(k)[None, :] == labels[:, None], np.inf, exact).min(axis=1)  # copies count
    assert (runner_up <= others * (1 + 1e-4) + 1e-3).all()
