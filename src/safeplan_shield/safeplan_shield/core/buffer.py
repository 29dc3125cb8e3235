"""The safety buffer D of recovery tuples (b_t, a_t, r_t) (paper, "Safety buffer").

Unlike an on-policy rollout buffer, D is never flushed by a policy update. Storage
is preallocated and doubles when full (amortised O(1) appends); ``view()`` returns
the filled prefix without copying.
"""
from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from .actions import ActionSpace


class RecoveryTuples(NamedTuple):
    """Views of the stored tuples. N = number stored."""

    features: np.ndarray  # (N, feature_dim) float32: b_t
    actions: np.ndarray  # (N, action_dim) float64: a_t as executed
    rewards: np.ndarray  # (N,) float64: r_t


def is_dangerous(cost: float, threshold: float) -> bool:
    """Algorithm 1, line 8: the state is in danger when c_t >= c_hat."""
    return cost >= threshold


def is_recovery(cost: float, next_cost: float, threshold: float) -> bool:
    """Algorithm 1, line 12: a recovery step has c_t >= c_hat and c_{t+1} < c_hat."""
    return cost >= threshold and next_cost < threshold


def finite_scalar(value, field: str) -> float:
    """Return ``value`` as a float, or raise ValueError naming the field and the shape."""
    if type(value) is float and math.isfinite(value):  # the per-step case, without a NumPy round trip
        return value
    array = np.asarray(value, dtype=np.float64)
    if array.shape not in ((), (1,)):
        raise ValueError(f"{field} must be a scalar, got shape {array.shape}")
    scalar = float(array.reshape(()))
    if not np.isfinite(scalar):
        raise ValueError(f"{field} must be finite, got {scalar} (shape ())")
    return scalar


def finite_feature(value, feature_dim: int, bounds: tuple[float, float] | None = None) -> np.ndarray:
    """Return b_t as a float32 array of shape (feature_dim,), or raise ValueError.

    With ``bounds`` (low, high), every entry must lie in [low, high] (to float32 rounding):
    one far-out tuple would otherwise take over the k-means fit (issue 12's fleet poisoning).
    """
    array = np.asarray(value, dtype=np.float32)
    if array.shape != (feature_dim,):
        raise ValueError(f"feature must have shape ({feature_dim},), got {array.shape}")
    smallest, largest = float(array.min()), float(array.max())  # NaN propagates into both: two reductions check all
    if not (math.isfinite(smallest) and math.isfinite(largest)):
        raise ValueError(f"feature must be finite, got NaN or Inf in shape ({feature_dim},)")
    if bounds is not None:
        low, high = _widened(tuple(bounds))
        if smallest < low or largest > high:
            raise ValueError(f"feature must lie in [{bounds[0]:g}, {bounds[1]:g}], got values in "
                             f"[{smallest:.6g}, {largest:.6g}]")
    return array


@lru_cache(maxsize=64)
def _widened(bounds: tuple[float, float]) -> tuple[float, float]:
    """(low - slack, high + slack) as features_in_bounds computes them in float32, as Python floats."""
    low, high, slack = _bounds_with_slack(bounds)
    return float(low - slack), float(high + slack)


def _bounds_with_slack(bounds: tuple[float, float]) -> tuple[np.float32, np.float32, np.float32]:
    low, high = np.float32(bounds[0]), np.float32(bounds[1])
    return low, high, np.float32(1e-6) * max(np.float32(1.0), high - low)


