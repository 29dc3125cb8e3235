"""k-means clustering of the safety buffer in feature space (paper, "Safety buffer").

The number of clusters follows one of the paper's Table II rules. The clustering
is rebuilt at the end of every episode (Algorithm 1, line 17):

* up to ``refit_rows`` tuples, a rebuild is a full fit: Lloyd's algorithm run to
  convergence twice, from the previous centres (warm start) and from a fresh greedy
  k-means++ seeding, keeping the one with the lower inertia. Across episodes this
  accumulates restarts the way ``KMeans(n_init=...)`` does within one fit;
* above it, a full fit costs more than one episode should (measured in
  docs/benchmarks.md), so the rebuild is incremental: every centre moves to the exact
  mean of its members (running sums), then the tuples added since the last rebuild and
  ``refresh_rows`` older ones (a round-robin sweep; all of them while the buffer is that
  small) are assigned to their nearest centre. Those labels are therefore exact for the
  centres in use; the centres lag them by one Lloyd step, as after any Lloyd E-step.
  With many clusters that assignment is pruned by groups of centres (center_groups.py),
  with the same result;
  When the rule asks for more clusters, the new centres are drawn among those rows,
  k-means++ style;
* each time N has grown ``SCRATCH_GROWTH``-fold since the last from-scratch seeding, and
  while N <= ``SCRATCH_MAX_ROWS`` (where it stays cheap), the rebuild is a full fit
  again, so the incremental path cannot drift far from a fresh clustering.

Fitted attributes end in ``_`` as in sklearn. Per-step lookups use the cached
centres and their squared norms (``nearest``), never ``predict``.
"""
from __future__ import annotations

from functools import cache

import numpy as np
from scipy.sparse import csr_matrix
from threadpoolctl import ThreadpoolController

from . import center_groups
from .cluster_index import ClusterIndex, Relabelled, build_cluster_index  # noqa: F401  (re-exported)

# Table II columns: rule name -> exponent p in k = N**p. "brute_force" stores no clusters.
CLUSTER_RULES = {"pow_1_10": 0.1, "cbrt": 1.0 / 3.0, "sqrt": 0.5, "pow_8_10": 0.8, "brute_force": None}
SCRATCH_GROWTH = 2.0  # a full fit with a fresh seeding each time N doubles since the last one ...
SCRATCH_MAX_ROWS = 2048  # ... up to this many tuples (docs/benchmarks.md: cost per fit)

_ASSIGN_CHUNK_ROWS = 8192  # keeps the (rows, k) distance block in cache


def _rows_of(X: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``X[rows]`` for the sweep's rows (at most two ascending runs) and the new ones, copied as slices."""
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    if breaks.size > 3:
        return X[rows]
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [rows.size]])
    return np.concatenate([X[rows[a]:rows[b - 1] + 1] for a, b in zip(starts, stops) if b > a] or [X[:0]])


@cache
def _blas() -> ThreadpoolController:
    """Full fits run BLAS on one thread, as sklearn's KMeans does: their small products lose
    more to thread hand-offs than they gain, most when other processes share the cores."""
    return ThreadpoolController()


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


def nearest_centers(X: np.ndarray, centers: np.ndarray, center_sq_norms: np.ndarray, with_distances: bool = False):
    """(M, d) rows -> (M,) index of the nearest of the (k, d) centres, computed in chunks.

    Distances are ||c||^2 - 2 x.c in float32 (float32 rows and centres); the -2 is folded
    into the centres before the product, which scales every partial sum by a power of two
    and so gives the same bits as scaling the product, one pass over the block fewer.
    ``with_distances``: also return the (M,) float32 squared distances to those centres.
    """
    labels = np.empty(X.shape[0], dtype=np.int64)
    nearest = np.empty(X.shape[0], dtype=np.float32) if with_distances else None
    scaled = (centers * np.asarray(-2.0, dtype=centers.dtype)).T
    for start in range(0, X.shape[0], _ASSIGN_CHUNK_ROWS):
        block = X[start:start + _ASSIGN_CHUNK_ROWS]
        distances = block @ scaled
        distances += center_sq_norms
        chosen = labels[start:start + block.shape[0]]
        np.argmin(distances, axis=1, out=chosen)
        if with_distances:
            nearest[start:start + block.shape[0]] = distances[np.arange(block.shape[0]), chosen]
    if not with_distances:
        return labels
    return labels, np.maximum(nearest + np.einsum("ij,ij->i", X, X), 0.0)


