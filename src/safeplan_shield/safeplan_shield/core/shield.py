"""The safety shield: Algorithm 1 lines 8-13 and 17, and Algorithm 2 (queryRecoveryAction).

Typical loop, one call of each per environment step. One shield can serve K environment
copies ("streams", numbered 0..K-1; stream 0 when there is one), all sharing D::

    decision = shield.decide(action, feature, cost, stream=k)        # lines 8-10
    next_obs, reward, ... = env.step(decision.action)
    shield.record(feature, decision.action, reward, cost, next_cost, stream=k)  # lines 12-13
    if episode_over: shield.end_episode(k)                             # line 17
    # (with failure_memory > 0: shield.end_episode(k, failed=True) when it ended in a failure)

``decide_batch(actions, features, costs, streams)`` decides the K copies of one step at once
and returns exactly what K ``decide`` calls in that order return (issue 21).

``release_after``, ``rank_horizon``, ``release_prob``, ``plan_horizon`` and ``failure_memory``
go beyond the paper; their defaults (0, 1, 0, 1 and 0) are the paper's Algorithms 1 and 2 exactly.

Failure memory (beyond the paper; ``failure_memory`` N > 0; failures.py has the details)
------------------------------------------------------------------------------------------
With N = 0 (the default) nothing below exists. With N > 0, ``record`` keeps each stream's
last N dangerous (b_t, executed a_t) rows of its current danger visit, and
``record_failure(stream)`` (or ``end_episode(stream, failed=True)``) moves them into the
failure memory F (at most ``failure_capacity`` rows, oldest out first). In Algorithm 2, a
proposal in A that an F entry of the same cluster of D holds (same action by the matching
rule) is not kept: the max-reward tuple of A whose action no F entry of the cluster holds is
executed (REPLACED; ``failure_vetoes`` counts these), or, when A has none, the proposal is
kept after all. With ``failure_veto`` "all" (default "kept") the replacement is vetoed too: when
an F entry of the cluster holds A's best action, A's best action that none holds is executed
instead (``replacement_vetoes``), or A's best when every action failed here. F is consulted by
the one-step rule only (not by plans), is labelled by D's
clusters at every rebuild, and is saved and loaded with D.

Multi-step recovery plans (beyond the paper, its stated future work; ``plan_horizon`` H > 1)
------------------------------------------------------------------------------------------
With H = 1 (the default) nothing below exists: no plan is stored, consulted or counted.
With H > 1, besides the one-step tuples:

* storage (``record``): each stream remembers the (b, a, r) rows of its current danger
  visit (steps with c_t >= c_hat), the last H of them. When the visit ends in a recovery
  (c_t >= c_hat, c_{t+1} < c_hat) the plan is stored in the PlanBuffer (plans.py): the
  last min(H, L) executed actions of the visit of L steps, the feature b at the plan's
  first step, and the return: the sum of those steps' rewards. Plans get their own k-means
  over their start features (same rule, rebuilt together with D's clusters at
  ``end_episode``); plans.py says why they are kept apart from D;
* acting (``decide``, dangerous steps): with no plan running on the stream, b_t's plan
  cluster is looked up. A proposal that starts one of its plans (its first action matches
  by the single-action rule: equality, grid bucket or distance) is kept (``proposed_kept``,
  plan_id -1; the proposal is not followed as a plan). Otherwise the cluster's best plan
  (largest return, lowest plan id on ties) starts: its first action is executed
  (``plan_step``, plan_id, plan_step 0). While it runs, dangerous step i executes its
  action i (``plan_step``, plan_step i);
* abandoning: a running plan stops when danger ends (``danger_ended``: c_{t+1} < c_hat at
  ``record``, or a non-dangerous ``decide``), when it runs out (``ran_out``: step i = its
  length), when b_t leaves its neighbourhood (``left_cluster``: b_t's nearest plan-cluster
  centre is not the plan's current cluster), when the stream's episode ends
  (``episode_ended``) or the buffer is reloaded (``buffer_loaded``). ``plan_abandoned``
  counts each cause. A step that abandons a plan for ``ran_out`` or ``left_cluster`` is
  decided by the one-step rule (Algorithm 2); the next dangerous step may start a plan.

A ``plan_step`` decision reports the plan cluster in ``cluster`` and its plan count in
``candidates``; it is an intervention when the executed action differs from the proposal.
"""
from __future__ import annotations

import hashlib
import math
import warnings
from collections import deque
from dataclasses import asdict, dataclass
from enum import Enum
from pathlib import Path
from typing import ClassVar, NamedTuple

import numpy as np

from .actions import ActionSpace, DiscreteActions
from .batching import INTEGER_TYPES, batch_actions, batch_costs, nearest_clusters, stream_ids_good
from .buffer import GrowingRows, SafetyBuffer, _widened, finite_feature, finite_scalar, is_dangerous, is_recovery
from .persistence import read_buffer_file, save_shield
from .cluster_index import ClusterIndex, ClusterIndexer, Relabelled
from .clustering import CLUSTER_RULES, RecoveryClusters
from .plans import PlanBuffer, PlanIndex
from .failures import FailureIndex, FailureMemory