def features_in_bounds(features: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """(n, d) features -> (n,) bool: every entry within [low, high], allowing float32 rounding."""
    low, high, slack = _bounds_with_slack(bounds)
    return np.all((features >= low - slack) & (features <= high + slack), axis=1)


class GrowingRows:
    """Preallocated rows that double when full (amortised O(1) appends): the one owner of
    growth for D's columns and the shield's per-tuple index arrays. ``view()`` is the filled
    prefix, (len, *row_shape), without a copy. With ``row_shape=None`` the row shape and dtype
    follow whatever is written from row 0; otherwise rows are cast to ``dtype`` and must fit."""

    def __init__(self, row_shape: tuple | None = (), dtype=np.float64, capacity: int = 1024):
        self._adopts = row_shape is None
        self._store = np.empty((max(1, int(capacity)),) + tuple(row_shape or ()), dtype=dtype)
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def view(self) -> np.ndarray:
        return self._store[: self._size]

    def keep_and_append(self, keep: int, rows: np.ndarray) -> np.ndarray:
        """Keep the first ``keep`` rows, write ``rows`` (M, *row_shape) after them; the filled view."""
        if not 0 <= keep <= self._size:
            raise ValueError(f"keep must be in [0, {self._size}], got {keep}")
        if not self._adopts:
            rows = np.asarray(rows, dtype=self._store.dtype)
        if rows.shape[1:] != self._store.shape[1:] or rows.dtype != self._store.dtype:
            if keep or not self._adopts:
                raise ValueError(f"rows of shape {rows.shape[1:]} {rows.dtype} cannot follow stored "
                                 f"{self._store.shape[1:]} {self._store.dtype}")
            self._store = np.empty((max(1, self._store.shape[0]),) + rows.shape[1:], dtype=rows.dtype)
        end = keep + rows.shape[0]
        if end > self._store.shape[0]:
            capacity = self._store.shape[0]
            while capacity < end:
                capacity *= 2
            grown = np.empty((capacity,) + self._store.shape[1:], dtype=self._store.dtype)
            grown[:keep] = self._store[:keep]
            self._store = grown
        self._store[keep:end] = rows
        self._size = end
        return self._store[:end]

    def append(self, rows: np.ndarray) -> np.ndarray:
        return self.keep_and_append(self._size, rows)


class SafetyBuffer:
    """Append-only store of recovery tuples: three ``GrowingRows`` columns of equal length."""

    def __init__(self, feature_dim: int, action_space: ActionSpace, initial_capacity: int = 1024):
        if feature_dim < 1:
            raise ValueError(f"feature_dim must be >= 1, got {feature_dim}")
        self.feature_dim = int(feature_dim)
        self.action_space = action_space
        self._features = GrowingRows((self.feature_dim,), np.float32, initial_capacity)
        self._actions = GrowingRows((action_space.dim,), np.float64, initial_capacity)
        self._rewards = GrowingRows((), np.float64, initial_capacity)

    def __len__(self) -> int:
        return len(self._rewards)

    def add(self, feature, action, reward) -> None:
        """Store one tuple (Algorithm 1, line 13). Validates everything before writing."""
        feature = finite_feature(feature, self.feature_dim)
        action = self.action_space.validate(action)
        reward = finite_scalar(reward, "reward")
        self._append(feature[None, :], action[None, :], np.array([reward]))

    def extend(self, features: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        """Store M pre-validated tuples at once: (M, feature_dim), (M, action_dim), (M,)."""
        self._append(
            np.asarray(features, dtype=np.float32).reshape(-1, self.feature_dim),
            np.asarray(actions, dtype=np.float64).reshape(-1, self.action_space.dim),
            np.asarray(rewards, dtype=np.float64).reshape(-1),
        )

    def _append(self, features: np.ndarray, actions: np.ndarray, rewards: np.ndarray) -> None:
        count = features.shape[0]
        if not (actions.shape[0] == rewards.shape[0] == count):
            raise ValueError(f"extend needs equal row counts, got {count}, {actions.shape[0]}, {rewards.shape[0]}")
        self._features.append(features)
        self._actions.append(actions)
        self._rewards.append(rewards)

    def view(self) -> RecoveryTuples:
        """The stored tuples, as views (no copy). Do not write into them."""
        return RecoveryTuples(self._features.view(), self._actions.view(), self._rewards.view())