def inertia(X: np.ndarray, centers: np.ndarray, labels: np.ndarray) -> float:
    """Sum over the (N, d) rows of the squared distance to their labelled centre, in float64 chunks."""
    total = 0.0
    for start in range(0, X.shape[0], _ASSIGN_CHUNK_ROWS):
        diff = X[start:start + _ASSIGN_CHUNK_ROWS].astype(np.float64) - centers[labels[start:start + _ASSIGN_CHUNK_ROWS]]
        total += float(np.einsum("ij,ij->", diff, diff))
    return total


def member_sums(X: np.ndarray, labels: np.ndarray, n_clusters: int) -> tuple[np.ndarray, np.ndarray]:
    """(M, d) rows with (M,) labels -> per-cluster float64 sums (k, d) and int64 counts (k,).

    A chunk at a time, as a (k, chunk) one-hot sparse matrix times the chunk's float64 rows.
    """
    counts = np.bincount(labels, minlength=n_clusters).astype(np.int64)
    sums = np.zeros((n_clusters, X.shape[1]), dtype=np.float64)
    for start in range(0, labels.shape[0], _ASSIGN_CHUNK_ROWS):
        chunk = labels[start:start + _ASSIGN_CHUNK_ROWS]
        one_hot = csr_matrix((np.ones(chunk.size), chunk, np.arange(chunk.size + 1)), shape=(chunk.size, n_clusters)).T
        sums += one_hot @ X[start:start + chunk.size].astype(np.float64)
    return sums, counts


