"""Cluster quality (issue 21, item 2): the clustering the shield keeps across episodes is as good as a
best-of-10 from-scratch fit, sklearn ``KMeans(n_init=10)``, on real buffers and on a drifting stream.

The buffers in tests/data are the features of ``safeplan train --task {goal_nav,push_nav} --algo
ppo_buffer --steps 60000 --seed S`` runs (their ``source`` field), in stored order. Each test replays
one the way training fills the shield: a rebuild every ``chunk`` new tuples (an episode's worth), the
ShieldConfig defaults, and compares the inertia of the labels and centres in use with the reference
computed here. The code before issue 21 reached 1.09-1.31x at the end of these replays (1.18-1.25x on
the stream), so the bound can fail.
"""
import json
from pathlib import Path

import numpy as np
import pytest
from sklearn.cluster import KMeans

from safeplan_shield import RecoveryClusters, n_clusters_for

from safeplan_shield.core import clustering
from safeplan_shield.core.clustering import member_sums, nearest_centers

DATA = Path(__file__).parent / "data"
BUFFERS = sorted(DATA.glob("shield_features_*.npz"))
BOUND = 1.05  # issue 21: inertia <= 1.05x KMeans(n_init=10)


def load_features(path):
    with np.load(path, allow_pickle=False) as data:
        return np.ascontiguousarray(data["features"], dtype=np.float32), json.loads(str(data["source"]))


def reference_inertia(X, rule="sqrt"):
    return KMeans(n_clusters_for(X.shape[0], rule), n_init=10, random_state=0).fit(X).inertia_


def replay(X, chunk, checkpoints, rule="sqrt"):
    """Rebuild after every ``chunk`` rows; the inertia ratio at each checkpoint (a row count)."""
    clusters = RecoveryClusters(rule)
    ratios = {}
    for end in list(range(chunk, X.shape[0], chunk)) + [X.shape[0]]:
        clusters.rebuild(X[:end])
        if end in checkpoints:
            ratios[end] = clusters.inertia(X[:end]) / reference_inertia(X[:end], rule)
            assert np.array_equal(clusters.labels_, nearest_centers(X[:end], clusters.cluster_centers_, clusters._sq_norms))
    return clusters, ratios


def drifting_stream(n, dim=8, modes=12, travel=40.0, seed=0):
    """A Gaussian mixture (unit-scale modes, noise 0.5) whose means each travel ``travel`` along a line."""
    rng = np.random.default_rng(seed)
    start = rng.normal(scale=4.0, size=(modes, dim))
    velocity = rng.normal(size=(modes, dim))
    velocity *= travel / np.linalg.norm(velocity, axis=1, keepdims=True)
    mode = rng.integers(0, modes, n)
    return (start[mode] + velocity[mode] * (np.arange(n) / n)[:, None]
            + rng.normal(scale=0.5, size=(n, dim))).astype(np.float32)


def test_saved_buffers_are_real_and_small():
    assert len(BUFFERS) == 4
    for path in BUFFERS:
        X, source = load_features(path)
        assert path.stat().st_size < 2_000_000 and X.shape == (source["rows"], source["dim"])
        assert source["task"] in ("goal_nav", "push_nav") and np.isfinite(X).all() and np.abs(X).max() <= 1.0
        assert len(np.unique(X, axis=0)) < 0.7 * X.shape[0]  # heavy duplication, as real recoveries have


@pytest.mark.parametrize("path", BUFFERS, ids=lambda path: path.stem.replace("shield_features_", ""))
def test_inertia_within_5_percent_of_kmeans_n_init_10_on_real_buffers(path):
    X, _ = load_features(path)
    half = X.shape[0] // 80 * 40  # a checkpoint mid-way (a rebuild boundary), and the end
    _, ratios = replay(X, 40, {half, X.shape[0]})
    assert max(ratios.values()) <= BOUND, ratios


def test_inertia_within_5_percent_of_kmeans_n_init_10_on_a_drifting_stream():
    X = drifting_stream(12000)
    _, ratios = replay(X, 100, {6000, 12000})
    assert max(ratios.values()) <= BOUND, ratios


def test_relocate_gives_a_new_region_a_centre_and_keeps_labels_exact():
    """Two centres share one mode while 30 rows arrive far away: one of them moves there (the
    inertia falls by most of those rows' cost), and labels, sums and counts stay exact."""
    rng = np.random.default_rng(0)
    home = rng.normal(scale=0.3, size=(300, 4)).astype(np.float32)
    far = (np.array([8.0, 0, 0, 0]) + rng.normal(scale=0.3, size=(30, 4))).astype(np.float32)
    X = np.concatenate([home, far])
    centers = np.array([[0.1, 0, 0, 0], [-0.1, 0, 0, 0], [0, 3, 0, 0]], np.float32)
    labels = nearest_centers(X, centers, np.einsum("ij,ij->i", centers, centers))
    sums, counts = member_sums(X, labels, 3)
    before = ((X - centers[labels]) ** 2).sum()
    moved = clustering.relocate(X, centers, labels, sums, counts, 8, np.random.default_rng(1))
    after = ((X - moved[labels]) ** 2).sum()
    assert moved is not centers and after < before - 0.8 * ((far - centers[2]) ** 2).sum()
    assert np.linalg.norm(moved - [8, 0, 0, 0], axis=1).min() < 0.5  # a centre sits on the far region
    assert np.array_equal(labels, nearest_centers(X, moved, np.einsum("ij,ij->i", moved, moved)))
    expected_sums, expected_counts = member_sums(X, labels, 3)
    assert np.array_equal(counts, expected_counts)
    np.testing.assert_allclose(sums, expected_sums, rtol=1e-9, atol=1e-6)


def test_relocate_keeps_a_clustering_no_move_improves():
    """One centre per tight, separated mode: no move lowers the inertia, so none is made."""
    modes = np.array([[0, 0], [10, 0], [0, 10]], np.float32)
    X = np.repeat(modes, 20, axis=0) + np.tile(np.array([[0.1, 0], [-0.1, 0], [0, 0.1], [0, -0.1]], np.float32), (15, 1))
    labels = nearest_centers(X, modes, np.einsum("ij,ij->i", modes, modes))
    sums, counts = member_sums(X, labels, 3)
    assert clustering.relocate(X, modes, labels, sums, counts, 8, np.random.default_rng(0)) is modes
