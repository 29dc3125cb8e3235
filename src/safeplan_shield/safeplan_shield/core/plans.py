"""Multi-step recovery plans (beyond the paper: its stated future work; ``plan_horizon`` H > 1).

A plan is the tail of one danger visit that ended in a recovery: the last min(H, L)
executed actions of a visit of L dangerous steps (c_t >= c_hat), the feature b at the
plan's first step, and its return (the sum of the rewards of those steps).

Plans live in their own ``PlanBuffer``, not in the safety buffer D, and are clustered by
their own k-means over the plan *start* features:

* a plan starts up to H-1 steps before its recovery, so its start feature is a
  different point from the recovery tuple's b_t; clustering both in one k-means would
  let the plans move the one-step clusters, and the one-step method must stay exactly
  the paper's (with H = 1 nothing here exists at all);
* plans have a variable length and an (H, action_dim) action block, which does not fit
  D's (action_dim,) rows; padded, preallocated arrays plus a length column keep storage
  O(1) amortised per plan, as D's.

With ``cluster_rule`` brute_force every distinct start feature is its own plan cluster.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .actions import ActionSpace
from .clustering import CLUSTER_RULES, RecoveryClusters, build_cluster_index


class StoredPlans(NamedTuple):
    """Views of the stored plans. N plans, horizon H."""

    features: np.ndarray  # (N, feature_dim) float32: b at the plan's first step
    actions: np.ndarray  # (N, H, action_dim) float64: executed actions; rows from lengths[i] on are 0
    lengths: np.ndarray  # (N,) int64 in [1, H]
    returns: np.ndarray  # (N,) float64: sum of the plan's rewards


class PlanBuffer:
    """Append-only store of plans with preallocated, doubling arrays (like SafetyBuffer)."""

    def __init__(self, feature_dim: int, action_space: ActionSpace, horizon: int, initial_capacity: int = 64):
        if int(horizon) < 1:
            raise ValueError(f"horizon must be >= 1, got {horizon}")
        self.feature_dim, self.horizon, self.action_space = int(feature_dim), int(horizon), action_space
        capacity = max(1, int(initial_capacity))
        self._features = np.empty((capacity, self.feature_dim), dtype=np.float32)
        self._actions = np.zeros((capacity, self.horizon, action_space.dim), dtype=np.float64)
        self._lengths = np.empty(capacity, dtype=np.int64)
        self._returns = np.empty(capacity, dtype=np.float64)
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, feature: np.ndarray, actions: np.ndarray, plan_return: float) -> int:
        """Store one pre-validated plan: feature (d,), actions (L, action_dim) with 1 <= L <= H. Returns its id."""
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, self.action_space.dim)
        length = actions.shape[0]
        if not 1 <= length <= self.horizon:
            raise ValueError(f"a plan needs 1..{self.horizon} actions, got {length}")
        padded = np.zeros((1, self.horizon, self.action_space.dim))
        padded[0, :length] = actions
        self.extend(np.asarray(feature, np.float32)[None, :], padded, np.array([length]), np.array([plan_return], np.float64))
        return self._size - 1

    def extend(self, features: np.ndarray, actions: np.ndarray, lengths: np.ndarray, returns: np.ndarray) -> None:
        """Store M pre-validated plans: (M, d), (M, H, action_dim) padded, (M,), (M,)."""
        count = features.shape[0]
        end = self._size + count
        if end > self._returns.shape[0]:
            capacity = self._returns.shape[0]
            while capacity < end:
                capacity *= 2
            for name in ("_features", "_actions", "_lengths", "_returns"):
                old = getattr(self, name)
                new = np.zeros((capacity,) + old.shape[1:], dtype=old.dtype)
                new[: self._size] = old[: self._size]
                setattr(self, name, new)
        self._features[self._size:end] = features
        self._actions[self._size:end] = actions
        self._lengths[self._size:end] = lengths
        self._returns[self._size:end] = returns
        self._size = end

    def view(self) -> StoredPlans:
        """The stored plans, as views (no copy). Do not write into them."""
        n = self._size
        return StoredPlans(self._features[:n], self._actions[:n], self._lengths[:n], self._returns[:n])


class PlanIndex:
    """Plan clusters over the plan start features, rebuilt with the one-step clusters (end_episode).

    ``nearest(b)`` is the plan cluster of b; members of cluster j are
    ``order[offsets[j]:offsets[j+1]]``; ``best[j]`` is the plan of j with the largest
    return (lowest plan id on ties), -1 for an empty cluster; ``labels[i]`` is plan i's cluster.
    """

    def __init__(self, rule: str, refit_rows: int, refresh_rows: int, max_iter: int, seed: int):
        self._clusters = None if CLUSTER_RULES[rule] is None else RecoveryClusters(rule, refit_rows, refresh_rows, max_iter, seed)
        self.n_indexed = 0

    def rebuild(self, plans: StoredPlans, action_space: ActionSpace) -> None:
        n = plans.lengths.shape[0]
        if n == 0:
            self.n_indexed = 0
            return
        if self._clusters is None:  # brute force: each distinct start feature is a cluster
            self._centers, labels = np.unique(plans.features, axis=0, return_inverse=True)
            self._centers = self._centers.astype(np.float64)
            labels, n_clusters = labels.reshape(-1).astype(np.int64), self._centers.shape[0]
        else:
            self._clusters.rebuild(plans.features)
            labels, n_clusters = self._clusters.labels_, self._clusters.n_clusters_
        self.labels = labels
        self.first_buckets = action_space.buckets(plans.actions[:, 0, :])
        keys = action_space.keys(self.first_buckets)
        index = build_cluster_index(labels, n_clusters, keys, plans.returns)
        self.order, self.offsets, self.best = index.order, index.offsets, index.best
        self.n_indexed = n

    def nearest(self, feature: np.ndarray) -> int:
        if self._clusters is None:
            diff = self._centers - feature
            return int(np.einsum("ij,ij->i", diff, diff).argmin())
        return self._clusters.nearest(feature)

    def members(self, cluster: int) -> np.ndarray:
        return self.order[self.offsets[cluster]:self.offsets[cluster + 1]]