@dataclass
class ShieldConfig:
    """Shield hyper-parameters; the shield node mirrors these as ROS parameters."""

    danger_threshold: float = 0.5  # c_hat: a state is dangerous when c_t >= c_hat (paper: 0.5)
    cluster_rule: str = "sqrt"  # Table II: sqrt, pow_1_10, cbrt, pow_8_10 or brute_force
    action_bins: int = 10  # grid buckets per dimension for continuous actions
    refit_rows: int = 256  # up to this many tuples, every rebuild is a full k-means fit (clustering.py)
    refresh_rows: int = 16384  # above it, older tuples re-assigned per rebuild (round-robin)
    max_iter: int = 100  # Lloyd iterations of a full k-means fit
    seed: int = 0  # k-means initialisation
    action_match: str = "grid"  # continuous a_t in A: "grid" (equal buckets, paper) or "distance"
    match_tolerance: float = 0.1  # "distance": a_t in A when within this normalised distance of a candidate, (0, 1]
    release_after: int = 0  # beyond the paper (0 = off): after M replacements in a row, execute the next proposal
    rank_horizon: int = 1  # 1 = paper (rank by r_t); H > 1: score a recovery r_t + ... + r_{t+H-1}
    release_prob: float = 0.0  # beyond the paper (0 = off): a REPLACED decision executes the proposal with this probability
    plan_horizon: int = 1  # beyond the paper (1 = off, the paper): H > 1 stores and follows recovery plans of up to H actions
    failure_memory: int = 0  # beyond the paper (0 = off): N > 0 remembers the last N dangerous (b, a) of each failure; such a kept proposal is replaced
    failure_capacity: int = 1024  # failure_memory > 0: the failure memory F holds at most this many rows (oldest out first)
    failure_veto: str = "kept"  # failure_memory > 0: "kept" vetoes kept proposals held in F; "all" also the replacement
    feature_low: float = -1000.0  # b_t entries outside [feature_low, feature_high] are refused; tasks declare theirs
    feature_high: float = 1000.0  # (navigation [-1, 1]); the defaults only guard unscaled library use

    SIGNED_FIELDS: ClassVar[tuple] = ("feature_low", "feature_high")  # the only fields that may be negative

    def validate(self) -> "ShieldConfig":
        """Raise ValueError with a one-line reason for the first bad value."""
        if not (np.isfinite(self.danger_threshold) and 0.0 < self.danger_threshold <= 1.0):
            raise ValueError(f"danger_threshold must be in (0, 1], got {self.danger_threshold}")
        if self.cluster_rule not in CLUSTER_RULES:
            raise ValueError(f"cluster_rule must be one of {', '.join(CLUSTER_RULES)}; got {self.cluster_rule!r}")
        for name in ("action_bins", "refit_rows", "refresh_rows", "max_iter"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.failure_veto not in FAILURE_VETOES:
            raise ValueError(f"failure_veto must be one of {', '.join(FAILURE_VETOES)}; got {self.failure_veto!r}")
        if self.action_match not in ACTION_MATCHES:
            raise ValueError(f"action_match must be one of {', '.join(ACTION_MATCHES)}; got {self.action_match!r}")
        if not (_is_number(self.match_tolerance) and np.isfinite(self.match_tolerance) and 0.0 < self.match_tolerance <= 1.0):
            raise ValueError(f"match_tolerance must be a finite number in (0, 1], got {self.match_tolerance!r}")
        if not (_is_number(self.release_prob) and np.isfinite(self.release_prob) and 0.0 <= self.release_prob < 1.0):
            raise ValueError(f"release_prob must be a finite number in [0, 1), got {self.release_prob!r}")
        if not (_is_number(self.feature_low) and _is_number(self.feature_high) and np.isfinite(self.feature_low)
                and np.isfinite(self.feature_high) and self.feature_low < self.feature_high):
            raise ValueError(f"feature_low < feature_high must both be finite numbers, got {self.feature_low!r}, {self.feature_high!r}")
        for name, minimum in (("release_after", 0), ("rank_horizon", 1), ("plan_horizon", 1), ("failure_memory", 0),
                              ("failure_capacity", 1)):
            value = getattr(self, name)
            if not _is_integer(value) or value < minimum:
                raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")
        return self

    @property
    def feature_bounds(self) -> tuple[float, float]:
        return float(self.feature_low), float(self.feature_high)


ACTION_MATCHES = ("grid", "distance")
FAILURE_VETOES = ("kept", "all")

# Closed bounds (low, high; None = unbounded) of the numeric fields, as validate() checks them.
# The shield node's parameter ranges are built from these. A ROS range is closed, so the open
# ends stay validate()'s: danger_threshold and match_tolerance refuse 0, release_prob refuses 1.
CONFIG_LIMITS = {"danger_threshold": (0.0, 1.0), "match_tolerance": (0.0, 1.0), "release_prob": (0.0, 1.0),
                 "action_bins": (1, None), "refit_rows": (1, None), "refresh_rows": (1, None), "max_iter": (1, None),
                 "release_after": (0, None), "rank_horizon": (1, None), "plan_horizon": (1, None),
                 "failure_memory": (0, None), "failure_capacity": (1, None)}


def release_draw(seed: int, feature: np.ndarray, proposed: np.ndarray) -> float:
    """A uniform number in [0, 1) determined by (seed, the (d,) feature, the (action_dim,) proposal)."""
    digest = hashlib.blake2b(np.ascontiguousarray(feature).tobytes() + np.ascontiguousarray(proposed).tobytes(),
                             digest_size=8, key=int(seed).to_bytes(8, "little", signed=True)).digest()
    return int.from_bytes(digest, "little") / 2.0**64


def _is_integer(value) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))


def _is_number(value) -> bool:
    return _is_integer(value) or isinstance(value, (float, np.floating))


class Reason(str, Enum):
    """Why the executed action was chosen."""

    NOT_IN_DANGER = "not_in_danger"  # c_t < c_hat: the shield is inactive
    PROPOSED_KEPT = "proposed_kept"  # a_t is in its cluster's candidate set A
    REPLACED = "replaced"  # a_t not in A: the max-reward action of A is executed
    NO_CANDIDATE = "no_candidate"  # the buffer or the cluster is empty: a_t is executed
    RELEASED = "released"  # beyond the paper: release_after replacements in a row, so a_t is executed
    PLAN_STEP = "plan_step"  # beyond the paper (plan_horizon > 1): step plan_step of stored plan plan_id is executed


class ShieldDecision(NamedTuple):
    """One filtered step. ``cluster`` is -1 and ``candidates`` 0 when no cluster was consulted.

    The plan fields (plan_horizon > 1) default to "no plan", and a decision whose plan fields
    are all at their defaults compares equal to the plain 4-tuple (action, reason, cluster,
    candidates), as decisions did before plans existed.
    """

    action: int | np.ndarray  # int for discrete spaces, (action_dim,) float64 otherwise
    reason: Reason
    cluster: int
    candidates: int
    plan_id: int = -1  # PLAN_STEP: the stored plan executed; -1 otherwise
    plan_step: int = -1  # PLAN_STEP: which of its actions (0 = the first); -1 otherwise
    overrides: bool = False  # PLAN_STEP: the executed action differs from the proposal

    @property
    def intervened(self) -> bool:
        return self.reason is Reason.REPLACED or (self.reason is Reason.PLAN_STEP and self.overrides)

    def __eq__(self, other):
        if isinstance(other, tuple) and not isinstance(other, ShieldDecision) and len(other) == 4:
            return self[4:] == _NO_PLAN and tuple.__eq__(self[:4], other)
        return tuple.__eq__(self, other)

    def __ne__(self, other):
        equal = self.__eq__(other)
        return equal if equal is NotImplemented else not equal

    __hash__ = tuple.__hash__


_NO_PLAN = (-1, -1, False)
PLAN_ABANDON_CAUSES = ("danger_ended", "ran_out", "left_cluster", "episode_ended", "buffer_loaded")


class _Stream:
    """One stream's state: its run of replacements, recoveries awaiting their H rewards,
    (plan_horizon > 1) the current danger visit's last rows and its running plan, and
    (failure_memory N > 0) the current danger visit's last N (b, a) rows."""

    __slots__ = ("replaced", "pending", "visit", "plan", "plan_next", "danger_rows")

    def __init__(self, plan_horizon: int = 1, failure_memory: int = 0):
        self.replaced = 0  # REPLACED decisions in a row in this danger visit
        self.pending: deque[list] = deque()  # [feature (d,), action, score, rewards still to add]
        self.visit: deque[tuple] = deque(maxlen=plan_horizon)  # (feature (d,), action (action_dim,), reward)
        self.plan = -1  # the running plan's id, -1 when none
        self.plan_next = 0  # the running plan's next step
        self.danger_rows: deque[tuple] = deque(maxlen=max(1, failure_memory))  # (feature (d,), action (action_dim,))


