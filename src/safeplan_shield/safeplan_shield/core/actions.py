"""Action spaces for the shield: validation and the membership test ``a_t in A``.

Algorithm 2 asks whether the proposed action is in the candidate set A of its
cluster. Discrete actions match by equality. Continuous actions match through a
grid bucket (paper, "Benchmark Problems"): each dimension's range [low, high] is
split into ``bins`` equal bins, and two actions match when all their bucket
indices are equal. In many dimensions equal buckets almost never occur (10 bins in
20-D: 1e20 buckets), so ``ShieldConfig.action_match = "distance"`` matches instead when
the normalised distance (``GridActions.distances``) is at most a tolerance.

Each space maps an action to a ``bucket`` (int64 vector) and a 64-bit ``key`` of
that bucket. Keys let the cluster index look membership up with a binary search;
equal buckets always give equal keys, and an exact bucket comparison guards
against the (rare) case of equal keys for different buckets.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

_HASH_MULTIPLIER = np.uint64(0x9E3779B97F4A7C15)


def _finite_float_vector(value, size: int, field: str) -> np.ndarray:
    array = np.asarray(value, dtype=np.float64)
    if array.shape != (size,):
        raise ValueError(f"{field} must have shape ({size},), got {array.shape}")
    if not np.all(np.isfinite(array)):
        raise ValueError(f"{field} must be finite, got NaN or Inf in shape ({size},)")
    return array


@dataclass(frozen=True)
class DiscreteActions:
    """``n`` actions numbered 0..n-1. Buckets are the action index itself, shape (1,)."""

    n: int

    def __post_init__(self):
        if int(self.n) < 1:
            raise ValueError(f"DiscreteActions needs n >= 1, got {self.n}")

    @property
    def dim(self) -> int:
        """Width of one stored action row."""
        return 1

    def describe(self) -> str:
        return f"Discrete({self.n})"

    def validate(self, action, field: str = "action") -> np.ndarray:
        """Return the action as a float64 array of shape (1,), or raise ValueError."""
        if type(action) is int and 0 <= action < self.n:  # the per-step case, without a NumPy round trip
            return np.array([float(action)])
        array = np.asarray(action)
        if array.shape not in ((), (1,)):
            raise ValueError(f"{field} must be a scalar in {self.describe()}, got shape {array.shape}")
        value = array.reshape(()).item()
        if isinstance(value, (bool, np.bool_)) or not float(value).is_integer():
            raise ValueError(f"{field} must be an integer in {self.describe()}, got {value!r}")
        if not 0 <= value < self.n:
            raise ValueError(f"{field} must be in {self.describe()} (0..{self.n - 1}), got {value!r}")
        return np.array([float(value)])

    def contains(self, action) -> bool:
        """Whether ``validate`` accepts the action (every valid index is inside the space)."""
        try:
            self.validate(action)
        except ValueError:
            return False
        return True

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """Valid discrete actions are already inside the space: returned as they are."""
        return actions

    def buckets(self, actions: np.ndarray) -> np.ndarray:
        """(M, 1) stored actions -> (M, 1) int64 buckets."""
        return np.asarray(actions, dtype=np.float64).reshape(-1, 1).astype(np.int64)

    def keys(self, buckets: np.ndarray) -> np.ndarray:
        """(M, 1) buckets -> (M,) uint64 keys (exact: the action index)."""
        return buckets[:, 0].astype(np.uint64)

    def to_dict(self) -> dict:
        return {"kind": "discrete", "n": int(self.n)}


@dataclass(frozen=True)
class GridActions:
    """Continuous actions in the box [low, high], bucketed by a ``bins``-per-dimension grid.

    Bucket of dimension i: ``floor((a_i - low_i) / (high_i - low_i) * bins)``, clipped to
    [0, bins-1]. A value on an interior bin edge belongs to the upper bin; ``high_i``
    itself belongs to the last bin; values outside the box fall in the edge bins
    (the environment clips them to the box before applying them).
    """

    low: tuple
    high: tuple
    bins: int = 10

    def __post_init__(self):
        low = np.asarray(self.low, dtype=np.float64).ravel()
        high = np.asarray(self.high, dtype=np.float64).ravel()
        if low.shape != high.shape or low.size == 0:
            raise ValueError(f"GridActions low and high must be non-empty and equal length, got {low.shape} and {high.shape}")
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(high > low)):
            raise ValueError("GridActions needs finite bounds with high > low in every dimension")
        if int(self.bins) < 1:
            raise ValueError(f"GridActions needs bins >= 1, got {self.bins}")
        object.__setattr__(self, "low", tuple(low.tolist()))
        object.__setattr__(self, "high", tuple(high.tolist()))
        object.__setattr__(self, "_low", low)
        object.__setattr__(self, "_high", high)
        object.__setattr__(self, "_span", high - low)
        object.__setattr__(self, "_scale", self.bins / (high - low))

    @property
    def dim(self) -> int:
        return len(self.low)

    def describe(self) -> str:
        return f"Box(low={list(self.low)}, high={list(self.high)}, shape=({self.dim},)) with {self.bins} bins"

    def validate(self, action, field: str = "action") -> np.ndarray:
        """Return the action as a float64 array of shape (dim,), or raise ValueError."""
        try:
            return _finite_float_vector(action, self.dim, field)
        except ValueError as error:
            raise ValueError(f"{error}; expected {self.describe()}") from None

    def contains(self, action) -> bool:
        """Whether the action is a finite (dim,) vector inside the box, low <= a <= high."""
        array = np.asarray(action, dtype=np.float64)
        return array.shape == (self.dim,) and bool(np.all(array >= self._low) & np.all(array <= self._high))

    def clip(self, actions: np.ndarray) -> np.ndarray:
        """(..., dim) finite actions clipped into the box (what the environment executes)."""
        return np.minimum(np.maximum(actions, self._low), self._high)

    def buckets(self, actions: np.ndarray) -> np.ndarray:
        """(M, dim) actions -> (M, dim) int64 bucket indices in [0, bins-1]."""
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, self.dim)
        raw = np.floor((actions - self._low) * self._scale)
        return np.clip(raw, 0, self.bins - 1).astype(np.int64)

    def distances(self, actions: np.ndarray, action: np.ndarray) -> np.ndarray:
        """(M, dim) actions c and one (dim,) action a -> (M,) normalised distances, in [0, 1] inside the box:

        ``sqrt(mean_i(((a_i - c_i) / (high_i - low_i))**2))``, the RMS of per-dimension
        differences in units of each dimension's range.
        """
        scaled = (np.asarray(actions, dtype=np.float64).reshape(-1, self.dim) - action) / self._span
        return np.sqrt(np.mean(scaled * scaled, axis=1))

    def keys(self, buckets: np.ndarray) -> np.ndarray:
        """(M, dim) buckets -> (M,) uint64 keys (a multiplicative hash of the bucket row)."""
        keys = np.zeros(buckets.shape[0], dtype=np.uint64)
        with np.errstate(over="ignore"):
            for column in buckets.T.astype(np.uint64):
                keys = (keys ^ column) * _HASH_MULTIPLIER + np.uint64(1)
        return keys

    def to_dict(self) -> dict:
        return {"kind": "grid", "low": list(self.low), "high": list(self.high), "bins": int(self.bins)}


ActionSpace = DiscreteActions | GridActions


def action_space_from_dict(spec: dict) -> ActionSpace:
    """Inverse of ``to_dict`` (used by the buffer file format)."""
    if spec.get("kind") == "discrete":
        return DiscreteActions(int(spec["n"]))
    if spec.get("kind") == "grid":
        return GridActions(tuple(spec["low"]), tuple(spec["high"]), int(spec["bins"]))
    raise ValueError(f"unknown action space kind {spec.get('kind')!r}; expected 'discrete' or 'grid'")
