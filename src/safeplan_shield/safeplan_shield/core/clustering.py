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
  with the same result. When the rule asks for more clusters, the new centres are drawn
  among those rows, k-means++ style;
* while the sweep covers the buffer (N <= ``refresh_rows``), an incremental rebuild then
  improves the clustering the way a from-scratch fit would find it (issue 21: warm starts
  alone drifted to 1.1-1.5x the inertia of ``KMeans(n_init=10)`` on real buffers, and
  stayed in local minima a fresh seeding avoids): ``relocate`` moves up to
  ``RELOCATIONS`` centres, one at a time, to regions the centres serve worst (tuples of a
  region the buffer had not reached, or a mode two centres share), keeping each move only
  if the inertia falls; then ``_settle`` runs up to ``SETTLE_STEPS`` more Lloyd steps over
  all tuples, re-assigning only the rows whose distance bounds (Hamerly's) allow a change.
  Every label stays exact for the centres in use;
* each time N has grown ``SCRATCH_GROWTH``-fold since the last from-scratch seeding, and
  while N <= ``SCRATCH_MAX_ROWS`` (where it stays cheap), the rebuild is a full fit
  again, so the incremental path cannot drift far from a fresh clustering.

Every E-step gives the same labels (full product, group-pruned, any chunking or thread
count): near ties are settled exactly (center_groups.py). Fitted attributes end in ``_``
as in sklearn. Per-step lookups use the cached centres and their squared norms
(``nearest``), never ``predict``.
"""
from __future__ import annotations

import numpy as np

from . import center_groups
from .center_groups import (_blas, exact_sq_distances, inertia, kmeans_plusplus, member_sums,  # noqa: F401  (re-exported)
                            nearest_centers, tie_window)
from .cluster_index import ClusterIndex, Relabelled, build_cluster_index  # noqa: F401  (re-exported)

# Table II columns: rule name -> exponent p in k = N**p. "brute_force" stores no clusters.
CLUSTER_RULES = {"pow_1_10": 0.1, "cbrt": 1.0 / 3.0, "sqrt": 0.5, "pow_8_10": 0.8, "brute_force": None}
SCRATCH_GROWTH = 2.0  # a full fit with a fresh seeding each time N doubles since the last one ...
SCRATCH_MAX_ROWS = 2048  # ... up to this many tuples (docs/benchmarks.md: cost per fit)
RELOCATIONS = 8  # centre moves an incremental rebuild may keep (relocate), while the sweep covers the buffer
RELOCATE_CANDIDATES = 3  # centres tried for each move, cheapest to remove first
RELOCATE_TARGETS = 16  # rows drawn (k-means++ style) as places a centre could move to; the best is tried
RELOCATE_STEPS = 3  # E-steps of a trial move (the moved centre goes to its members' mean between them)
RELOCATE_MAX_CENTERS = 1024  # above, no moves: their (k, k) centre distances cost more than they win
SETTLE_STEPS = 5  # Lloyd steps an incremental rebuild adds (bounded; stops when no label can change) ...
SETTLE_PAIRS = 4 << 20  # ... while it has computed fewer row-centre distances than this


def _rows_of(X: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``X[rows]`` for the sweep's rows (at most two ascending runs) and the new ones, copied as slices."""
    breaks = np.flatnonzero(np.diff(rows) != 1) + 1
    if breaks.size > 3:
        return X[rows]
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [rows.size]])
    return np.concatenate([X[rows[a]:rows[b - 1] + 1] for a, b in zip(starts, stops) if b > a] or [X[:0]])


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