def _stream_id(stream) -> int:
    if type(stream) is int and stream >= 0:  # the per-step case, checked first
        return stream
    if isinstance(stream, np.integer) and stream >= 0:
        return int(stream)
    raise ValueError(f"stream must be an integer >= 0, got {stream!r}")


class SafetyShield:
    """Owns the safety buffer D and its clusters, and filters proposed actions.

    ``last_stored`` lists the (feature (d,), action (action_dim,), score) tuples that entered
    D during the last ``record``, ``end_stream`` or ``end_episode`` call (for fleet sharing).
    """

    def __init__(self, feature_dim: int, action_space: ActionSpace, config: ShieldConfig | None = None):
        self.config = (config or ShieldConfig()).validate()
        self.feature_dim = int(feature_dim)
        self.action_space = action_space
        self._discrete = isinstance(action_space, DiscreteActions)
        self.buffer = SafetyBuffer(self.feature_dim, action_space)
        self._planning = self.config.plan_horizon > 1
        self.counts = {reason.value: 0 for reason in Reason if self._planning or reason is not Reason.PLAN_STEP}
        self.last_stored: list[tuple[np.ndarray, np.ndarray, float]] = []
        self._streams: dict[int, _Stream] = {}
        self._bounds_key = self._widened_bounds = None  # (feature_low, feature_high) -> finite_feature's widened bounds
        self._bucket_rows, self._key_rows = GrowingRows(None), GrowingRows(None)  # per tuple of D: action bucket, key
        self._reset_clusters()
        # plan_horizon > 1 (beyond the paper): plans, their clusters, and why running plans stopped
        self.plans = PlanBuffer(self.feature_dim, action_space, self.config.plan_horizon)
        self.plan_abandoned = {cause: 0 for cause in PLAN_ABANDON_CAUSES}
        self.last_stored_plans: list[int] = []  # ids of the plans stored by the last record or end_stream call
        self._reset_plan_index()
        # failure_memory > 0 (beyond the paper): F, its labels by D's clusters, and the vetoes it caused
        self._remembering = self.config.failure_memory > 0
        self.failures = FailureMemory(self.feature_dim, action_space, self.config.failure_capacity)
        self.failure_vetoes = 0  # kept proposals replaced because F holds them
        self.failure_unvetoed = 0  # F held them, but every action of A is in F: kept
        self.replacement_vetoes = 0  # failure_veto "all": replacements redirected because F holds A's best action

    # -- Algorithm 1 ---------------------------------------------------------------
    def decide(self, action, feature, cost, stream: int = 0) -> ShieldDecision:
        """Lines 8-10: if c_t >= c_hat, a_t = queryRecoveryAction(a_t, b_t, D), for one stream.

        With ``release_after`` = M > 0, a stream's proposal that follows M REPLACED decisions
        in a row (within one danger visit, no recovery in between) is executed as proposed,
        reason RELEASED, and the run starts again from 0. Any other decision ends the run.
        """
        stream = _stream_id(stream)
        if self._discrete and type(action) in INTEGER_TYPES and 0 <= action < self.action_space.n:
            proposed, index = None, int(action)  # valid as it is: validate's array is built only if needed
        else:
            proposed = self.action_space.validate(action)
            index = int(proposed[0]) if self._discrete else None
        feature = self._feature(feature)
        if type(cost) is not float or not math.isfinite(cost):  # (a finite Python float is finite_scalar's own fast case)
            cost = float(cost) if type(cost) is np.float64 and math.isfinite(cost) else finite_scalar(cost, "cost")
        config = self.config
        if self._lookup is not None and not (config.release_after or config.release_prob):
            return self._decide_discrete(index, feature, cost)
        if proposed is None:
            proposed = np.array([float(index)])  # what validate returns
        if self._planning:
            decision = self._decide_with_plans(proposed, feature, cost, self._stream(stream))
        elif not is_dangerous(cost, config.danger_threshold):
            decision = ShieldDecision(self._natural(proposed), Reason.NOT_IN_DANGER, -1, 0)
        else:
            decision = self.query_recovery_action(proposed, feature)
        if config.release_after or config.release_prob:
            decision = self._release(decision, proposed, feature, self._stream(stream))
        self.counts[decision.reason.value] += 1
        return decision

    def _decide_discrete(self, action: int, feature: np.ndarray, cost: float) -> ShieldDecision:
        """decide() of a discrete k-means shield without plans or release (the paper's case), as
        query_recovery_action decides, from the per-cluster tables built with the index."""
        if not is_dangerous(cost, self.config.danger_threshold):
            self.counts["not_in_danger"] += 1
            return tuple.__new__(ShieldDecision, (action, Reason.NOT_IN_DANGER, -1, 0) + _NO_PLAN)
        cluster = self._clusters.nearest(feature)
        candidates, best = self._lookup
        if candidates[cluster] == 0:  # (nearest never returns an empty cluster; kept as query_recovery_action has it)
            self.counts["no_candidate"] += 1
            return tuple.__new__(ShieldDecision, (action, Reason.NO_CANDIDATE, cluster, 0) + _NO_PLAN)
        if self._presence[cluster, action]:
            self.counts["proposed_kept"] += 1
            return tuple.__new__(ShieldDecision, (action, Reason.PROPOSED_KEPT, cluster, candidates[cluster]) + _NO_PLAN)
        self.counts["replaced"] += 1
        return tuple.__new__(ShieldDecision, (best[cluster], Reason.REPLACED, cluster, candidates[cluster]) + _NO_PLAN)

    def decide_batch(self, proposals, features, costs, streams=None) -> list[ShieldDecision]:
        """decide() for K entries at once, e.g. the copies of one vectorised step that are in danger.

        Returns exactly what ``[decide(proposals[i], features[i], costs[i], streams[i]) for i in
        range(K)]`` returns, and leaves the shield as those calls do, in that order (counts, each
        stream's run of replacements, running plans and ``plan_abandoned``; a stream may appear
        more than once). ``proposals``: K actions ((K,) or (K, 1) for discrete spaces, (K,
        action_dim) otherwise, or any sequence of K actions); ``features`` (K, d); ``costs``
        (K,); ``streams`` K stream ids (default 0..K-1).

        One difference from K calls: every entry is validated before any is decided, and a
        batch with a bad entry raises ValueError ("entry i: " and decide's message for the
        first bad entry) and changes nothing, where the calls would have decided the entries
        before it.

        What is batched: the validation and, with a k-means rule and no plans, the cluster
        lookup of the dangerous entries: one (M, d) x (d, k) float32 product instead of M
        matrix-vector products. Its sums run in another order than a single lookup's, so any
        row whose two nearest centres lie within the product's rounding bound of each other is
        looked up again alone (``RecoveryClusters.nearest``): every cluster is the one
        decide() finds.
        """
        rows, block, values, ids = self._batch_inputs(proposals, features, costs, streams)
        threshold = self.config.danger_threshold
        dangerous = [i for i, cost in enumerate(values) if is_dangerous(cost, threshold)]
        release = self.config.release_after or self.config.release_prob
        tallies = None
        if self._planning or self._clusters is None or not self._n_indexed or not dangerous:
            decisions = [None] * len(ids)  # plans, brute force, an empty index or no danger: entry by entry
        elif self._lookup is not None:
            decisions, tallies = self._discrete_batch(rows, block, dangerous)
        else:
            decisions = [None] * len(ids)
            offsets = self._index.offsets
            for i, cluster in zip(dangerous, nearest_clusters(self._clusters, block[dangerous])):
                decisions[i] = self._recovery_in(rows[i], cluster, int(offsets[cluster]), int(offsets[cluster + 1]))
        if tallies is not None and not release:  # every entry decided: the counts in one go
            for reason, count in tallies.items():
                self.counts[reason] += count
            return decisions
        for i, stream in enumerate(ids):
            decision = decisions[i]
            if decision is None:
                proposed, feature, cost = rows[i], block[i], values[i]
                if self._planning:
                    decision = self._decide_with_plans(proposed, feature, cost, self._stream(stream))
                elif not is_dangerous(cost, threshold):
                    decision = ShieldDecision(self._natural(proposed), Reason.NOT_IN_DANGER, -1, 0)
                else:
                    decision = self.query_recovery_action(proposed, feature)
            if release:
                decision = self._release(decision, rows[i], block[i], self._stream(stream))
            decisions[i] = decision
            self.counts[decision.reason.value] += 1
        return decisions

    def _discrete_batch(self, rows: np.ndarray, block: np.ndarray, dangerous: list) -> tuple[list, dict]:
        """Algorithm 2 for a discrete k-means shield, deciding each entry as ``_decide_discrete``
        does: the dangerous entries' clusters from one product, whether each proposal is among
        its cluster's candidates from one lookup; the others are NOT_IN_DANGER. Returns the
        decisions and how many there are of each reason."""
        proposals = rows[:, 0].astype(np.int64)
        everyone = len(dangerous) == len(proposals)
        clusters = nearest_clusters(self._clusters, block if everyone else block[dangerous])
        asked = proposals if everyone else proposals[dangerous]
        kept = self._presence[clusters, asked].tolist()
        asked = asked.tolist()
        candidates, best = self._lookup
        counts = [candidates[cluster] for cluster in clusters]
        new, keep, replace = tuple.__new__, Reason.PROPOSED_KEPT, Reason.REPLACED
        chosen = [new(ShieldDecision, (action if k else best[cluster], keep if k else replace, cluster, count, -1, -1, False))
                  for action, k, cluster, count in zip(asked, kept, clusters, counts)]
        n_kept = sum(kept)
        tallies = {"proposed_kept": n_kept, "replaced": len(chosen) - n_kept, "no_candidate": 0, "not_in_danger": 0}
        if 0 in counts:  # an empty cluster (nearest never returns one; kept as _decide_discrete has it)
            chosen = [decision if count else new(ShieldDecision, (action, Reason.NO_CANDIDATE, decision.cluster, 0) + _NO_PLAN)
                      for decision, action, count in zip(chosen, asked, counts)]
            tallies["no_candidate"] = counts.count(0)
            tallies["proposed_kept"] = sum(k for k, count in zip(kept, counts) if count)
            tallies["replaced"] = len(chosen) - tallies["proposed_kept"] - tallies["no_candidate"]
        if everyone:
            return chosen, tallies
        proposals = proposals.tolist()
        decisions = [new(ShieldDecision, (action, Reason.NOT_IN_DANGER, -1, 0) + _NO_PLAN) for action in proposals]
        for i, decision in zip(dangerous, chosen):
            decisions[i] = decision
        tallies["not_in_danger"] = len(proposals) - len(dangerous)
        return decisions, tallies

    def _batch_inputs(self, proposals, features, costs, streams):
        """Validate a batch as decide() validates each entry: (actions (K, action_dim) float64,
        features (K, d) float32, costs as K floats, stream ids as K ints). The checks run on
        whole arrays; an entry they refuse (or inputs of another form) goes through decide()'s
        own validators, so the accepted values and the messages are decide()'s."""
        dim, bounds = self.feature_dim, self.config.feature_bounds
        try:
            block = np.asarray(features, dtype=np.float32)
        except (TypeError, ValueError):
            block = None
        count = block.shape[0] if block is not None and block.ndim >= 1 else len(features)
        if streams is None:
            ids = list(range(count))
        else:
            ids = streams.tolist() if isinstance(streams, np.ndarray) and streams.dtype.kind in "iu" else list(streams)
        if len(ids) != count or len(proposals) != count or len(costs) != count:
            raise ValueError(f"a batch needs as many proposals, costs and streams as features ({count}), got "
                             f"{len(proposals)}, {len(costs)} and {len(ids)}")
        rows, rows_good = batch_actions(self.action_space, proposals, count)
        values, costs_good = batch_costs(costs, count)
        features_good = block is not None and block.shape == (count, dim) and count > 0 and dim > 0
        if features_good:
            low, high = _widened(bounds)
            flat = block.reshape(-1)
            features_good = bool(low <= flat[flat.argmin()] and flat[flat.argmax()] <= high)  # (NaN: found, and fails)
        if rows_good and costs_good and features_good and stream_ids_good(ids):
            return rows, block, values, ids
        actions, checked, cost_values = [], [], []
        for i in range(count):  # decide()'s validators, entry by entry, for the first bad entry's message
            try:
                stream = _stream_id(i if streams is None else streams[i])
                action = self.action_space.validate(proposals[i])
                feature = finite_feature(features[i], dim, bounds)
                cost = finite_scalar(costs[i], "cost")
            except ValueError as error:
                raise ValueError(f"entry {i}: {error}") from None
            ids[i] = stream
            actions.append(action)
            checked.append(feature)
            cost_values.append(cost)
        block = np.stack(checked) if count else np.empty((0, dim), dtype=np.float32)
        rows = np.stack(actions) if count else np.empty((0, self.action_space.dim))
        return rows, block, cost_values, ids

    def _feature(self, value) -> np.ndarray:
        """``finite_feature(value, d, bounds)``: the common case (a finite (d,) row in bounds) checked
        on its smallest and largest entry, found by argmin/argmax (a quarter of the cost of a
        min/max reduction; both return the first NaN, which fails the comparisons); anything
        else goes to finite_feature, which accepts or refuses it with its message."""
        array = np.asarray(value, dtype=np.float32)
        config = self.config
        if array.shape == (self.feature_dim,) and self.feature_dim:
            bounds = (config.feature_low, config.feature_high)
            if bounds != self._bounds_key:
                self._bounds_key, self._widened_bounds = bounds, _widened((float(bounds[0]), float(bounds[1])))
            low, high = self._widened_bounds
            if low <= array[array.argmin()] and array[array.argmax()] <= high:  # (a NaN is found by both and fails)
                return array
        return finite_feature(value, self.feature_dim, config.feature_bounds)

    def _decide_with_plans(self, proposed: np.ndarray, feature: np.ndarray, cost: float, state: _Stream) -> ShieldDecision:
        """decide() with plan_horizon > 1 (module docstring: "Multi-step recovery plans")."""
        if not is_dangerous(cost, self.config.danger_threshold):
            self._abandon(state, "danger_ended")
            return ShieldDecision(self._natural(proposed), Reason.NOT_IN_DANGER, -1, 0)
        index = self._plan_index
        if state.plan >= 0:
            plan, step = state.plan, state.plan_next
            cluster = index.nearest(feature)
            if step >= int(self._plan_lengths[plan]):
                self._abandon(state, "ran_out")
            elif cluster != int(index.labels[plan]):
                self._abandon(state, "left_cluster")
            else:
                state.plan_next += 1
                return self._plan_decision(proposed, plan, step, cluster)
            return self.query_recovery_action(proposed, feature)  # the abandoning step: Algorithm 2
        if index.n_indexed == 0:
            return self.query_recovery_action(proposed, feature)
        cluster = index.nearest(feature)
        members = index.members(cluster)
        if members.size == 0:  # (nearest never returns an empty k-means cluster; kept for safety)
            return self.query_recovery_action(proposed, feature)
        if self._starts_a_plan(proposed, members):
            return ShieldDecision(self._natural(proposed), Reason.PROPOSED_KEPT, cluster, int(members.size))
        plan = int(index.best[cluster])
        state.plan, state.plan_next = plan, 1
        return self._plan_decision(proposed, plan, 0, cluster)

    def _plan_decision(self, proposed: np.ndarray, plan: int, step: int, cluster: int) -> ShieldDecision:
        action = self._plan_actions[plan, step]
        members = self._plan_index.offsets[cluster + 1] - self._plan_index.offsets[cluster]
        return ShieldDecision(self._natural(action), Reason.PLAN_STEP, cluster, int(members), plan, step,
                              not np.array_equal(action, proposed))

    def _starts_a_plan(self, proposed: np.ndarray, members: np.ndarray) -> bool:
        """The proposal matches the first action of one of ``members`` (plan ids), by the single-action rule."""
        firsts = self._plan_actions[members, 0]
        if self._discrete:
            return bool((firsts[:, 0] == proposed[0]).any())
        if self.config.action_match == "distance":
            return bool((self.action_space.distances(firsts, proposed) <= self.config.match_tolerance).any())
        buckets = self._plan_index.first_buckets[members]
        return bool((buckets == self.action_space.buckets(proposed[None, :])).all(axis=1).any())

    def _abandon(self, state: _Stream, cause: str) -> None:
        if state.plan >= 0:
            self.plan_abandoned[cause] += 1
            state.plan, state.plan_next = -1, 0

    def _release(self, decision: ShieldDecision, proposed: np.ndarray, feature: np.ndarray, state: _Stream) -> ShieldDecision:
        """The (M+1)-th REPLACED decision in a row becomes RELEASED, and so does any REPLACED decision
        whose draw falls under ``release_prob``; any other decision ends the run.

        The draw is a hash of (seed, b_t, a_t), not a stateful RNG, so a resumed run decides
        exactly as an uninterrupted one.
        """
        if decision.reason is not Reason.REPLACED:
            state.replaced = 0
        elif ((self.config.release_after and state.replaced >= self.config.release_after)
              or (self.config.release_prob and release_draw(self.config.seed, feature, proposed) < self.config.release_prob)):
            state.replaced = 0
            decision = decision._replace(action=self._natural(proposed), reason=Reason.RELEASED)
        else:
            state.replaced += 1
        return decision

    def record(self, feature, action, reward, cost, next_cost, stream: int = 0) -> bool:
        """Lines 12-13: (b_t, a_t, r_t) is a recovery when c_t >= c_hat and c_{t+1} < c_hat. Returns whether it is.

        Call it on every step of the stream. With ``rank_horizon`` H = 1 a recovery enters D
        at once, scored r_t. With H > 1 it waits for the stream's next H-1 recorded rewards
        (or ``end_stream``) and enters D scored r_t + ... + r_{t+H-1}. c_{t+1} < c_hat ends
        the stream's danger visit (its run of replacements). The costs are always validated;
        the reward when the step is a recovery or a recovery awaits it; the feature and
        the action only for a recovery. Nothing changes when one is bad.
        """
        stream = _stream_id(stream)
        cost = finite_scalar(cost, "cost")
        next_cost = finite_scalar(next_cost, "next_cost")
        recovery = is_recovery(cost, next_cost, self.config.danger_threshold)
        in_danger = is_dangerous(cost, self.config.danger_threshold)
        dangerous, remember = self._planning and in_danger, self._remembering and in_danger
        state = self._stream(stream) if self._planning or self._remembering else self._streams.get(stream)
        pending = state.pending if state is not None else ()
        if recovery or dangerous or remember:
            feature = finite_feature(feature, self.feature_dim, self.config.feature_bounds).copy()
            action = self.action_space.clip(self.action_space.validate(action)).copy()  # D holds what ran: in the box
        if recovery or pending or dangerous:
            reward = finite_scalar(reward, "reward")
        if self._planning:
            self._record_visit(state, dangerous, recovery, feature, action, reward)
        if remember:
            state.danger_rows.append((feature, action))
        elif self._remembering:
            state.danger_rows.clear()  # a safe step: the next failure is not this visit's
        done = []
        for entry in pending:
            entry[2] += reward
            entry[3] -= 1
        while pending and pending[0][3] == 0:
            done.append(tuple(pending.popleft()[:3]))
        if recovery and self.config.rank_horizon == 1:
            done.append((feature, action, reward))
        elif recovery:
            self._stream(stream).pending.append([feature, action, reward, self.config.rank_horizon - 1])
        if state is not None and next_cost < self.config.danger_threshold:
            state.replaced = 0  # the stream is out of danger
            if self._planning:
                self._abandon(state, "danger_ended")
        self._store(done)
        return recovery

    def _record_visit(self, state: _Stream, dangerous: bool, recovery: bool, feature, action, reward) -> None:
        """plan_horizon > 1: keep the danger visit's last H rows; a recovery stores them as a plan."""
        self.last_stored_plans = []
        if not dangerous:
            state.visit.clear()
            return
        state.visit.append((feature, action, reward))
        if recovery:
            rows = list(state.visit)
            state.visit.clear()
            plan_return = float(sum(row[2] for row in rows))  # left to right, as the steps came
            self.last_stored_plans = [self.plans.add(rows[0][0], np.stack([row[1] for row in rows]), plan_return)]

    def add_plan(self, feature, actions, plan_return) -> int:
        """Store a plan found elsewhere (another shield, plan_horizon > 1); returns its plan id.

        ``feature`` (d,) is b at the plan's first step and must lie in the feature bounds,
        ``actions`` (L, action_dim) (or (L,) with action_dim 1) with 1 <= L <= plan_horizon, each
        row valid for the action space, and ``plan_return`` finite. ValueError when any is
        not, or when plan_horizon is 1 (plans are off); nothing changes then. Like a tuple
        added to D between rebuilds, the plan is followed after the next ``end_episode``.
        It is not listed in ``last_stored_plans`` (those are this shield's own)."""
        if not self._planning:
            raise ValueError("plans are off (plan_horizon is 1)")
        feature = finite_feature(feature, self.feature_dim, self.config.feature_bounds)
        rows = np.asarray(actions, dtype=np.float64)
        rows = rows.reshape(-1, self.action_space.dim) if rows.ndim == 1 and self.action_space.dim == 1 else rows
        if rows.ndim != 2 or rows.shape[1] != self.action_space.dim:
            raise ValueError(f"actions must have shape (L, {self.action_space.dim}), got {rows.shape}")
        if not 1 <= rows.shape[0] <= self.config.plan_horizon:
            raise ValueError(f"a plan needs 1..{self.config.plan_horizon} actions, got {rows.shape[0]}")
        rows = np.stack([self.action_space.validate(row, f"actions[{i}]").reshape(-1) for i, row in enumerate(rows)])
        if not all(self.action_space.contains(row) for row in rows):
            raise ValueError(f"plan actions must lie in {self.action_space.describe()}")
        plan_return = finite_scalar(plan_return, "plan_return")
        return self.plans.add(feature, rows, plan_return)

    def end_stream(self, stream: int) -> None:
        """The stream's episode ended: its awaiting recoveries enter D with the rewards so far,
        and its run of replacements resets. No rebuild (see ``end_episode``)."""
        state = self._streams.pop(_stream_id(stream), None)
        self.last_stored_plans = []
        if state is not None:
            self._abandon(state, "episode_ended")
        self._store([tuple(entry[:3]) for entry in state.pending] if state else [])

    def record_failure(self, stream: int = 0) -> int:
        """failure_memory N > 0: the stream's episode failed; the (b_t, a_t) rows of its last N dangerous
        steps in the current danger visit (none when the step before the failure was safe) enter F.
        They take effect at the next rebuild (``end_episode``). Returns how many entered (0 when off).
        Call it after the failing step's ``record`` and before the stream's ``end_stream``."""
        stream = _stream_id(stream)
        state = self._streams.get(stream)
        if not self._remembering or state is None or not state.danger_rows:
            return 0
        rows = list(state.danger_rows)
        state.danger_rows.clear()
        self.failures.extend(np.stack([row[0] for row in rows]), np.stack([row[1] for row in rows]))
        return len(rows)

    def end_episode(self, stream: int | None = None, failed: bool = False) -> None:
        """Line 17: rebuild the clusters over everything stored so far; ``end_stream(stream)`` first when given.
        ``failed`` (failure_memory > 0; ignored otherwise): the stream's episode ended in a failure,
        ``record_failure(stream)`` first."""
        if stream is None:
            if failed:
                raise ValueError("end_episode(failed=True) needs the stream whose episode failed")
            self.last_stored = []
        else:
            if failed:
                self.record_failure(stream)
            self.end_stream(stream)
        self._rebuild()

    def _rebuild(self) -> None:
        if self._planning:
            self._rebuild_plans()
        stored = self.buffer.view()
        if len(self.buffer) == 0:
            return
        if self._clusters is None:  # brute force: every tuple is its own neighbourhood
            self._feature_sq_norms = np.einsum("ij,ij->i", stored.features, stored.features)
            # Rounding bound of float32 ||f||^2 - 2 f.x for two rows: slack * (2 max ||f||^2 + ||x||^2).
            self._slack = 2.0 * (self.feature_dim + 2) * float(np.finfo(np.float32).eps)
            self._margin = self._slack * 2.0 * float(self._feature_sq_norms.max())
            relabelled = None
        else:
            self._clusters.rebuild(stored.features)
            relabelled = self._clusters.relabelled_
        self._index_tuples(stored, relabelled)

    def _rebuild_plans(self) -> None:
        plans = self.plans.view()
        self._plan_index.rebuild(plans, self.action_space)
        self._plan_actions, self._plan_lengths = plans.actions, plans.lengths

    def _reset_plan_index(self) -> None:
        config = self.config
        self._plan_index = PlanIndex(config.cluster_rule, config.refit_rows, config.refresh_rows, config.max_iter, config.seed)
        self._plan_actions, self._plan_lengths = self.plans.view()[1:3]

    # -- Algorithm 2 ---------------------------------------------------------------
    def query_recovery_action(self, proposed: np.ndarray, feature: np.ndarray) -> ShieldDecision:
        """queryRecoveryAction(a_t, b_t, D) for a validated (action_dim,) action and (d,) feature."""
        if self._n_indexed == 0:
            return ShieldDecision(self._natural(proposed), Reason.NO_CANDIDATE, -1, 0)
        return self._recovery_in(proposed, *self._locate(feature))

    def _recovery_in(self, proposed: np.ndarray, cluster: int, start: int, stop: int) -> ShieldDecision:
        """Algorithm 2 once b_t's cluster (and its member range, ``_locate``) is known."""
        candidates = stop - start if self._clusters is not None else len(self._ties)
        if candidates == 0:
            return ShieldDecision(self._natural(proposed), Reason.NO_CANDIDATE, cluster, 0)
        if self._contains(proposed, cluster, start, stop):
            if self._failure_index.vetoes and self._vetoed(proposed, cluster):
                allowed = self._best_allowed(cluster, start, stop)
                if allowed >= 0:
                    self.failure_vetoes += 1
                    return ShieldDecision(self._natural(self._actions[allowed]), Reason.REPLACED, cluster, candidates)
                self.failure_unvetoed += 1
            return ShieldDecision(self._natural(proposed), Reason.PROPOSED_KEPT, cluster, candidates)
        best = self._best_candidate(cluster)
        if (self.config.failure_veto == "all" and self._failure_index.vetoes
                and self._vetoed(self._actions[best], cluster)):
            allowed = self._best_allowed(cluster, start, stop)  # -1: every action of A failed here, keep the best
            if allowed >= 0:
                self.replacement_vetoes += 1
                best = allowed
        return ShieldDecision(self._natural(self._actions[best]), Reason.REPLACED, cluster, candidates)

    def _locate(self, feature: np.ndarray) -> tuple[int, int, int]:
        """Cluster id of b_t and its member range in the index (brute force: the nearest rows, lowest first)."""
        if self._clusters is None:
            self._ties = self._nearest_rows(feature)
            return int(self._ties[0]), 0, 0
        cluster = self._clusters.nearest(feature)
        return cluster, int(self._index.offsets[cluster]), int(self._index.offsets[cluster + 1])

    def _nearest_rows(self, feature: np.ndarray) -> np.ndarray:
        """Brute force A: ascending indices of every stored tuple whose feature is nearest to b_t (d,).

        A float32 ||f||^2 - 2 f.x pass shortlists the rows within its rounding bound of the
        minimum (equal rows can differ there); float64 distances of the shortlist decide, and
        every exact copy of the nearest row is kept.
        """
        approx = self._feature_sq_norms - 2.0 * (self._features @ feature)
        shortlist = np.flatnonzero(approx <= approx.min() + self._margin + self._slack * float(feature.dot(feature)))
        if shortlist.size == 1:
            return shortlist
        rows = self._features[shortlist]
        diff = rows.astype(np.float64) - feature
        exact = np.einsum("ij,ij->i", diff, diff)
        nearest = exact == exact.min()
        return shortlist[nearest | (rows == rows[nearest.argmax()]).all(axis=1)]

    def _contains(self, proposed: np.ndarray, cluster: int, start: int, stop: int) -> bool:
        """a_t in A. Discrete: equality ((k, n) presence table). Continuous, action_match "grid": equal
        buckets (binary search on the bucket key, then exact); "distance": GridActions.distances <= tolerance."""
        members = self._ties if self._clusters is None else None
        if self._discrete:
            if members is None:
                return bool(self._presence[cluster, int(proposed[0])])
            return bool((self._actions[members, 0] == proposed[0]).any())
        if self.config.action_match == "distance":
            members = self._index.order[start:stop] if members is None else members
            return bool((self.action_space.distances(self._actions[members], proposed) <= self.config.match_tolerance).any())
        key = self._key_of(proposed)
        if members is not None:
            same_key = members[self._keys[members] == key]
        else:
            keys = self._index.sorted_keys[start:stop]
            same_key = self._index.order[start + keys.searchsorted(key, "left"):start + keys.searchsorted(key, "right")]
        return bool((self._buckets[same_key] == self.action_space.buckets(proposed[None, :])).all(axis=1).any())

    def _vetoed(self, proposed: np.ndarray, cluster: int) -> bool:
        """failure_memory: an F entry of b_t's cluster holds the proposal (failures.py)."""
        return self._failure_index.vetoed(proposed, cluster, self.config.action_match, self.config.match_tolerance)

    def _best_allowed(self, cluster: int, start: int, stop: int) -> int:
        """Index of the max-reward tuple of A whose action no F entry of the cluster holds (lowest
        stored index on ties), -1 when there is none. k-means: found once per cluster and rebuild."""
        index, key = self._failure_index, (cluster, self.config.action_match, self.config.match_tolerance)
        if self._clusters is not None and key in index.best:
            return index.best[key]
        members = self._ties if self._clusters is None else self._index.order[start:stop]
        allowed = members[index.allowed(cluster, self._actions[members], self._buckets[members], *key[1:])]
        best = -1
        if allowed.size:
            rewards = self._rewards[allowed]
            best = int(allowed[rewards == rewards.max()].min())
        if self._clusters is not None:
            index.best[key] = best
        return best

    def _index_failures(self) -> None:
        """Label F's entries by the cluster of D they fall in (k-means: the nearest centre, as decide
        finds b_t's; brute force: the nearest stored tuple, lowest index, as _locate names it)."""
        if not self._remembering or not len(self.failures) or not self._n_indexed:
            self._failure_index.build([], self.failures.actions)
            return
        features, actions = self.failures.view()
        if self._clusters is None:
            labels = [int(self._nearest_rows(feature)[0]) for feature in features]
        else:
            labels = nearest_clusters(self._clusters, features)
        self._failure_index.build(labels, actions)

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

    def load(self, path) -> int:
        """Replace D with the file's tuples. A bad file raises BufferFileError and changes nothing.

        Tuples with features outside the configured bounds are dropped with a warning (a file
        saved before the shield refused them); returns how many were dropped."""
        data = read_buffer_file(path, self.feature_dim, self.action_space, self.config.feature_bounds)
        if data["dropped"]:
            warnings.warn(f"{path}: dropped {data['dropped']} stored recoveries with features outside "
                          f"[{self.config.feature_low:g}, {self.config.feature_high:g}]", stacklevel=2)
        buffer = SafetyBuffer(self.feature_dim, self.action_space, initial_capacity=max(1, len(data["rewards"])))
        buffer.extend(data["features"], data["actions"], data["rewards"])
        plans = self._loaded_plans(path, data["plans"])
        failures = self._loaded_failures(path, data["failures"])
        previous = (self.buffer, self._clusters, self._n_indexed, self.failures, self._failure_index)
        self.buffer = buffer
        self.failures = failures
        self._reset_clusters()
        try:
            same_rule = data["meta"].get("cluster_rule") == self.config.cluster_rule
            if self._clusters is not None and same_rule and data["centers"].shape[0] > 0:
                self._clusters.restore(buffer.view().features, data["centers"])
                self._index_tuples(buffer.view())
            elif len(buffer) and (self._clusters is None or data["centers"].shape[0] > 0 or data["dropped"]):
                self._rebuild()  # brute force, saved under another rule, or tuples dropped: cluster afresh
            if self._planning:
                self._swap_plans(plans)
        except BaseException:
            self.buffer, self._clusters, self._n_indexed, self.failures, self._failure_index = previous
            self._lookup = None  # decide() takes the general path on whatever index is left
            raise
        return data["dropped"]

    def _loaded_plans(self, path, section: dict) -> PlanBuffer | None:
        """A PlanBuffer of the file's plans for this shield's plan_horizon H (None when H = 1: plans
        are not used). Plans longer than H are dropped with a warning; shorter ones are padded."""
        if not self._planning:
            if len(section["lengths"]):
                warnings.warn(f"{path}: ignoring {len(section['lengths'])} stored plans (plan_horizon is 1)", stacklevel=3)
            return None
        keep = section["lengths"] <= self.config.plan_horizon
        dropped = int(section["dropped"] + (~keep).sum())
        if dropped:
            warnings.warn(f"{path}: dropped {dropped} stored plans (longer than plan_horizon "
                          f"{self.config.plan_horizon} or features outside the bounds)", stacklevel=3)
        count, width = int(keep.sum()), min(section["horizon"], self.config.plan_horizon)
        actions = np.zeros((count, self.config.plan_horizon, self.action_space.dim))
        actions[:, :width] = section["actions"][keep][:, :width]
        plans = PlanBuffer(self.feature_dim, self.action_space, self.config.plan_horizon, initial_capacity=max(1, count))
        plans.extend(section["features"][keep], actions, section["lengths"][keep], section["returns"][keep])
        return plans

    def _loaded_failures(self, path, section: dict) -> FailureMemory:
        """A FailureMemory of the file's failure rows (none when failure_memory is 0: F is not used);
        beyond failure_capacity only the newest are kept. Both cases warn."""
        memory = FailureMemory(self.feature_dim, self.action_space, self.config.failure_capacity)
        count = len(section["features"])
        if section["dropped"]:
            warnings.warn(f"{path}: dropped {section['dropped']} stored failures with features outside "
                          f"[{self.config.feature_low:g}, {self.config.feature_high:g}]", stacklevel=3)
        if not self._remembering:
            if count:
                warnings.warn(f"{path}: ignoring {count} stored failures (failure_memory is 0)", stacklevel=3)
            return memory
        if count > memory.capacity:
            warnings.warn(f"{path}: kept the newest {memory.capacity} of {count} stored failures (failure_capacity)",
                          stacklevel=3)
        memory.extend(section["features"], section["actions"])
        return memory

    def _swap_plans(self, plans: PlanBuffer) -> None:
        """Adopt loaded plans (refitting their clusters); running plans stop (``buffer_loaded``).
        On an error the previous plans stay, and nothing else changed."""
        index = PlanIndex(self.config.cluster_rule, self.config.refit_rows, self.config.refresh_rows,
                          self.config.max_iter, self.config.seed)
        view = plans.view()
        index.rebuild(view, self.action_space)
        self.plans, self._plan_index = plans, index
        self._plan_actions, self._plan_lengths = view.actions, view.lengths
        for state in self._streams.values():
            self._abandon(state, "buffer_loaded")

    # -- bookkeeping -----------------------------------------------------------------
    def _stream(self, stream) -> _Stream:
        stream = _stream_id(stream)
        state = self._streams.get(stream)
        if state is None:
            state = self._streams[stream] = _Stream(self.config.plan_horizon, self.config.failure_memory)
        return state

    def _store(self, tuples: list) -> None:
        """Append (feature, action, score) tuples to D in order; they become ``last_stored``."""
        self.last_stored = tuples
        if len(tuples) == 1:  # the common case: one recovery, stored as Algorithm 1 line 13 does
            feature, action, score = tuples[0]
            self.buffer.extend(feature[None, :], action[None, :], np.array([score]))
        elif tuples:
            features, actions, scores = zip(*tuples)
            self.buffer.extend(np.stack(features), np.stack(actions), np.array(scores, dtype=np.float64))

    def _natural(self, action_row: np.ndarray):
        if self._discrete:
            return int(action_row[0])
        return np.array(action_row, dtype=np.float64)

    def _reset_clusters(self) -> None:
        rule = self.config.cluster_rule
        self._clusters = None if CLUSTER_RULES[rule] is None else RecoveryClusters(
            rule, self.config.refit_rows, self.config.refresh_rows, self.config.max_iter, self.config.seed)
        self._indexer = ClusterIndexer()
        self._n_indexed = 0
        self._failure_index = FailureIndex(self.action_space, self._discrete)  # F's labels name D's clusters: none yet
        self._lookup = None  # discrete k-means: (candidates per cluster, best action per cluster) as lists

    def _index_tuples(self, stored, relabelled: Relabelled | None = None) -> None:
        """Index D for queries; ``relabelled`` (rows changed by an incremental rebuild since the last
        call) lets the buckets, keys, cluster index and presence table be updated instead of rebuilt."""
        self._features, self._actions, self._rewards = stored
        if relabelled is not None and np.count_nonzero(relabelled.before < 0) != len(self.buffer) - self._n_indexed:
            relabelled = None  # the clusters' last rebuild is not this index's: build it whole
        n_old = self._n_indexed if relabelled is not None else 0
        new_buckets = self.action_space.buckets(stored.actions[n_old:])
        self._buckets = self._bucket_rows.keep_and_append(n_old, new_buckets)
        self._keys = self._key_rows.keep_and_append(n_old, self.action_space.keys(new_buckets))
        if self._clusters is not None:
            labels, n_clusters = self._clusters.labels_, self._clusters.n_clusters_
            self._index: ClusterIndex = self._indexer.update(labels, n_clusters, self._keys, stored.rewards, relabelled)
            if self._discrete:
                self._count_presence(labels, n_clusters, relabelled if n_old else None)
        self._n_indexed = len(self.buffer)
        self._lookup = None
        if self._remembering:
            self._index_failures()
        if self._clusters is not None and self._discrete and self._n_indexed and not self._planning and not self._remembering:
            best = self._index.best  # -1 for an empty cluster: its entry is never used (no candidates)
            self._lookup = (np.diff(self._index.offsets).tolist(), self._actions[best, 0].astype(np.int64).tolist())

    def _count_presence(self, labels: np.ndarray, n_clusters: int, relabelled: Relabelled | None) -> None:
        """(k, n) member counts per cluster and discrete action; ``_presence`` = counts > 0 (a_t in A)."""
        n_actions = self.action_space.n
        if relabelled is None:
            cells = np.bincount(labels * n_actions + self._buckets[:, 0], minlength=n_clusters * n_actions)
            self._action_counts = cells.astype(np.int64).reshape(n_clusters, n_actions)
        else:
            rows, before, after = relabelled
            grown = n_clusters - self._action_counts.shape[0]
            self._action_counts = np.concatenate([self._action_counts, np.zeros((grown, n_actions), dtype=np.int64)])
            flat, actions, moved = self._action_counts.reshape(-1), self._buckets[rows, 0], before >= 0
            flat += np.bincount(after * n_actions + actions, minlength=flat.size)
            flat -= np.bincount(before[moved] * n_actions + actions[moved], minlength=flat.size)
        self._presence = self._action_counts > 0

    @property
    def n_clusters(self) -> int:
        """Clusters in use (tuples indexed, for brute force)."""
        if self._clusters is None:
            return self._n_indexed
        return self._clusters.n_clusters_ if self._clusters.is_fitted else 0

    def summary(self) -> dict:
        """Counts for logs and tests."""
        plans = {"plans": len(self.plans), "plan_abandoned": dict(self.plan_abandoned)} if self._planning else {}
        if self._remembering:
            plans.update(failure_memory=len(self.failures), failure_vetoes=self.failure_vetoes,
                         failure_unvetoed=self.failure_unvetoed, replacement_vetoes=self.replacement_vetoes)
        return {"buffer_size": len(self.buffer), "clusters": self.n_clusters, **self.counts, **plans,
                "config": asdict(self.config)}
