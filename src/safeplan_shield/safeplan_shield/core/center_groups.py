"""k-means kernels: the exact nearest-centre E-step (full and group-pruned), member sums,
inertia and greedy k-means++ seeding.

This module never imports the estimator (clustering.py imports it), as sklearn's
KMeans imports its ``_k_means_*`` kernels and never the reverse.

Nearest centre, canonically
---------------------------
Distances are float32 ``||c||^2 - 2 x.c`` (``nearest_centers``), whose rounding depends on
how BLAS blocks the product: even two identical centres can get different values for
one row. So that every E-step (full product, group-pruned search, one or two threads,
any chunking) returns the same label, the nearest centre is defined exactly:

* among identical centres only the lowest id is ever a candidate (``distinct_centers``);
* a row whose float32 runner-up lies within twice the rounding bound of its float32
  minimum (``tie_window``: a rigorous bound on the float32 error, with a margin) is
  a near tie: its candidates are every centre within that window, compared by their
  squared distance in float64 with a fixed summation order (``exact_sq_distances``),
  the lowest id winning exact ties (``_resolve_near_ties``).

The row's exactly nearest centre always lies in that window, so the result is the same
function of (row, centres) whichever way the float32 values were computed.

Group-pruned search (the group filter of Yinyang k-means, Ding et al., ICML 2015)
--------------------------------------------------------------------------------
For rebuilds with many clusters the k centres are split into about k / 16 groups, each
with a centroid g and a radius r (the largest distance of its centres to g). By the
triangle inequality every centre of group m lies at least ``||x - g_m|| - r_m`` from a
row x, so once x's nearest centre in its nearest group is known, every group whose bound
exceeds that distance (plus the float32 rounding of those values, ``_rounding``) is
skipped. Rows of well-separated clusters then touch a few groups instead of all k
centres. Every group has at least one centre: groups the grouping's Lloyd steps leave
empty (duplicate seeds, or a warm start from centres that moved) are dropped.
The grouping only affects speed: it is refitted from the previous one with a few Lloyd
steps over the centres each time the centres move.
"""
from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from functools import cache

import numpy as np
from scipy.sparse import csr_matrix
from threadpoolctl import ThreadpoolController

MIN_CENTERS = 256  # below this, the full (rows, k) product is as cheap as the bookkeeping
FALLBACK_FRACTION = 0.4  # computing more of the (rows, k) distances than this costs more than the full product
PLAIN_REBUILDS_AFTER_FALLBACK = 15  # RecoveryClusters then skips the groups for this many rebuilds
PARALLEL_MIN_ROWS = 8192  # each of two threads gets at least this many rows, or one thread does all
CENTERS_PER_GROUP = 16  # Yinyang k-means uses k/10 groups; fewer, larger groups make fewer, larger products
_GROUP_LLOYD_STEPS = 10  # from a fresh k-means++ seeding of the groups
_WARM_LLOYD_STEPS = 1  # from the previous grouping (the centres moved a little)
_ASSIGN_CHUNK_ROWS = 8192  # keeps the (rows, k) distance block in cache
_FEW_CENTERS = 16  # up to this many centres, nearest_centers loops over them (row-wise reductions of short rows are slow)
_EPS32 = float(np.finfo(np.float32).eps)


@cache
def _blas() -> ThreadpoolController:
    """Full fits run BLAS on one thread, as sklearn's KMeans does: their small products lose
    more to thread hand-offs than they gain, most when other processes share the cores."""
    return ThreadpoolController()


def _sq_norms(rows: np.ndarray) -> np.ndarray:
    return np.einsum("ij,ij->i", rows, rows)