def relocate(X: np.ndarray, centers: np.ndarray, labels: np.ndarray, sums: np.ndarray, counts: np.ndarray,
             moves: int, rng: np.random.Generator) -> np.ndarray:
    """Local search for k-means (a swap step): up to ``moves`` times, move one centre to the place that
    would serve the rows best, re-assign exactly the rows that can change, let the moved centre go to
    its members' mean and re-assign again, and keep the move only if the inertia falls.

    Fresh tuples far from every centre (a region the buffer did not cover yet) get a centre this way
    instead of waiting for a fresh seeding. The place is the best, by the inertia a centre there would
    save, of ``RELOCATE_TARGETS`` rows drawn with probability ~ their squared distance and the
    farthest row. The centres tried are empty ones, else the ``RELOCATE_CANDIDATES`` whose members
    cost least to hand over (count times the squared distance to the nearest other centre).
    X (N, d) with exact ``labels`` (N,) for the (k, d) ``centers``; ``labels``, ``sums`` and
    ``counts`` are updated in place. Returns the new centres (``centers`` itself when none moved).
    """
    n, dim = X.shape
    diff = X - centers[labels]
    dist = np.einsum("ij,ij->i", diff, diff).astype(np.float64)
    row_sq = np.einsum("ij,ij->i", X, X)
    for _ in range(moves):
        total = dist.sum()
        if total <= 0.0:
            break
        places = np.unique(np.concatenate([[int(dist.argmax())], rng.choice(n, size=RELOCATE_TARGETS, p=dist / total)]))
        to_places = np.maximum(row_sq[None, :] - 2.0 * (X[places] @ X.T) + row_sq[places][:, None], 0.0)
        saved = np.maximum(dist[None, :] - to_places, 0.0).sum(axis=1)
        target = int(places[saved.argmax()])
        empty = np.flatnonzero(counts == 0)
        if empty.size:
            candidates = empty[:1]
        else:
            c64 = centers.astype(np.float64)
            between = np.einsum("ij,ij->i", c64, c64)
            between = np.maximum(between[:, None] + between[None, :] - 2.0 * c64 @ c64.T, 0.0)
            np.fill_diagonal(between, np.inf)
            cost = counts * between.min(axis=1)
            candidates = np.argsort(cost, kind="stable")[:RELOCATE_CANDIDATES]
            candidates = candidates[cost[candidates] < saved.max()]
        for j in candidates:
            trial, trial_labels, trial_dist = centers.copy(), labels.copy(), dist.copy()
            trial[j] = X[target]
            for step in range(RELOCATE_STEPS):
                trial_sq = np.einsum("ij,ij->i", trial, trial)
                to_j = X - trial[j]
                to_j = np.einsum("ij,ij->i", to_j, to_j)
                window = 2.0 * tie_window(row_sq, float(trial_sq.max()), dim)  # generous: a miss would leave a label stale
                rows = np.flatnonzero((trial_labels == j) | (to_j <= trial_dist + window))
                trial_labels[rows] = nearest_centers(X[rows], trial, trial_sq)
                moved = X[rows] - trial[trial_labels[rows]]
                trial_dist[rows] = np.einsum("ij,ij->i", moved, moved)
                members = trial_labels == j
                if step + 1 < RELOCATE_STEPS and members.any():
                    trial[j] = X[members].astype(np.float64).mean(axis=0).astype(np.float32)
            if trial_dist.sum() < total * (1.0 - 1e-9):
                changed = np.flatnonzero(trial_labels != labels)
                removed, removed_counts = member_sums(X[changed], labels[changed], centers.shape[0])
                added, added_counts = member_sums(X[changed], trial_labels[changed], centers.shape[0])
                sums += added - removed
                counts += added_counts - removed_counts
                labels[:] = trial_labels
                centers, dist = trial, trial_dist
                break
        else:
            break  # no candidate lowered the inertia
    return centers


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
        self._relocate_rng = np.random.default_rng([random_state, 22])  # its own draws: the fits' stay as they were
        self.n_relocated_ = 0  # centre moves kept by relocate, over all rebuilds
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
            before = self.labels_
            self._incremental(X, n_clusters)
            if n_tuples <= self.refresh_rows:  # the sweep covered every tuple: all labels are exact
                with _blas().limit(limits=1, user_api="blas"):
                    relocated = self._relocate(X)
                    settled = self._settle(X, None if relocated else self._bounds)
                if relocated or settled:  # the rows that changed over all of this rebuild's steps
                    before = np.concatenate([before, np.full(n_tuples - before.size, -1, dtype=np.int64)])
                    rows = np.flatnonzero(before != self.labels_)
                    self.relabelled_ = Relabelled(rows, before[rows], self.labels_[rows])
        self._cache_live_centers()
        self.n_seen_, self._bounds = n_tuples, None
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

    def _draw(self, X: np.ndarray, sq_distances: np.ndarray, count: int, max_center_sq: float,
              rng: np.random.Generator, row_sq: np.ndarray | None = None) -> np.ndarray:
        """k-means++ draw of up to ``count`` distinct rows of X (M, d), with probability ~ their
        squared distances (M,) to their nearest centre; returns the drawn rows' indices.

        A row within float32 rounding of its centre (on it) gets weight 0 and is never drawn, nor
        is a second copy of a feature already drawn, so fewer come back when fewer than ``count``
        distinct features lie off the centres. ``row_sq``: the rows' squared norms, when known."""
        row_sq = np.einsum("ij,ij->i", X, X) if row_sq is None else row_sq
        weights = np.where(sq_distances > tie_window(row_sq, max_center_sq, X.shape[1]),
                           sq_distances.astype(np.float64), 0.0)
        offsite = np.flatnonzero(weights > 0.0)
        if offsite.size > count:
            offsite = rng.choice(offsite, size=count, replace=False, p=weights[offsite] / weights[offsite].sum())
        if offsite.size < 2:
            return offsite
        drawn = np.ascontiguousarray(X[offsite])
        _, first = np.unique(drawn.view(np.dtype((np.void, drawn.dtype.itemsize * drawn.shape[1]))).ravel(), return_index=True)
        return offsite[np.sort(first)]

    @staticmethod
    def _pad(centers: np.ndarray, n_clusters: int) -> np.ndarray:
        """Fill a shortfall of centres by repeating the last one (such a duplicate stays empty)."""
        return np.concatenate([centers, np.repeat(centers[-1:], n_clusters - centers.shape[0], axis=0)])

    def _grow_centers(self, X: np.ndarray, centers: np.ndarray, n_clusters: int) -> np.ndarray:
        """Append centres to (k, d) ``centers`` for a warm start: rows of X drawn k-means++ style."""
        if n_clusters <= centers.shape[0]:
            return centers
        centers_sq = np.einsum("ij,ij->i", centers, centers)
        _, sq_distances = nearest_centers(X, centers, centers_sq, with_distances=True)
        picks = self._draw(X, sq_distances, n_clusters - centers.shape[0], float(centers_sq.max()), self._rng)
        return self._pad(np.concatenate([centers, X[picks].astype(np.float32)]), n_clusters)

    def _incremental(self, X: np.ndarray, n_clusters: int) -> None:
        """One Lloyd step: M-step, then the E-step of the new tuples and a sweep of older ones."""
        n_old, n_tuples = self.n_seen_, X.shape[0]
        # M-step: every centre moves to the exact mean of its members (running sums).
        self._set_centers(self._means(self.cluster_centers_, self._sums, self._counts))
        # E-step for the new tuples and a round-robin sweep of older ones (all of them while few).
        rows = np.concatenate([self._sweep_rows(n_old), np.arange(n_old, n_tuples)])
        pool = _rows_of(X, rows)
        fresh, sq_distances, runner_up = self._assign(pool)
        if n_clusters > self.n_clusters_:  # the rule asks for more: draw them among these rows, k-means++ style
            with _blas().limit(limits=1, user_api="blas"):  # (M, few) products: thread hand-offs cost more than they gain
                fresh, sq_distances, runner_up = self._add_centers(pool, fresh, sq_distances, runner_up, n_clusters)
        labels = np.concatenate([self.labels_, np.full(n_tuples - n_old, -1, dtype=np.int64)])
        self.relabelled_ = self._relabel(labels, rows, pool, fresh)
        self._bounds = None  # (distance, runner-up distance) of every row, for _settle, when the E-step gave them
        if runner_up is not None and rows.size == n_tuples:
            nearest, second = np.empty(n_tuples, np.float32), np.empty(n_tuples, np.float32)
            nearest[rows], second[rows] = sq_distances, runner_up
            self._bounds = nearest, second

    def _relabel(self, labels: np.ndarray, rows: np.ndarray, pool: np.ndarray, fresh: np.ndarray) -> Relabelled:
        """Give ``rows`` (their features ``pool``) the labels ``fresh`` in ``labels`` (which becomes
        ``labels_``), moving their running sums and counts; returns the rows that changed."""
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
        return Relabelled(moved, before, after)

    def _settle(self, X: np.ndarray, bounds: tuple[np.ndarray, np.ndarray] | None) -> bool:
        """Up to ``SETTLE_STEPS`` Lloyd steps over all tuples, until no label can change or about
        ``SETTLE_PAIRS`` row-centre distances are spent; returns whether a label changed. Called
        while the sweep covers the buffer (every label exact); every label stays exact.

        From an E-step's distances and runner-up distances (``bounds``, the rebuild's own when
        still valid, else one more E-step), each row keeps an upper bound on the distance to its
        centre and a lower bound on the distance to any other (Hamerly's k-means), moved by the
        centres' shifts; only rows whose bounds cross are re-assigned (exactly)."""
        n, k = X.shape[0], self.n_clusters_
        budget = SETTLE_PAIRS - n * k
        if not SETTLE_STEPS or k < 2 or budget < 0:
            return False
        changed = False
        if bounds is None:  # the E-step's own distances went stale (relocate moved centres): one more
            fresh, nearest, runner_up = nearest_centers(X, self.cluster_centers_, self._sq_norms, with_second=True)
            changed = self._relabel(self.labels_, np.arange(n), X, fresh).rows.size > 0  # none: the labels are exact
        else:
            nearest, runner_up = bounds
            budget += n * k
        row_sq = np.einsum("ij,ij->i", X, X)
        window = tie_window(row_sq, float(self._sq_norms.max()), X.shape[1]).astype(np.float64)
        upper = np.sqrt(nearest + window)  # >= the distance to its centre, whatever the float32 rounding
        lower = np.sqrt(np.maximum(runner_up - window, 0.0))  # <= the distance to any other centre
        for _ in range(SETTLE_STEPS):
            before = self.cluster_centers_
            self._set_centers(self._means(before, self._sums, self._counts))
            shift = np.sqrt(np.einsum("ij,ij->i", self.cluster_centers_ - before.astype(np.float64),
                                      self.cluster_centers_ - before.astype(np.float64))) * (1.0 + 1e-9)
            top = int(shift.argmax())
            others = np.delete(shift, top).max()
            upper += shift[self.labels_]
            lower -= np.where(self.labels_ == top, others, shift[top])
            rows = np.flatnonzero(upper * (1.0 + 1e-9) >= lower)
            if rows.size == 0:
                break
            budget -= rows.size * k
            pool = X[rows]
            fresh, nearest, runner_up = nearest_centers(pool, self.cluster_centers_, self._sq_norms, with_second=True)
            window = tie_window(row_sq[rows], float(self._sq_norms.max()), X.shape[1]).astype(np.float64)
            upper[rows] = np.sqrt(nearest + window)
            lower[rows] = np.sqrt(np.maximum(runner_up - window, 0.0))
            changed |= self._relabel(self.labels_, rows, pool, fresh).rows.size > 0
            if budget <= 0:
                break
        return changed

    def _assign(self, pool: np.ndarray, rebuild: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Nearest centre, squared distance and runner-up squared distance (None when group-pruned)
        of each (M, d) pool row; group-pruned when k is large.

        ``rebuild``: this is the rebuild's first E-step (counted for the fallback's skipped rebuilds)."""
        skip = getattr(self, "_plain_rebuilds", 0)
        if self.n_clusters_ < center_groups.MIN_CENTERS or skip > 0:
            if rebuild:
                self._groups, self._plain_rebuilds = None, max(0, skip - 1)
            return nearest_centers(pool, self.cluster_centers_, self._sq_norms, with_second=True)
        self._groups = center_groups.CenterGroups(self.cluster_centers_, self._sq_norms, getattr(self, "_groups", None),
                                                  np.random.default_rng(self.random_state))  # its own draws: the fit's stay as they were
        labels, distances = center_groups.nearest_in_parallel(self._groups, pool)
        if self._groups.compared_fraction > center_groups.FALLBACK_FRACTION:  # data without group structure:
            self._plain_rebuilds = center_groups.PLAIN_REBUILDS_AFTER_FALLBACK  # try the groups again later
        return labels, distances, None

    def _add_centers(self, pool: np.ndarray, labels: np.ndarray, sq_distances: np.ndarray, runner_up: np.ndarray | None,
                     n_clusters: int) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Grow to ``n_clusters`` centres drawn from the (M, d) pool; returns the pool's labels among all of
        them, their squared distances and lower bounds on the runner-up's (None when not given).

        ``labels`` are the pool's nearest old centres (settled exactly), so each row's nearest of
        all centres is the nearer of that one and its nearest new one, ties (within float32
        rounding, then exact) going to the old, lower id: the labels any E-step would give."""
        k, extra = self.n_clusters_, n_clusters - self.n_clusters_
        pool_sq = np.einsum("ij,ij->i", pool, pool)
        added = pool[self._draw(pool, sq_distances, extra, float(self._sq_norms.max()), self._rng, pool_sq)].astype(np.float32)
        self._set_centers(self._pad(np.concatenate([self.cluster_centers_, added]), n_clusters))
        self._sums = np.concatenate([self._sums, np.zeros((extra, pool.shape[1]))])
        self._counts = np.concatenate([self._counts, np.zeros(extra, dtype=np.int64)])
        if added.shape[0]:  # a pool row nearer to a new centre moves there
            to_new, new_distances = nearest_centers(pool, added, self._sq_norms[k:k + added.shape[0]], with_distances=True)
            window = 2.0 * tie_window(pool_sq, float(self._sq_norms.max()), pool.shape[1])  # two distances, each 2 B
            closer = new_distances < sq_distances - window
            near = np.flatnonzero(np.abs(new_distances - sq_distances) <= window)
            if near.size:
                closer[near] = (exact_sq_distances(pool[near], added[to_new[near]])
                                < exact_sq_distances(pool[near], self.cluster_centers_[labels[near]]))
            labels = np.where(closer, k + to_new, labels)
            if runner_up is not None:  # any other centre: an old one (>= the old runner-up or nearest) or a new one
                runner_up = np.minimum(runner_up, new_distances)
            sq_distances = np.where(closer, new_distances, sq_distances)
        if runner_up is not None:  # the padding copies a centre: its rows' runner-up is as near as their centre
            twins = center_groups.distinct_centers(self.cluster_centers_, with_twins=True)[1]
            runner_up = np.where(twins[labels], np.minimum(runner_up, sq_distances), runner_up)
        return labels, sq_distances, runner_up

    def _relocate(self, X: np.ndarray) -> bool:
        """``relocate`` on this clustering (labels exact for every tuple); returns whether a centre moved."""
        if not RELOCATIONS or self.n_clusters_ < 2 or self.n_clusters_ > RELOCATE_MAX_CENTERS:
            return False
        centers = relocate(X, self.cluster_centers_, self.labels_, self._sums, self._counts, RELOCATIONS,
                           self._relocate_rng)
        if centers is self.cluster_centers_:
            return False
        self.n_relocated_ += int(np.count_nonzero(np.any(centers != self.cluster_centers_, axis=1)))
        self._set_centers(centers)
        return True

    def _sweep_rows(self, n_old: int) -> np.ndarray:
        count = min(self.refresh_rows, n_old)
        rows = (self._sweep_cursor + np.arange(count)) % max(n_old, 1)
        self._sweep_cursor = int((self._sweep_cursor + count) % max(n_old, 1))
        return rows.astype(np.int64)
