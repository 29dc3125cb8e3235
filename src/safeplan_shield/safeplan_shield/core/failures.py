"""The failure memory F (beyond the paper; ``ShieldConfig.failure_memory`` N > 0, 0 = off).

D remembers what got a copy out of danger; F remembers what did not. When a stream's episode
ends in a failure, the executed (b_t, a_t) rows of the last N dangerous steps of the danger
visit that ended in it (the failing step and up to N - 1 steps before it, all with
c_t >= c_hat, none after a safe step) enter F. F keeps at most ``failure_capacity`` rows;
the oldest leave first.

At decide time (Algorithm 2, in danger) a proposal that would be kept because it is in A is
vetoed when an F entry lies in the same neighbourhood of D as b_t and holds the same action
by the action space's matching rule (discrete: equality; continuous: the grid bucket, or
``match_tolerance`` with action_match "distance"). The neighbourhood is D's own: an F entry
belongs to the cluster of D that its b falls in (k-means: its nearest centre, found exactly
as decide finds b_t's; brute force: its nearest stored tuple, lowest index). The labels are
computed once per rebuild of D's clusters (line 17), so a step pays one dictionary lookup
and, for a cluster that holds F entries, one comparison of the proposal with those entries;
nothing is searched per step. F entries recorded since the last rebuild take effect at the
next one, as new tuples of D do.

A vetoed proposal is replaced (REPLACED) by the max-reward tuple of A whose action matches
no F entry of the cluster (lowest stored index on ties). When every action of A matches one
(A offers nothing that has not failed here), the proposal is kept: nothing better is known.
With ``failure_veto`` "all", a replacement whose action an F entry of the cluster holds is
redirected the same way (to A's best allowed tuple; A's best when none is allowed).
"""
from __future__ import annotations

import numpy as np

from .actions import ActionSpace


class FailureMemory:
    """At most ``capacity`` (b, a) rows, in the order they failed: (F, d) float32 and (F, action_dim) float64."""

    def __init__(self, feature_dim: int, action_space: ActionSpace, capacity: int):
        self.feature_dim, self.action_space, self.capacity = int(feature_dim), action_space, int(capacity)
        self.features = np.zeros((0, self.feature_dim), np.float32)
        self.actions = np.zeros((0, action_space.dim), np.float64)

    def __len__(self) -> int:
        return self.features.shape[0]

    def extend(self, features: np.ndarray, actions: np.ndarray) -> None:
        """Append validated rows (M, d) and (M, action_dim); the oldest leave beyond the capacity."""
        features = np.concatenate([self.features, np.asarray(features, np.float32).reshape(-1, self.feature_dim)])
        actions = np.concatenate([self.actions, np.asarray(actions, np.float64).reshape(-1, self.action_space.dim)])
        self.features, self.actions = features[-self.capacity:], actions[-self.capacity:]

    def view(self) -> tuple[np.ndarray, np.ndarray]:
        return self.features, self.actions


class FailureIndex:
    """F's entries grouped by the cluster of D they fall in, for the per-step veto.

    ``vetoes`` maps a cluster id to the F actions labelled to it: a frozenset of action
    indices (discrete), or (actions (m, action_dim), buckets (m, action_dim)) (continuous).
    """

    def __init__(self, action_space: ActionSpace, discrete: bool):
        self.space, self.discrete = action_space, discrete
        self.vetoes: dict[int, object] = {}
        self.best: dict[int, int] = {}  # k-means: cluster -> its best allowed tuple (-1: none), filled on first use

    def build(self, labels: list[int], actions: np.ndarray) -> None:
        self.vetoes, self.best = {}, {}
        groups: dict[int, list[int]] = {}
        for row, label in enumerate(labels):
            groups.setdefault(int(label), []).append(row)
        for label, rows in groups.items():
            chosen = actions[rows]
            if self.discrete:
                self.vetoes[label] = frozenset(int(a) for a in chosen[:, 0])
            else:
                self.vetoes[label] = (chosen, self.space.buckets(chosen))

    def vetoed(self, proposed: np.ndarray, cluster: int, match: str, tolerance: float) -> bool:
        """An F entry of ``cluster`` holds ``proposed`` (action_dim,) by the matching rule
        (``match``: the config's action_match, read per call as the shield node may change it)."""
        entry = self.vetoes.get(cluster)
        if entry is None:
            return False
        if self.discrete:
            return int(proposed[0]) in entry
        actions, buckets = entry
        if match == "distance":
            return bool((self.space.distances(actions, proposed) <= tolerance).any())
        return bool((buckets == self.space.buckets(proposed[None, :])).all(axis=1).any())

    def allowed(self, cluster: int, actions: np.ndarray, buckets: np.ndarray, match: str, tolerance: float) -> np.ndarray:
        """(m,) bool: which of A's rows (actions (m, action_dim), their buckets) match no F entry of ``cluster``."""
        entry = self.vetoes[cluster]
        if self.discrete:
            return ~np.isin(actions[:, 0].astype(np.int64), np.fromiter(entry, np.int64, len(entry)))
        failed, failed_buckets = entry
        if match == "distance":
            hit = np.zeros(actions.shape[0], bool)
            for row in failed:
                hit |= self.space.distances(actions, row) <= tolerance
            return ~hit
        return ~(buckets[:, None, :] == failed_buckets[None, :, :]).all(axis=2).any(axis=1)