# -- the canonical nearest centre ----------------------------------------------------
def distinct_centers(centers: np.ndarray, with_twins: bool = False):
    """(k,) bool: True for each centre that no lower-id centre equals exactly (the ones that can win);
    ``with_twins``: also (k,) bool, True for each centre another centre equals exactly.

    Centres are sorted by a float64 key (a fixed combination of their coordinates, summed in
    order, so equal rows get equal keys) and each is compared with the one before it. A copy this
    missed would merely be kept: near ties are settled exactly anyway."""
    k = centers.shape[0]
    keep, twins = np.ones(k, dtype=bool), np.zeros(k, dtype=bool)
    if k > 1:
        key = np.cumsum(centers.astype(np.float64) * _key_weights(centers.shape[1]), axis=1)[:, -1]  # a fixed order per row
        order = np.argsort(key, kind="stable")  # equal keys: ascending ids
        same = key[order[1:]] == key[order[:-1]]
        if same.any():
            earlier, later = order[:-1][same], order[1:][same]
            copy = np.all(centers[earlier] == centers[later], axis=1)
            keep[later[copy]] = False
            twins[earlier[copy]] = twins[later[copy]] = True
    return (keep, twins) if with_twins else keep


@cache
def _key_weights(dim: int) -> np.ndarray:
    return np.random.default_rng(12345).uniform(1.0, 2.0, size=dim)


def tie_window(row_sq: np.ndarray, max_center_sq: float, dim: int) -> np.ndarray:
    """(M,) float32: 3 B per row, B a bound on the float32 error of ``||c||^2 - 2 x.c``.

    Whatever the summation order, the product errs by at most d u 2 |x| |c| <= d u (|x|^2 + |c|^2)
    (u = eps / 2), ||c||^2 by d u |c|^2 and the final sum by u (|x|^2 + 2 |c|^2): so
    B = (d + 2) u (|x|^2 + 2 max |c|^2). Two such values differ from their true difference by
    at most 2 B; a distance that adds ||x||^2 (its own d u |x|^2) errs by at most 2 B."""
    return (1.5 * (dim + 2) * _EPS32 * (np.asarray(row_sq, np.float64) + 2.0 * max_center_sq)).astype(np.float32)


