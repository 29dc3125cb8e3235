"""The safety shield: Algorithm 1 lines 8-13 and 17, and Algorithm 2 (queryRecoveryAction).

Typical loop, one call of each per environment step::

    decision = shield.decide(action, feature, cost)        # lines 8-10
    next_obs, reward, ... = env.step(decision.action)
    shield.record(feature, decision.action, reward, cost, next_cost)  # lines 12-13
    if episode_over: shield.end_episode()                   # line 17
"""
from __future__ import annotations

from dataclasses import asdict, dataclass
from enum import Enum
from pathlib import Path
from typing import NamedTuple

import numpy as np

from .actions import ActionSpace, DiscreteActions
from .buffer import SafetyBuffer, finite_feature, finite_scalar, is_dangerous, is_recovery
from .persistence import read_buffer_file, save_shield
from .clustering import CLUSTER_RULES, ClusterIndex, RecoveryClusters, build_cluster_index


@dataclass
class ShieldConfig:
    """Shield hyper-parameters; the shield node mirrors these as ROS parameters."""

    danger_threshold: float = 0.5  # c_hat: a state is dangerous when c_t >= c_hat (paper: 0.5)
    cluster_rule: str = "sqrt"  # Table II: sqrt, pow_1_10, cbrt, pow_8_10 or brute_force
    action_bins: int = 10  # grid buckets per dimension for continuous actions
    refit_rows: int = 256  # up to this many tuples, every rebuild is a full warm-started k-means
    refresh_rows: int = 16384  # above it, older tuples re-assigned per rebuild (round-robin)
    max_iter: int = 100  # Lloyd iterations of a full k-means fit
    seed: int = 0  # k-means initialisation

    def validate(self) -> "ShieldConfig":
        """Raise ValueError with a one-line reason for the first bad value."""
        if not (np.isfinite(self.danger_threshold) and 0.0 < self.danger_threshold <= 1.0):
            raise ValueError(f"danger_threshold must be in (0, 1], got {self.danger_threshold}")
        if self.cluster_rule not in CLUSTER_RULES:
            raise ValueError(f"cluster_rule must be one of {', '.join(CLUSTER_RULES)}; got {self.cluster_rule!r}")
        for name in ("action_bins", "refit_rows", "refresh_rows", "max_iter"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        return self


class Reason(str, Enum):
    """Why the executed action was chosen."""

    NOT_IN_DANGER = "not_in_danger"  # c_t < c_hat: the shield is inactive
    PROPOSED_KEPT = "proposed_kept"  # a_t is in its cluster's candidate set A
    REPLACED = "replaced"  # a_t not in A: the max-reward action of A is executed
    NO_CANDIDATE = "no_candidate"  # the buffer or the cluster is empty: a_t is executed


class ShieldDecision(NamedTuple):
    """One filtered step. ``cluster`` is -1 and ``candidates`` 0 when no cluster was consulted."""

    action: int | np.ndarray  # int for discrete spaces, (action_dim,) float64 otherwise
    reason: Reason
    cluster: int
    candidates: int

    @property
    def intervened(self) -> bool:
        return self.reason is Reason.REPLACED


class SafetyShield:
    """Owns the safety buffer D and its clusters, and filters proposed actions."""

    def __init__(self, feature_dim: int, action_space: ActionSpace, config: ShieldConfig | None = None):
        self.config = (config or ShieldConfig()).validate()
        self.feature_dim = int(feature_dim)
        self.action_space = action_space
        self._discrete = isinstance(action_space, DiscreteActions)
        self.buffer = SafetyBuffer(self.feature_dim, action_space)
        self.counts = {reason.value: 0 for reason in Reason}
        self._reset_clusters()

    # -- Algorithm 1 ---------------------------------------------------------------
    def decide(self, action, feature, cost) -> ShieldDecision:
        """Lines 8-10: if c_t >= c_hat, a_t = queryRecoveryAction(a_t, b_t, D)."""
        proposed = self.action_space.validate(action)
        feature = finite_feature(feature, self.feature_dim)
        cost = finite_scalar(cost, "cost")
        if not is_dangerous(cost, self.config.danger_threshold):
            decision = ShieldDecision(self._natural(proposed), Reason.NOT_IN_DANGER, -1, 0)
        else:
            decision = self.query_recovery_action(proposed, feature)
        self.counts[decision.reason.value] += 1
        return decision

    def record(self, feature, action, reward, cost, next_cost) -> bool:
        """Lines 12-13: store (b_t, a_t, r_t) when c_t >= c_hat and c_{t+1} < c_hat. Returns whether stored.

        The costs are always validated; the feature, action and reward only when the step is
        a recovery (this runs on every step, and only recoveries are stored).
        """
        cost = finite_scalar(cost, "cost")
        next_cost = finite_scalar(next_cost, "next_cost")
        if not is_recovery(cost, next_cost, self.config.danger_threshold):
            return False
        feature = finite_feature(feature, self.feature_dim)
        action = self.action_space.validate(action)
        reward = finite_scalar(reward, "reward")
        self.buffer.extend(feature[None, :], action[None, :], np.array([reward]))
        return True

    def end_episode(self) -> None:
        """Line 17: rebuild the clusters over everything stored so far."""
        stored = self.buffer.view()
        if len(self.buffer) == 0:
            return
        if self._clusters is None:  # brute force: every tuple is its own neighbourhood
            self._feature_sq_norms = np.einsum("ij,ij->i", stored.features, stored.features)
        else:
            self._clusters.rebuild(stored.features)
        self._index_tuples(stored)

    # -- Algorithm 2 ---------------------------------------------------------------
    def query_recovery_action(self, proposed: np.ndarray, feature: np.ndarray) -> ShieldDecision:
        """queryRecoveryAction(a_t, b_t, D) for a validated (action_dim,) action and (d,) feature."""
        if self._n_indexed == 0:
            return ShieldDecision(self._natural(proposed), Reason.NO_CANDIDATE, -1, 0)
        cluster, start, stop = self._locate(feature)
        candidates = stop - start if self._clusters is not None else len(self._ties)
        if candidates == 0:
            return ShieldDecision(self._natural(proposed), Reason.NO_CANDIDATE, cluster, 0)
        if self._contains(proposed, cluster, start, stop):
            return ShieldDecision(self._natural(proposed), Reason.PROPOSED_KEPT, cluster, candidates)
        best = self._best_candidate(cluster)
        return ShieldDecision(self._natural(self._actions[best]), Reason.REPLACED, cluster, candidates)

    def _locate(self, feature: np.ndarray) -> tuple[int, int, int]:
        """Cluster id of b_t and its member range in the index (brute force: the nearest ties)."""
        if self._clusters is None:
            distances = self._feature_sq_norms - 2.0 * (self._features @ feature)
            self._ties = np.flatnonzero(distances == distances.min())
            return int(self._ties[0]), 0, 0
        cluster = self._clusters.nearest(feature)
        return cluster, int(self._index.offsets[cluster]), int(self._index.offsets[cluster + 1])

    def _contains(self, proposed: np.ndarray, cluster: int, start: int, stop: int) -> bool:
        """a_t in A. Discrete: a (k, n) presence table. Grid: binary search on the bucket key, then exact."""
        if self._clusters is None:
            if self._discrete:
                return bool((self._actions[self._ties, 0] == proposed[0]).any())
            same_key = self._ties[self._keys[self._ties] == self._key_of(proposed)]
        elif self._discrete:
            return bool(self._presence[cluster, int(proposed[0])])
        else:
            keys = self._index.sorted_keys[start:stop]
            key = self._key_of(proposed)
            same_key = self._index.order[start + keys.searchsorted(key, "left"):start + keys.searchsorted(key, "right")]
        return bool((self._buckets[same_key] == self.action_space.buckets(proposed[None, :])).all(axis=1).any())

    def _key_of(self, proposed: np.ndarray):
        return self.action_space.keys(self.action_space.buckets(proposed[None, :]))[0]

    def _best_candidate(self, cluster: int) -> int:
        """Index of the max-reward tuple of A (lowest stored index on ties)."""
        if self._clusters is None:
            rewards = self._rewards[self._ties]
            return int(self._ties[np.flatnonzero(rewards == rewards.max())[0]])
        return int(self._index.best[cluster])

    # -- persistence ---------------------------------------------------------------
    def save(self, path) -> Path:
        """Write D (and the centres) atomically to ``path``; see persistence.py for the format."""
        return save_shield(self, path)

    def load(self, path) -> None:
        """Replace D with the file's tuples. A bad file raises BufferFileError and changes nothing."""
        data = read_buffer_file(path, self.feature_dim, self.action_space)
        buffer = SafetyBuffer(self.feature_dim, self.action_space, initial_capacity=max(1, len(data["rewards"])))
        buffer.extend(data["features"], data["actions"], data["rewards"])
        previous = (self.buffer, self._clusters, self._n_indexed)
        self.buffer = buffer
        self._reset_clusters()
        try:
            same_rule = data["meta"].get("cluster_rule") == self.config.cluster_rule
            if self._clusters is not None and same_rule and data["centers"].shape[0] > 0:
                self._clusters.restore(buffer.view().features, data["centers"])
                self._index_tuples(buffer.view())
            elif len(buffer) and (self._clusters is None or data["centers"].shape[0] > 0):
                self.end_episode()  # brute force, or saved under another rule: cluster afresh
        except BaseException:
            self.buffer, self._clusters, self._n_indexed = previous
            raise

    # -- bookkeeping -----------------------------------------------------------------
    def _natural(self, action_row: np.ndarray):
        if self._discrete:
            return int(action_row[0])
        return np.array(action_row, dtype=np.float64)

    def _reset_clusters(self) -> None:
        rule = self.config.cluster_rule
        self._clusters = None if CLUSTER_RULES[rule] is None else RecoveryClusters(
            rule, self.config.refit_rows, self.config.refresh_rows, self.config.max_iter, self.config.seed)
        self._n_indexed = 0

    def _index_tuples(self, stored) -> None:
        self._features, self._actions, self._rewards = stored
        self._buckets = self.action_space.buckets(stored.actions)
        self._keys = self.action_space.keys(self._buckets)
        if self._clusters is not None:
            labels, n_clusters = self._clusters.labels_, self._clusters.n_clusters_
            self._index: ClusterIndex = build_cluster_index(labels, n_clusters, self._keys, stored.rewards)
            if self._discrete:
                self._presence = np.zeros((n_clusters, self.action_space.n), dtype=bool)
                self._presence[labels, self._buckets[:, 0]] = True
        self._n_indexed = len(self.buffer)

    @property
    def n_clusters(self) -> int:
        """Clusters in use (tuples indexed, for brute force)."""
        if self._clusters is None:
            return self._n_indexed
        return self._clusters.n_clusters_ if self._clusters.is_fitted else 0

    def summary(self) -> dict:
        """Counts for logs and tests."""
        return {"buffer_size": len(self.buffer), "clusters": self.n_clusters, **self.counts,
                "config": asdict(self.config)}
