"""k-means clustering of the safety buffer in feature space (paper, "Safety buffer").

The number of clusters follows one of the paper's Table II rules. The clustering
is rebuilt at the end of every episode (Algorithm 1, line 17):

* up to ``refit_rows`` tuples, a rebuild is a full k-means fit, warm-started from
  the previous centres (sklearn ``KMeans(init=previous_centers, n_init=1)``);
* above it, a full fit costs more than one episode should (measured in
  docs/benchmarks.md), so the rebuild is incremental: the tuples added since the
  last rebuild are assigned to their nearest centre, ``refresh_rows`` older tuples
  are re-assigned in a round-robin sweep (one Lloyd E-step spread over several
  episodes), and the touched centres are moved to the exact mean of their members.

Fitted attributes end in ``_`` as in sklearn. Per-step lookups use the cached
centres and their squared norms (``nearest``), never ``predict``.
"""
from __future__ import annotations

import warnings
from typing import NamedTuple

import numpy as np
from sklearn.cluster import KMeans
from sklearn.exceptions import ConvergenceWarning

# Table II columns: rule name -> exponent p in k = N**p. "brute_force" stores no clusters.
CLUSTER_RULES = {"pow_1_10": 0.1, "cbrt": 1.0 / 3.0, "sqrt": 0.5, "pow_8_10": 0.8, "brute_force": None}

_ASSIGN_CHUNK_ROWS = 8192  # keeps the (rows, k) distance block in cache


def n_clusters_for(n_tuples: int, rule: str) -> int:
    """Cluster count for ``n_tuples`` stored tuples: round(N**p), clipped to [1, N]; N for brute force."""
    if rule not in CLUSTER_RULES:
        raise ValueError(f"unknown cluster rule {rule!r}; valid rules: {', '.join(CLUSTER_RULES)}")
    if n_tuples <= 0:
        return 0
    exponent = CLUSTER_RULES[rule]
    if exponent is None:
        return n_tuples
    return int(min(n_tuples, max(1, round(n_tuples**exponent))))


def nearest_centers(X: np.ndarray, centers: np.ndarray, center_sq_norms: np.ndarray) -> np.ndarray:
    """(M, d) rows -> (M,) index of the nearest of the (k, d) centres, computed in chunks."""
    labels = np.empty(X.shape[0], dtype=np.int64)
    for start in range(0, X.shape[0], _ASSIGN_CHUNK_ROWS):
        block = X[start:start + _ASSIGN_CHUNK_ROWS]
        distances = block @ centers.T
        distances *= -2.0
        distances += center_sq_norms
        labels[start:start + block.shape[0]] = distances.argmin(axis=1)
    return labels


class ClusterIndex(NamedTuple):
    """Per-cluster lookup tables built from the labels. k clusters, N tuples.

    Members of cluster j are ``order[offsets[j]:offsets[j+1]]``, sorted by action key,
    so ``a_t in A`` is a binary search; ``best[j]`` is the tuple with the largest reward
    in cluster j (lowest stored index on ties), or -1 when the cluster is empty.
    """

    order: np.ndarray  # (N,) int64
    offsets: np.ndarray  # (k+1,) int64
    sorted_keys: np.ndarray  # (N,) uint64, keys[order]
    best: np.ndarray  # (k,) int64