def exact_sq_distances(rows: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """(P,) float64 ||rows[p] - centers[p]||^2 of paired (P, d) float32 rows, summed in a fixed order.

    The differences of float32 values are exact in float64; the sequential sum (cumsum) makes
    each value a function of its pair alone, whatever P is."""
    diff = rows.astype(np.float64) - centers.astype(np.float64)
    diff *= diff
    if diff.shape[1] == 0:
        return np.zeros(diff.shape[0])
    return np.cumsum(diff, axis=1)[:, -1]


def _resolve_near_ties(X: np.ndarray, rows: np.ndarray, values: np.ndarray, window: np.ndarray,
                       centers: np.ndarray, ids: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Canonical nearest centre of the near-tie rows ``X[rows]``.

    ``values`` (R, c): float32 distances of those rows to the c centres ``ids`` (all centres
    when None), +inf for centres that cannot win; ``window`` (R,): their tie windows.
    Returns (R,) chosen centre ids and their float32 values from ``values``."""
    best = values.min(axis=1)
    cand_row, cand_col = np.divmod(np.flatnonzero(values <= (best + window)[:, None]), values.shape[1])  # ascending ids per row
    cand_id = cand_col if ids is None else ids[cand_col]
    exact = exact_sq_distances(X[rows[cand_row]], centers[cand_id])
    order = np.lexsort((cand_id, exact, cand_row))  # per row: smallest exact distance, then lowest id
    first = np.concatenate([[True], cand_row[order][1:] != cand_row[order][:-1]])
    pick = order[first]
    return cand_id[pick], values[cand_row[pick], cand_col[pick]]


def _near_tie_rows(values: np.ndarray, chosen: np.ndarray, best: np.ndarray, window: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rows of (R, c) float32 ``values`` whose runner-up is within ``window`` of ``best`` (chosen: argmin),
    and every row's runner-up value (+inf with one centre). Overwrites the chosen entries with +inf."""
    if values.shape[1] < 2:
        return np.zeros(0, dtype=np.int64), np.full(values.shape[0], np.inf, dtype=np.float32)
    values[np.arange(values.shape[0]), chosen] = np.inf
    second = values.min(axis=1)
    return np.flatnonzero(second <= best + window), second


def nearest_centers(X: np.ndarray, centers: np.ndarray, center_sq_norms: np.ndarray, with_distances: bool = False,
                    with_second: bool = False):
    """(M, d) rows -> (M,) index of the nearest of the (k, d) centres, computed in chunks.

    Distances are ||c||^2 - 2 x.c in float32 (float32 rows and centres); the -2 is folded
    into the centres before the product, which scales every partial sum by a power of two
    and so gives the same bits as scaling the product, one pass over the block fewer. Near
    ties are settled exactly (module docstring), so the labels are those of any other E-step.
    ``with_distances``: also return the (M,) float32 squared distances to those centres;
    ``with_second``: and to the runner-up among all k centres (an exact copy of the nearest, or a
    near tie's runner-up: the nearest's distance), for distance bounds.
    """
    labels = np.empty(X.shape[0], dtype=np.int64)
    nearest = np.empty(X.shape[0], dtype=np.float32)
    runner_up = np.empty(X.shape[0], dtype=np.float32)
    row_sq = _sq_norms(X)
    if X.shape[0]:
        live, twins = distinct_centers(centers, with_twins=True)
        norms = np.where(live, center_sq_norms, np.float32(np.inf)).astype(np.float32)
        max_center_sq = float(center_sq_norms[live].max())
        scaled = (centers * np.asarray(-2.0, dtype=centers.dtype)).T
    for start in range(0, X.shape[0], _ASSIGN_CHUNK_ROWS):
        block = X[start:start + _ASSIGN_CHUNK_ROWS]
        stop = start + block.shape[0]
        chosen = labels[start:stop]
        window = tie_window(row_sq[start:stop], max_center_sq, X.shape[1])
        if centers.shape[0] <= _FEW_CENTERS:  # (k, rows) and a loop over the k centres: no slow row-wise reductions
            by_center = scaled.T @ block.T
            by_center += norms[:, None]
            best = by_center.min(axis=0)
            chosen[:] = centers.shape[0] - 1
            for center in range(centers.shape[0] - 2, -1, -1):
                chosen[by_center[center] == best] = center
            second = np.full(block.shape[0], np.inf, dtype=np.float32)
            for center in range(centers.shape[0]):
                np.minimum(second, np.where(chosen == center, np.float32(np.inf), by_center[center]), out=second)
            nearest[start:stop], runner_up[start:stop] = best, second
            ties = np.flatnonzero(second <= best + window)
            distances = by_center[:, ties].T if ties.size else None
        else:
            distances = block @ scaled
            distances += norms
            np.argmin(distances, axis=1, out=chosen)
            best = distances[np.arange(block.shape[0]), chosen]
            nearest[start:stop] = best
            ties, runner_up[start:stop] = _near_tie_rows(distances, chosen, best, window)
            if ties.size:
                distances = distances[ties]
                distances[np.arange(ties.size), chosen[ties]] = best[ties]  # the minima _near_tie_rows overwrote
        if ties.size:
            chosen[ties], nearest[start + ties] = _resolve_near_ties(block, ties, distances, window[ties], centers)
            runner_up[start + ties] = nearest[start + ties]
    if not (with_distances or with_second):
        return labels
    out = (labels, np.maximum(nearest + row_sq, 0.0))
    if not with_second:
        return out
    if X.shape[0] and twins.any():  # a copy of the nearest centre is as near: it is the runner-up
        runner_up = np.where(twins[labels], nearest, runner_up)
    return out + (np.maximum(runner_up + row_sq, 0.0),)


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
    if labels.shape[0] <= 64:  # a few rows: cheaper than building the sparse matrix
        np.add.at(sums, labels, X.astype(np.float64))
        return sums, counts
    for start in range(0, labels.shape[0], _ASSIGN_CHUNK_ROWS):
        chunk = labels[start:start + _ASSIGN_CHUNK_ROWS]
        one_hot = csr_matrix((np.ones(chunk.size), chunk, np.arange(chunk.size + 1)), shape=(chunk.size, n_clusters)).T
        sums += one_hot @ X[start:start + chunk.size].astype(np.float64)
    return sums, counts


class KMeansPlusPlus:
    """Greedy k-means++ seeding (Arthur and Vassilvitskii; 2 + ln k trials per centre, as sklearn),
    one centre per ``step`` so that a seeding can be spread over several calls.

    X (N, d) -> ``centers()`` (k, d) float32 rows of X once ``done``. When every row
    coincides with a chosen centre, the rest are drawn uniformly (they duplicate a centre
    and stay empty). ``step_pairs`` is the row-centre distances one step computes.
    """

    def __init__(self, X: np.ndarray, n_clusters: int, rng: np.random.Generator):
        self.X, self.n_clusters, self._rng = X, n_clusters, rng
        self._sq = np.einsum("ij,ij->i", X, X).astype(np.float64)
        self.trials = 2 + int(np.log(n_clusters))
        self.step_pairs = X.shape[0] * self.trials
        self.picks = [int(rng.integers(X.shape[0]))]
        self._closest = self._squared_distances(np.array(self.picks))[:, 0]

    def _squared_distances(self, rows: np.ndarray) -> np.ndarray:  # (N, len(rows)) float64, clipped at 0
        return np.maximum(self._sq[:, None] - 2.0 * (self.X @ self.X[rows].T) + self._sq[rows], 0.0)

    @property
    def done(self) -> bool:
        return len(self.picks) >= self.n_clusters

    def step(self) -> None:
        n = self.X.shape[0]
        potential = self._closest.sum()
        if potential <= 0.0:
            self.picks += self._rng.integers(n, size=self.n_clusters - len(self.picks)).tolist()
            return
        candidates = np.minimum(np.searchsorted(np.cumsum(self._closest), self._rng.random(self.trials) * potential, "right"), n - 1)
        candidate_closest = np.minimum(self._closest[:, None], self._squared_distances(candidates))
        best = int(candidate_closest.sum(axis=0).argmin())
        self.picks.append(int(candidates[best]))
        self._closest = candidate_closest[:, best]

    def centers(self) -> np.ndarray:
        return self.X[np.array(self.picks)].astype(np.float32)


def kmeans_plusplus(X: np.ndarray, n_clusters: int, rng: np.random.Generator) -> np.ndarray:
    """Greedy k-means++ seeding of (k, d) float32 rows of X (N, d) in one call (``KMeansPlusPlus``)."""
    seeding = KMeansPlusPlus(X, n_clusters, rng)
    while not seeding.done:
        seeding.step()
    return seeding.centers()


# -- group-pruned search ---------------------------------------------------------------
class CenterGroups:
    """Groups of the (k, d) float32 ``centers`` for ``nearest``; ``previous`` warm-starts the grouping.

    Only ``distinct_centers`` are grouped (a duplicate of a lower id never wins); every group
    in ``members`` holds at least one centre."""

    def __init__(self, centers: np.ndarray, center_sq_norms: np.ndarray, previous: "CenterGroups | None" = None,
                 rng: np.random.Generator | None = None, n_groups: int | None = None):
        k, dim = centers.shape
        self.live = distinct_centers(centers)
        live_ids = np.flatnonzero(self.live)
        points = centers[live_ids].astype(np.float64)
        n_groups = max(1, int(round(k / CENTERS_PER_GROUP))) if n_groups is None else n_groups
        n_groups = min(n_groups, live_ids.size)
        if previous is not None and previous.centroids.shape[1] == dim and abs(previous.centroids.shape[0] - n_groups) <= n_groups // 4:
            n_groups = previous.centroids.shape[0]  # keep the grouping while k grows by under a quarter
            centroids = previous.centroids.astype(np.float64)
        else:
            rng = rng if rng is not None else np.random.default_rng(0)
            centroids = kmeans_plusplus(centers[live_ids], n_groups, rng).astype(np.float64)
        for _ in range(_GROUP_LLOYD_STEPS if previous is None else _WARM_LLOYD_STEPS):
            group_of = self._nearest(points, centroids)
            sums, counts = member_sums(points, group_of, centroids.shape[0])
            live = counts > 0
            centroids[live] = sums[live] / counts[live, None]
        group_of = self._nearest(points, centroids)
        used, group_of = np.unique(group_of, return_inverse=True)  # drop the groups left without a centre
        group_of = group_of.reshape(-1)
        n_groups = used.size
        self.centers, self.center_sq_norms = centers, center_sq_norms
        self.centroids = centroids[used].astype(np.float32)
        self._scaled_centroids = self.centroids * np.float32(-2.0)
        self._centroid_sq_norms32 = _sq_norms(self.centroids)
        # Exact radii in float64 about the float32 centroids the search uses.
        spread = points - self.centroids.astype(np.float64)[group_of]
        radius = np.zeros(n_groups)
        np.maximum.at(radius, group_of, np.sqrt(_sq_norms(spread)))
        self._radius32 = (radius * (1.0 + 1e-5)).astype(np.float32)  # widened for its float32 rounding
        order = np.argsort(group_of, kind="stable")  # ascending centre ids within each group
        bounds = np.searchsorted(group_of[order], np.arange(n_groups + 1))
        self.members = [live_ids[order[bounds[m]:bounds[m + 1]]] for m in range(n_groups)]
        self._sizes = np.diff(bounds)
        self.compared_fraction = None  # of the (rows, k) distances, how many the last ``nearest`` computed
        self._scaled = [(centers[ids] * np.float32(-2.0)).T.copy() for ids in self.members]
        self._ones = [np.ones(ids.size, dtype=np.float32) for ids in self.members]
        self._max_center_sq = float(center_sq_norms[live_ids].max()) if k else 0.0
        self._live_norms = np.where(self.live, center_sq_norms, np.float32(np.inf)).astype(np.float32)

    @staticmethod
    def _nearest(points: np.ndarray, centroids: np.ndarray) -> np.ndarray:
        return (_sq_norms(centroids)[None, :] - 2.0 * points @ centroids.T).argmin(axis=1)

    def _rounding(self, row_sq: np.ndarray) -> np.ndarray:
        """(M,) generous bound on the float32 error of a squared distance, per row."""
        dim = self.centers.shape[1]
        return 8.0 * (dim + 2) * _EPS32 * (row_sq + self._max_center_sq)

    def _search(self, X: np.ndarray, group: int, best_val: np.ndarray, best_id: np.ndarray, tied: np.ndarray,
                window: np.ndarray, rows: slice | np.ndarray) -> None:
        """Fold group ``group``'s centres into the running (value, id) minimum of X's ``rows``; ``tied``
        marks rows with another searched centre within ``window`` of their minimum (a near tie)."""
        ids = self.members[group]
        values = X[rows] @ self._scaled[group]
        values += self.center_sq_norms[ids]
        pick = values.argmin(axis=1)
        value = values[np.arange(values.shape[0]), pick]
        reach = value + window[rows]
        inner = (values <= reach[:, None]).astype(np.float32) @ self._ones[group] > 1.5  # a second centre in the window
        cand = ids[pick]
        held_val, held_id, held_tied = best_val[rows], best_id[rows], tied[rows]
        better = (value < held_val) | ((value == held_val) & (cand < held_id))
        # new minimum from this group: a tie if the old one or another of the group is in its window;
        # the old minimum kept: a tie if this group reaches into its window, or one was there already.
        held_tied = np.where(better, (held_val <= reach) | inner, held_tied | (value <= held_val + window[rows]))
        held_val[better], held_id[better] = value[better], cand[better]
        best_val[rows], best_id[rows], tied[rows] = held_val, held_id, held_tied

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
        window = tie_window(row_sq, self._max_center_sq, X.shape[1])
        window_sorted = window[by_group]
        sorted_val, sorted_id = np.empty(m, dtype=np.float32), np.empty(m, dtype=np.int64)
        sorted_tied = np.zeros(m, dtype=bool)
        for group in np.flatnonzero(np.diff(bounds)):  # each row's own group first: nothing to compare with yet
            ids, block = self.members[group], slice(bounds[group], bounds[group + 1])
            values = X_sorted[block] @ self._scaled[group]
            values += self.center_sq_norms[ids]
            pick = values.argmin(axis=1)
            value = values[np.arange(pick.size), pick]
            sorted_val[block], sorted_id[block] = value, ids[pick]
            if ids.size > 1:  # a second centre of the group in the row's window (a matrix product counts fastest)
                sorted_tied[block] = (values <= (value + window_sorted[block])[:, None]).astype(np.float32) @ self._ones[group] > 1.5
        best_val, best_id, tied = np.empty_like(sorted_val), np.empty_like(sorted_id), np.empty_like(sorted_tied)
        best_val[by_group], best_id[by_group], tied[by_group] = sorted_val, sorted_id, sorted_tied
        # Group m may hold a nearer centre unless ||x - g_m|| - r_m > (nearest so far), i.e. unless
        # ||x - g_m||^2 > (nearest + r_m)^2. Each side is widened by the float32 rounding bound
        # (an extra sqrt(slack) on the distance covers the slack on ||x - g_m||^2) and by 1e-5
        # relative for this float32 arithmetic's own rounding. A skipped group's centres are
        # then farther than the nearest by more than the tie window: no near tie hides there.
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
            return nearest_centers(X, self.centers, self.center_sq_norms, with_distances)
        for group in np.flatnonzero(open_groups.any(axis=1)):
            self._search(X, group, best_val, best_id, tied, window, np.flatnonzero(open_groups[group]))
        ties = np.flatnonzero(tied)
        if ties.size:  # near ties: every centre's value for those rows, then the exact comparison
            values = X[ties] @ (self.centers * np.float32(-2.0)).T
            values += self._live_norms
            best_id[ties], best_val[ties] = _resolve_near_ties(X, ties, values, window[ties], self.centers)
        if not with_distances:
            return best_id
        return best_id, np.maximum(best_val + row_sq, 0.0)


@cache
def _pool() -> ThreadPoolExecutor | None:
    """Two threads when this process may use two cores: BLAS and numpy's loops release the GIL."""
    return ThreadPoolExecutor(2, thread_name_prefix="safeplan-assign") if len(os.sched_getaffinity(0)) > 1 else None


def nearest_in_parallel(groups: CenterGroups, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``groups.nearest(X, with_distances=True)``, the two halves of X on two threads when X is large.

    Rows are independent and near ties are settled exactly, so the labels are the one-thread
    labels; the distances agree up to BLAS's blocking of the products (their last bits).
    """
    pool = _pool() if X.shape[0] >= 2 * PARALLEL_MIN_ROWS else None
    if pool is None:
        return groups.nearest(X, with_distances=True)
    half = X.shape[0] // 2
    with _blas().limit(limits=1, user_api="blas"):  # two threads, not two BLAS pools each
        first, second = pool.submit(groups.nearest, X[:half], True), pool.submit(groups.nearest, X[half:], True)
        (labels_a, distances_a), (labels_b, distances_b) = first.result(), second.result()
    return np.concatenate([labels_a, labels_b]), np.concatenate([distances_a, distances_b])
