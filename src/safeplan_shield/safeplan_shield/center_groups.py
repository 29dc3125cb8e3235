"""Exact nearest-centre search pruned by groups of centres (the group filter of Yinyang
k-means, Ding et al., ICML 2015), for rebuilds with many clusters.

The k centres are split into G = k / 16 groups, each with a centroid g and a radius r
(the largest distance of its centres to g). By the triangle inequality every centre of
group m lies at least ``||x - g_m|| - r_m`` from a row x, so once x's nearest centre in
its nearest group is known, every group whose bound exceeds that distance is skipped.
Rows of well-separated clusters then touch a few groups instead of all k centres.

The result is ``clustering.nearest_centers``': each searched distance is the same float32
``||c||^2 - 2 x.c``, ties go to the lowest centre id, and a group is skipped only when its
bound clears the nearest distance by more than the float32 rounding of those values
(``_rounding``). The one difference is at float32 ties: the product's rounding depends on
how BLAS blocks it, so of two centres equally near a row to within ~1 ulp either may be
returned, by this search or by the full product (even for two identical centres).
The grouping only affects speed: it is refitted from the previous one with a few
Lloyd steps over the centres each time the centres move.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np

from . import clustering  # kmeans_plusplus, at call time (clustering imports this module)

MIN_CENTERS = 256  # below this, the full (rows, k) product is as cheap as the bookkeeping
FALLBACK_FRACTION = 0.4  # computing more of the (rows, k) distances than this costs more than the full product
PLAIN_REBUILDS_AFTER_FALLBACK = 15  # RecoveryClusters then skips the groups for this many rebuilds
PARALLEL_MIN_ROWS = 8192  # each of two threads gets at least this many rows, or one thread does all
CENTERS_PER_GROUP = 16  # Yinyang k-means uses k/10 groups; fewer, larger groups make fewer, larger products
_GROUP_LLOYD_STEPS = 10  # from a fresh k-means++ seeding of the groups
_WARM_LLOYD_STEPS = 1  # from the previous grouping (the centres moved a little)


def _sq_norms(rows: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", rows, rows)


class CenterGroups:
    """Groups of the (k, d) float32 ``centers`` for ``nearest``; ``previous`` warm-starts the grouping."""

    def __init__(self, centers: np.ndarray, center_sq_norms: np.ndarray, previous: "CenterGroups | None" = None,
                 rng: np.random.Generator | None = None, n_groups: int | None = None):
        k, dim = centers.shape
        n_groups = max(1, int(round(k / CENTERS_PER_GROUP))) if n_groups is None else n_groups
        if previous is not None and previous.centroids.shape[1] == dim and abs(previous.centroids.shape[0] - n_groups) <= n_groups // 4:
            n_groups = previous.centroids.shape[0]  # keep the grouping while k grows by under a quarter
            centroids = previous.centroids.astype(np.float64)
        else:
            rng = rng if rng is not None else np.random.default_rng(0)
            centroids = clustering.kmeans_plusplus(centers, n_groups, rng).astype(np.float64)
        points = centers.astype(np.float64)
        for _ in range(_GROUP_LLOYD_STEPS if previous is None else _WARM_LLOYD_STEPS):
            group_of = self._nearest(points, centroids)
            sums, counts = clustering.member_sums(points, group_of, n_groups)
            live = counts > 0
            centroids[live] = sums[live] / counts[live, None]
        group_of = self._nearest(points, centroids)
        self.centers, self.center_sq_norms = centers, center_sq_norms
        self.centroids = centroids.astype(np.float32)
        self._scaled_centroids = self.centroids * np.float32(-2.0)
        self._centroid_sq_norms32 = _sq_norms(self.centroids)
        # Exact radii in float64 about the float32 centroids the search uses.
        spread = points - self.centroids.astype(np.float64)[group_of]
        radius = np.zeros(n_groups)
        np.maximum.at(radius, group_of, np.sqrt(_sq_norms(spread)))
        self._radius32 = (radius * (1.0 + 1e-5)).astype(np.float32)  # widened for its float32 rounding
        order = np.argsort(group_of, kind="stable")  # ascending centre ids within each group
        bounds = np.searchsorted(group_of[order], np.arange(n_groups + 1))
        self.members = [order[bounds[m]:bounds[m + 1]] for m in range(n_groups)]
        self._sizes = np.diff(bounds)
        self.compared_fraction = None  # of the (rows, k) distances, how many the last ``nearest`` computed
        self._scaled = [(centers[ids] * np.float32(-2.0)).T.copy() for ids in self.members]
        self._max_center_sq = float(center_sq_norms.max()) if k else 0.0

    @staticmethod
    def _nearest(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
        return (_sq_norms(centroids)[None, :] - 2.0 * points @ centroids.T).argmin(axis=1)

    def _rounding(self, row_sq: np.ndarray) -> np.ndarray:
        """(M,) generous bound on the float32 error of a squared distance, per row."""
        dim = self.centers.shape[1]
        return 8.0 * (dim + 2) * float(np.finfo(np.float32).eps) * (row_sq + self._max_center_sq)

    def _search(self, X: np.ndarray, group: int, best_val: np.ndarray, best_id: np.ndarray,
                rows: slice | np.ndarray) -> None:
        """Fold group ``group``'s centres into the running (value, id) minimum of X's ``rows``."""
        ids = self.members[group]
        values = X[rows] @ self._scaled[group]
        values += self.center_sq_norms[ids]
        pick = values.argmin(axis=1)
        value = values[np.arange(values.shape[0]), pick]
        cand = ids[pick]
        held_val, held_id = best_val[rows], best_id[rows]
        better = (value < held_val) | ((value == held_val) & (cand < held_id))
        held_val[better], held_id[better] = value[better], cand[better]
        best_val[rows], best_id[rows] = held_val, held_id

    def nearest(self, X: np.ndarray, with_distances: bool = False):
        """(M, d) float32 rows -> (M,) int64 nearest-centre ids, as ``nearest_centers`` (and squared distances)."""
        m = X.shape[0]
        row_sq = _sq_norms(X)
        to_group = X @ self._scaled_centroids.T  # (M, G) squared distances to the group centroids
        to_group += self._centroid_sq_norms32
        to_group += row_sq[:, None]
        first = to_group.argmin(axis=1)
        by_group = np.argsort(first, kind="stable")
        bounds = np.searchsorted(first[by_group], np.arange(len(self.members) + 1))
        X_sorted = X[by_group]  # rows of one nearest group are contiguous: no gather per group
        sorted_val, sorted_id = np.empty(m, dtype=np.float32), np.empty(m, dtype=np.int64)
        for group in np.flatnonzero(np.diff(bounds)):  # each row's own group first: nothing to compare with yet
            ids, block = self.members[group], slice(bounds[group], bounds[group + 1])
            values = X_sorted[block] @ self._scaled[group]
            values += self.center_sq_norms[ids]
            pick = values.argmin(axis=1)
            sorted_val[block], sorted_id[block] = values[np.arange(pick.size), pick], ids[pick]
        best_val, best_id = np.empty_like(sorted_val), np.empty_like(sorted_id)
        best_val[by_group], best_id[by_group] = sorted_val, sorted_id
        # Group m may hold a nearer centre unless ||x - g_m|| - r_m > (nearest so far), i.e. unless
        # ||x - g_m||^2 > (nearest + r_m)^2. Each side is widened by the float32 rounding bound
        # (an extra sqrt(slack) on the distance covers the slack on ||x - g_m||^2) and by 1e-5
        # relative for this float32 arithmetic's own rounding.
        slack = np.sqrt(self._rounding(row_sq.astype(np.float64))).astype(np.float32)
        reach = np.sqrt(np.maximum(best_val + row_sq, 0.0) + slack * slack) + slack
        reach *= np.float32(1.0 + 1e-5)
        reach += slack
        reach = np.add.outer(reach, self._radius32)
        reach *= reach
        open_groups = to_group <= reach
        open_groups[np.arange(m), first] = False  # searched already
        open_groups = np.ascontiguousarray(open_groups.T)  # (G, M): each group's rows in one run
        compared = m * len(self.centroids) + int(np.diff(bounds) @ self._sizes) + int(open_groups.sum(axis=1) @ self._sizes)
        self.compared_fraction = compared / max(1, m * self.centers.shape[0])
        if self.compared_fraction > FALLBACK_FRACTION:  # the bounds prune too little here: the full product is cheaper
            return clustering.nearest_centers(X, self.centers, self.center_sq_norms, with_distances)
        for group in np.flatnonzero(open_groups.any(axis=1)):
            self._search(X, group, best_val, best_id, np.flatnonzero(open_groups[group]))
        if not with_distances:
            return best_id
        return best_id, np.maximum(best_val + row_sq, 0.0)


@cache
def _pool() -> ThreadPoolExecutor | None:
    """Two threads when this process may use two cores: BLAS and numpy's loops release the GIL."""
    return ThreadPoolExecutor(2, thread_name_prefix="safeplan-assign") if len(os.sched_getaffinity(0)) > 1 else None


def nearest_in_parallel(groups: CenterGroups, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``groups.nearest(X, with_distances=True)``, the two halves of X on two threads when X is large.

    Rows are independent, so the result is the one-thread result up to BLAS's blocking of the
    products (the last bit of a distance, hence the float32-tie caveat of the module docstring).
    """
    pool = _pool() if X.shape[0] >= 2 * PARALLEL_MIN_ROWS else None
    if pool is None:
        return groups.nearest(X, with_distances=True)
    half = X.shape[0] // 2
    with clustering._blas().limit(limits=1, user_api="blas"):  # two threads, not two BLAS pools each
        first, second = pool.submit(groups.nearest, X[:half], True), pool.submit(groups.nearest, X[half:], True)
        (labels_a, distances_a), (labels_b, distances_b) = first.result(), second.result()
    return np.concatenate([labels_a, labels_b]), np.concatenate([distances_a, distances_b])