def build_cluster_index(labels: np.ndarray, n_clusters: int, keys: np.ndarray, rewards: np.ndarray) -> ClusterIndex:
    """Group tuples by cluster (labels (N,), keys (N,), rewards (N,)) for O(log N) queries."""
    order = np.lexsort((keys, labels))
    counts = np.bincount(labels, minlength=n_clusters)
    offsets = np.zeros(n_clusters + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    best = np.full(n_clusters, -1, dtype=np.int64)
    nonempty = np.flatnonzero(counts)
    if nonempty.size:
        starts = offsets[nonempty]
        member_rewards = rewards[order]
        max_reward = np.maximum.reduceat(member_rewards, starts)
        is_max = member_rewards == np.repeat(max_reward, counts[nonempty])
        candidates = np.where(is_max, order, np.iinfo(np.int64).max)
        best[nonempty] = np.minimum.reduceat(candidates, starts)
    return ClusterIndex(order, offsets, keys[order], best)


class RecoveryClusters:
    """k-means over the stored features, rebuilt once per episode.

    Parameters mirror ``ShieldConfig``: ``rule`` (a key of CLUSTER_RULES except
    "brute_force"), ``refit_rows``, ``refresh_rows``, ``max_iter`` and ``random_state``.
    """

    def __init__(self, rule: str = "sqrt", refit_rows: int = 256, refresh_rows: int = 16384,
                 max_iter: int = 100, random_state: int = 0):
        if rule not in CLUSTER_RULES or CLUSTER_RULES[rule] is None:
            raise ValueError(f"RecoveryClusters needs a k-means rule, got {rule!r}")
        self.rule = rule
        self.refit_rows = int(refit_rows)
        self.refresh_rows = int(refresh_rows)
        self.max_iter = int(max_iter)
        self.random_state = int(random_state)
        self._rng = np.random.default_rng(random_state)
        self._sweep_cursor = 0

    @property
    def is_fitted(self) -> bool:
        return hasattr(self, "cluster_centers_")

    def rebuild(self, X: np.ndarray) -> "RecoveryClusters":
        """Re-cluster all N stored features X (N, d) float32; rows beyond ``n_seen_`` are new."""
        n_tuples = X.shape[0]
        n_clusters = n_clusters_for(n_tuples, self.rule)
        if not self.is_fitted or n_tuples <= self.refit_rows or n_clusters < self.n_clusters_:
            self._full_fit(X, n_clusters)
        else:
            self._incremental(X, n_clusters)
        self._cache_live_centers()
        self.n_seen_ = n_tuples
        return self

    def restore(self, X: np.ndarray, centers: np.ndarray) -> "RecoveryClusters":
        """Adopt saved centres (k, d) and assign every row of X to its nearest one."""
        self._set_centers(np.ascontiguousarray(centers, dtype=np.float32))
        self.labels_ = nearest_centers(X, self.cluster_centers_, self._sq_norms)
        self._sums = np.zeros(self.cluster_centers_.shape, dtype=np.float64)
        np.add.at(self._sums, self.labels_, X)
        self._counts = np.bincount(self.labels_, minlength=self.n_clusters_).astype(np.int64)
        self._cache_live_centers()
        self.n_seen_ = X.shape[0]
        return self

    def nearest(self, feature: np.ndarray) -> int:
        """Id of the non-empty cluster whose cached centre is nearest to one feature (d,) float32.

        Empty clusters (duplicate centres of a fit on few distinct points, or clusters
        emptied by the incremental sweep) are never returned.
        """
        distances = self._live_sq_norms - 2.0 * (self._live_centers @ feature)
        return int(self._live_ids[distances.argmin()])

    def inertia(self, X: np.ndarray) -> float:
        """Sum of squared distances of X's rows to the centres of their current labels."""
        diff = X.astype(np.float64) - self.cluster_centers_[self.labels_]
        return float(np.einsum("ij,ij->", diff, diff))

    # -- internals ---------------------------------------------------------------
    def _set_centers(self, centers: np.ndarray) -> None:
        self.cluster_centers_ = centers
        self.n_clusters_ = centers.shape[0]
        self._sq_norms = np.einsum("ij,ij->i", centers, centers)

    def _cache_live_centers(self) -> None:
        """Cache the centres of non-empty clusters for per-step lookups."""
        self._live_ids = np.flatnonzero(self._counts > 0)
        self._live_centers = np.ascontiguousarray(self.cluster_centers_[self._live_ids])
        self._live_sq_norms = self._sq_norms[self._live_ids]

    def _full_fit(self, X: np.ndarray, n_clusters: int) -> None:
        if self.is_fitted and n_clusters >= self.n_clusters_:
            init = self._grow_centers(X, self.cluster_centers_, n_clusters)
            model = KMeans(n_clusters, init=init, n_init=1, max_iter=self.max_iter)
        else:
            model = KMeans(n_clusters, n_init=1, max_iter=self.max_iter, random_state=self.random_state)
        with warnings.catch_warnings():
            # Duplicate features (common with rasterised maps) leave fewer distinct points than clusters.
            warnings.simplefilter("ignore", ConvergenceWarning)
            model.fit(X)
        self._set_centers(model.cluster_centers_.astype(np.float32))
        self.labels_ = model.labels_.astype(np.int64)
        self._sums = np.zeros(self.cluster_centers_.shape, dtype=np.float64)
        np.add.at(self._sums, self.labels_, X)
        self._counts = np.bincount(self.labels_, minlength=n_clusters).astype(np.int64)
        self._sweep_cursor = 0

    def _grow_centers(self, X: np.ndarray, centers: np.ndarray, n_clusters: int) -> np.ndarray:
        """Append centres k-means++ style: sample rows with probability ~ squared distance."""
        extra = n_clusters - centers.shape[0]
        if extra <= 0:
            return centers
        new_rows = X[getattr(self, "n_seen_", 0):]
        pool = new_rows if new_rows.shape[0] >= extra else X
        sq_norms = np.einsum("ij,ij->i", centers, centers)
        diff = pool.astype(np.float64) - centers[nearest_centers(pool, centers, sq_norms)]
        weights = np.einsum("ij,ij->i", diff, diff)
        if weights.sum() <= 0.0:
            weights = np.ones_like(weights)
        picks = self._rng.choice(pool.shape[0], size=min(extra, pool.shape[0]), replace=False, p=weights / weights.sum())
        grown = np.concatenate([centers, pool[picks].astype(np.float32)])
        while grown.shape[0] < n_clusters:  # only when the pool is smaller than the shortfall
            grown = np.concatenate([grown, grown[-1:]])
        return grown

    def _incremental(self, X: np.ndarray, n_clusters: int) -> None:
        n_old = self.n_seen_
        if n_clusters > self.n_clusters_:
            grown = self._grow_centers(X, self.cluster_centers_, n_clusters)
            extra = n_clusters - self.n_clusters_
            self._sums = np.concatenate([self._sums, np.zeros((extra, X.shape[1]))])
            self._counts = np.concatenate([self._counts, np.zeros(extra, dtype=np.int64)])
            self._set_centers(grown)
        # New tuples: assign and add to their clusters' running sums.
        new_labels = nearest_centers(X[n_old:], self.cluster_centers_, self._sq_norms)
        touched = [new_labels]
        np.add.at(self._sums, new_labels, X[n_old:])
        self._counts += np.bincount(new_labels, minlength=self.n_clusters_)
        self.labels_ = np.concatenate([self.labels_, new_labels])
        # Round-robin refresh of older tuples: one Lloyd E-step spread over episodes.
        rows = self._sweep_rows(n_old)
        fresh = nearest_centers(X[rows], self.cluster_centers_, self._sq_norms)
        moved = rows[fresh != self.labels_[rows]]
        if moved.size:
            old_labels, new_moved = self.labels_[moved], fresh[fresh != self.labels_[rows]]
            np.subtract.at(self._sums, old_labels, X[moved])
            np.add.at(self._sums, new_moved, X[moved])
            self._counts -= np.bincount(old_labels, minlength=self.n_clusters_)
            self._counts += np.bincount(new_moved, minlength=self.n_clusters_)
            self.labels_[moved] = new_moved
            touched += [old_labels, new_moved]
        # M-step for the touched clusters; an emptied cluster keeps its last centre.
        clusters = np.unique(np.concatenate(touched))
        clusters = clusters[self._counts[clusters] > 0]
        centers = self.cluster_centers_.copy()
        centers[clusters] = (self._sums[clusters] / self._counts[clusters, None]).astype(np.float32)
        self._set_centers(centers)

    def _sweep_rows(self, n_old: int) -> np.ndarray:
        count = min(self.refresh_rows, n_old)
        rows = (self._sweep_cursor + np.arange(count)) % max(n_old, 1)
        self._sweep_cursor = int((self._sweep_cursor + count) % max(n_old, 1))
        return rows.astype(np.int64)
