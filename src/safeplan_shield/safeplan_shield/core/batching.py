"""Helpers of ``SafetyShield.decide_batch`` (issue 21): checking K copies' inputs in one pass,
and finding their nearest clusters with one float32 product that gives exactly the
per-row ``RecoveryClusters.nearest`` answer."""
from __future__ import annotations

import math
from functools import cache

import numpy as np
from threadpoolctl import ThreadpoolController

from .actions import ActionSpace, DiscreteActions
from .clustering import RecoveryClusters


_ROUNDING = float(np.finfo(np.float32).eps) / 2.0  # u: float32 unit roundoff
_SUBNORMAL = float(np.finfo(np.float32).smallest_subnormal)
_ARANGE: dict[int, np.ndarray] = {}  # np.arange(M), read-only, per batch size M <= 1024 seen
INTEGER_TYPES = (int, np.int64, np.int32)  # exact types (bool is not int here) that DiscreteActions.validate takes as is


def batch_actions(space: ActionSpace, proposals, count: int) -> tuple[np.ndarray | None, bool]:
    """(count, action_dim) float64 rows, and whether they are, row for row, what ``space.validate``
    returns for the entries (False: some entry must go through ``validate``, which may refuse it)."""
    discrete = isinstance(space, DiscreteActions)
    if discrete and not isinstance(proposals, np.ndarray):
        if not all(type(action) in INTEGER_TYPES for action in proposals):
            return None, False  # (a list's bools would become integers in an array; validate refuses them)
        values = list(proposals)
        good = not values or (min(values) >= 0 and max(values) < space.n)
        return np.array(values, dtype=np.float64).reshape(count, 1), good
    try:
        array = np.asarray(proposals)
    except (TypeError, ValueError):
        return None, False
    if discrete:
        kind = array.dtype.kind
        if array.shape not in ((count,), (count, 1)) or kind not in "iuf":
            return None, False  # (bool, complex, object, ...: one by one)
        rows = array.reshape(count, 1).astype(np.float64)
        if kind != "f":
            values = array.reshape(count).tolist()
            return rows, not values or (min(values) >= 0 and max(values) < space.n)
        values = rows[:, 0].tolist()
        return rows, all(v.is_integer() and 0 <= v < space.n for v in values)  # validate's rule (NaN and inf fail)
    if array.dtype == object or array.shape != (count, space.dim):
        return None, False
    try:
        rows = array.astype(np.float64)
    except (TypeError, ValueError):
        return None, False
    return rows, bool(np.isfinite(rows).all())


def batch_costs(costs, count: int) -> tuple[list | None, bool]:
    """The costs as ``count`` Python floats, and whether ``finite_scalar`` takes each as it is."""
    try:
        array = np.asarray(costs, dtype=np.float64)
    except (TypeError, ValueError):
        return None, False
    if array.shape != (count,):
        return None, False
    values = array.tolist()
    return values, math.isfinite(sum(values))  # (a sum past the float range only sends them one by one)


def stream_ids_good(ids: list) -> bool:
    """Whether every id is what ``_stream_id`` accepts as it is: a Python int >= 0."""
    return all(type(stream) is int for stream in ids) and (not ids or min(ids) >= 0)


@cache
def _blas_libraries() -> tuple:
    """threadpoolctl's controllers of the BLAS libraries loaded (found once)."""
    return tuple(ThreadpoolController().select(user_api="blas").lib_controllers)


def single_thread_product(block: np.ndarray, scaled: np.ndarray) -> np.ndarray:
    """``block @ scaled.T`` (M, k) with BLAS on one thread. A product this small gains nothing
    from a second thread, and on a loaded machine waiting for one is what its tail is made
    of: (16, 64) x (64, 1000) on two OpenBLAS threads took 43 us p50 but 16 ms p99 with
    another process running, on one thread 57 us and 98 us (docs/benchmarks.md, issue 21)."""
    libraries = _blas_libraries()
    threads = [library.get_num_threads() for library in libraries]
    try:
        for library, count in zip(libraries, threads):
            if count != 1:
                library.set_num_threads(1)
        return block @ scaled.T
    finally:
        for library, count in zip(libraries, threads):
            if count != 1:
                library.set_num_threads(count)


def nearest_clusters(clusters: RecoveryClusters, block: np.ndarray) -> list[int]:
    """``[clusters.nearest(row) for row in block]`` for (M, d) float32 rows, with one product.

    ``nearest`` computes v_j = fl(fl(s_j . x) + q_j) with the cached s_j = -2 c_j and q_j =
    ||c_j||^2; the (M, d) x (d, k) product sums s_j . x in another order. Whatever the order,
    |v_j - (s_j . x + q_j)| <= E = gamma (2 max sqrt(q) ||x|| + max q), gamma = (d + 2) u /
    (1 - (d + 2) u) (float32 u = 2^-24; |s_j . x| <= ||s_j|| ||x||). So where a row's smallest
    and second smallest batched v differ by more than 4 E, the single product's argmin is the
    same unique centre. Rows within 6 E (a margin over 4 E for the rounding of this test
    itself), and a batch of one, are looked up by ``nearest`` itself.
    """
    scaled = getattr(clusters, "_live_scaled", None)
    if block.shape[0] < 2 or scaled is None or scaled.shape[0] < 2:
        return [clusters.nearest(row) for row in block]
    sq_norms, ids = clusters._live_sq_norms, clusters._live_ids
    size = block.shape[1] + 2
    gamma = size * _ROUNDING / (1.0 - size * _ROUNDING)
    largest = float(sq_norms.max()) * (1.0 + 2.0 * gamma)  # max q, and so max ||c||^2 despite q's own rounding
    distances = single_thread_product(block, scaled)
    distances += sq_norms
    rows = _ARANGE.get(block.shape[0])
    if rows is None:
        rows = np.arange(block.shape[0])
        rows.flags.writeable = False
        if block.shape[0] <= 1024:
            _ARANGE[block.shape[0]] = rows
    best = distances.argmin(axis=1)
    first = distances[rows, best]
    distances[rows, best] = np.inf
    gap = distances.min(axis=1) - first  # float32: rounded by at most u of itself
    # ||x|| <= sqrt(x.x (1 + 2 gamma)): x.x summed in float32 is within gamma of itself.
    slope = 6.0 * gamma * 2.0 * math.sqrt(largest * (1.0 + 2.0 * gamma))
    sure = gap > slope * np.sqrt(np.einsum("ij,ij->i", block, block)) + 6.0 * (gamma * largest + size * _SUBNORMAL)
    found = ids[best].tolist()
    if not sure.all():
        for row in np.flatnonzero(~sure).tolist():
            found[row] = clusters.nearest(block[row])
    return found