def kmeans_plusplus(X: np.ndarray, n_clusters: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding (Arthur and Vassilvitskii; 2 + ln k trials per centre, as sklearn).

    X (N, d) -> (k, d) float32 rows of X. When every row coincides with a chosen centre,
    the rest are drawn uniformly (they duplicate a centre and stay empty).
    """
    sq_norms = np.einsum("ij,ij->i", X, X).astype(np.float64)

    def squared_distances(rows: np.ndarray) -> np.ndarray:  # (N, len(rows)) float64, clipped at 0
        return np.maximum(sq_norms[:, None] - 2.0 * (X @ X[rows].T) + sq_norms[rows], 0.0)

    n, trials = X.shape[0], 2 + int(np.log(n_clusters))
    picks = [int(rng.integers(n))]
    closest = squared_distances(np.array(picks))[:, 0]
    while len(picks) < n_clusters:
        potential = closest.sum()
        if potential <= 0.0:
            picks += rng.integers(n, size=n_clusters - len(picks)).tolist()
            break
        candidates = np.minimum(np.searchsorted(np.cumsum(closest), rng.random(trials) * potential, "right"), n - 1)
        candidate_closest = np.minimum(closest[:, None], squared_distances(candidates))
        best = int(candidate_closest.sum(axis=0).argmin())
        picks.append(int(candidates[best]))
        closest = candidate_closest[:, best]
    return X[np.array(picks)].astype(np.float32)


class RecoveryClusters:
    """k-means over the stored features, rebuilt once per episode.

    Parameters mirror ``ShieldConfig``: ``rule`` (a key of CLUSTER_RULES except
    "brute_force"), ``refit_rows``, ``refresh_rows``, ``max_iter`` and ``random_state``.
    ``n_scratch_`` is N at the last fresh k-means++ seeding.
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
        rescratch = n_tuples <= SCRATCH_MAX_ROWS and n_tuples >= SCRATCH_GROWTH * getattr(self, "n_scratch_", 0)
        if not self.is_fitted or n_tuples <= self.refit_rows or n_clusters < self.n_clusters_ or rescratch:
            with _blas().limit(limits=1, user_api="blas"):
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
        self._sums, self._counts = member_sums(X, self.labels_, self.n_clusters_)
        self._cache_live_centers()
        self.n_seen_ = self.n_scratch_ = X.shape[0]
        self.relabelled_ = None
        return self

    def nearest(self, feature: np.ndarray) -> int:
        """Id of the non-empty cluster whose cached centre is nearest to one feature (d,) float32.

        Empty clusters (duplicate centres of a fit on few distinct points, or clusters
        emptied by a re-assignment) are never returned.
        """
        distances = self._live_scaled @ feature  # -2 c.x: the -2 folded into the cached centres (same bits)
        distances += self._live_sq_norms
        return int(self._live_ids[distances.argmin()])

    def inertia(self, X: np.ndarray) -> float:
        """Sum of squared distances of X's rows to the centres of their current labels."""
        return inertia(X, self.cluster_centers_, self.labels_)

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
        self._live_scaled = self._live_centers * np.asarray(-2.0, dtype=self._live_centers.dtype)

    def _full_fit(self, X: np.ndarray, n_clusters: int) -> None:
        """Lloyd from the grown previous centres (k not shrinking) and from a fresh k-means++ seeding."""
        fits = []
        if self.is_fitted and n_clusters >= self.n_clusters_:
            fits.append(self._lloyd(X, self._grow_centers(X, self.cluster_centers_, n_clusters)))
        fits.append(self._lloyd(X, kmeans_plusplus(X, n_clusters, self._rng)))
        centers, labels, sums, counts, _ = min(fits, key=lambda fit: fit[4])  # the warm start wins ties
        self._set_centers(centers)
        self.labels_, self._sums, self._counts = labels, sums, counts
        self.n_scratch_, self._sweep_cursor = X.shape[0], 0
        self.relabelled_ = None

    def _lloyd(self, X: np.ndarray, centers: np.ndarray):
        """Lloyd's algorithm from (k, d) centres until no label changes (at most ``max_iter`` M-steps).

        Returns centres, labels (exact: the nearest of the returned centres), member sums,
        counts and inertia. An empty cluster keeps its centre.
        """
        labels = nearest_centers(X, centers, np.einsum("ij,ij->i", centers, centers))
        sums, counts = member_sums(X, labels, centers.shape[0])
        for _ in range(self.max_iter):
            centers = self._means(centers, sums, counts)
            fresh = nearest_centers(X, centers, np.einsum("ij,ij->i", centers, centers))
            if np.array_equal(fresh, labels):
                break
            labels = fresh
            sums, counts = member_sums(X, labels, centers.shape[0])
        return centers, labels, sums, counts, inertia(X, centers, labels)

    @staticmethod
    def _means(centers: np.ndarray, sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
        live = counts > 0
        moved = centers.copy()
        moved[live] = (sums[live] / counts[live, None]).astype(np.float32)
        return moved

    def _draw(self, weights: np.ndarray, count: int) -> np.ndarray:
        """k-means++ draw: up to ``count`` distinct indices with probability ~ weights (M,) >= 0.

        Rows of weight 0 (on a centre already) are never drawn, so fewer come back when
        fewer than ``count`` weights are non-zero.
        """
        offsite = np.flatnonzero(weights > 0.0)
        if offsite.size <= count:
            return offsite
        return self._rng.choice(offsite, size=count, replace=False, p=weights[offsite] / weights[offsite].sum())

    @staticmethod
    def _pad(centers: np.ndarray, n_clusters: int) -> np.ndarray:
        """Fill a shortfall of centres by repeating the last one (such a duplicate stays empty)."""
        return np.concatenate([centers, np.repeat(centers[-1:], n_clusters - centers.shape[0], axis=0)])

    def _grow_centers(self, X: np.ndarray, centers: np.ndarray, n_clusters: int) -> np.ndarray:
        """Append centres to (k, d) ``centers`` for a warm start: rows of X drawn k-means++ style."""
        if n_clusters <= centers.shape[0]:
            return centers
        _, sq_distances = nearest_centers(X, centers, np.einsum("ij,ij->i", centers, centers), with_distances=True)
        picks = self._draw(sq_distances, n_clusters - centers.shape[0])
        return self._pad(np.concatenate([centers, X[picks].astype(np.float32)]), n_clusters)

    def _incremental(self, X: np.ndarray, n_clusters: int) -> None:
        n_old, n_tuples = self.n_seen_, X.shape[0]
        # M-step: every centre moves to the exact mean of its members (running sums).
        self._set_centers(self._means(self.cluster_centers_, self._sums, self._counts))
        # E-step for the new tuples and a round-robin sweep of older ones (all of them while few).
        rows = np.concatenate([self._sweep_rows(n_old), np.arange(n_old, n_tuples)])
        pool = _rows_of(X, rows)
        fresh, sq_distances = self._assign(pool)
        if n_clusters > self.n_clusters_:  # the rule asks for more: draw them among these rows, k-means++ style
            fresh = self._add_centers(pool, fresh, sq_distances, n_clusters)
        labels = np.concatenate([self.labels_, np.full(n_tuples - n_old, -1, dtype=np.int64)])
        changed = fresh != labels[rows]
        moved, before, after = rows[changed], labels[rows[changed]], fresh[changed]
        known = before >= 0  # new tuples have no cluster to leave
        moved_rows = pool[changed]
        removed, removed_counts = member_sums(moved_rows[known], before[known], self.n_clusters_)
        added, added_counts = member_sums(moved_rows, after, self.n_clusters_)
        self._sums += added - removed
        self._counts += added_counts - removed_counts
        labels[moved] = after
        self.labels_ = labels
        self.relabelled_ = Relabelled(moved, before, after)

    def _assign(self, pool: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Nearest centre and squared distance of each (M, d) pool row; group-pruned when k is large."""
        skip = getattr(self, "_plain_rebuilds", 0)
        if self.n_clusters_ < center_groups.MIN_CENTERS or skip > 0:
            self._groups, self._plain_rebuilds = None, max(0, skip - 1)
            return nearest_centers(pool, self.cluster_centers_, self._sq_norms, with_distances=True)
        self._groups = center_groups.CenterGroups(self.cluster_centers_, self._sq_norms, getattr(self, "_groups", None),
                                                  np.random.default_rng(self.random_state))  # its own draws: the fit's stay as they were
        assigned = center_groups.nearest_in_parallel(self._groups, pool)
        if self._groups.compared_fraction > center_groups.FALLBACK_FRACTION:  # data without group structure:
            self._plain_rebuilds = center_groups.PLAIN_REBUILDS_AFTER_FALLBACK  # try the groups again later
        return assigned

    def _add_centers(self, pool: np.ndarray, labels: np.ndarray, sq_distances: np.ndarray, n_clusters: int) -> np.ndarray:
        """Grow to ``n_clusters`` centres drawn from the (M, d) pool; returns the pool's labels among all of them."""
        k, extra = self.n_clusters_, n_clusters - self.n_clusters_
        added = pool[self._draw(sq_distances, extra)].astype(np.float32)
        self._set_centers(self._pad(np.concatenate([self.cluster_centers_, added]), n_clusters))
        self._sums = np.concatenate([self._sums, np.zeros((extra, pool.shape[1]))])
        self._counts = np.concatenate([self._counts, np.zeros(extra, dtype=np.int64)])
        if added.shape[0]:  # a pool row nearer to a new centre moves there
            to_new = pool @ added.T
            to_new *= -2.0
            to_new += self._sq_norms[k:k + added.shape[0]]
            to_old = sq_distances - np.einsum("ij,ij->i", pool, pool)
            closer = to_new.min(axis=1) < to_old
            labels = np.where(closer, k + to_new.argmin(axis=1), labels)
        return labels

    def _sweep_rows(self, n_old: int) -> np.ndarray:
        count = min(self.refresh_rows, n_old)
        rows = (self._sweep_cursor + np.arange(count)) % max(n_old, 1)
        self._sweep_cursor = int((self._sweep_cursor + count) % max(n_old, 1))
        return rows.astype(np.int64)
