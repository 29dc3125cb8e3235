"""Per-cluster lookup tables of the stored tuples (Algorithm 2's A and its best tuple).

``build_cluster_index`` groups N tuples by cluster from scratch. ``ClusterIndexer`` keeps
that index up to date across incremental rebuilds: the buffer is append-only and an
incremental rebuild changes the labels of few rows (``RecoveryClusters.relabelled_``), so
it removes and re-inserts only those rows' entries in the sorted index and recomputes the
best tuple only of clusters whose best left. The result is always the one
``build_cluster_index`` would give (tests/test_cluster_index.py).
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np


class ClusterIndex:
    """Per-cluster lookup tables built from the labels. k clusters, N tuples.

    Members of cluster j are ``order[offsets[j]:offsets[j+1]]``, sorted by action key,
    so ``a_t in A`` is a binary search; ``best[j]`` is the tuple with the largest reward
    in cluster j (lowest stored index on ties), or -1 when the cluster is empty.
    ``order`` and ``sorted_keys`` of a packed index are unpacked on first use: discrete
    shields answer from ``best`` and a presence table and never need them.
    """

    __slots__ = ("offsets", "best", "_order", "_sorted_keys", "_packed", "_packing", "_key_dtype")

    def __init__(self, order, offsets: np.ndarray, sorted_keys, best: np.ndarray, packed: np.ndarray | None = None,
                 packing: "_Packing | None" = None, key_dtype=None):
        self.offsets = offsets  # (k+1,) int64
        self.best = best  # (k,) int64
        self._order, self._sorted_keys = order, sorted_keys
        self._packed, self._packing, self._key_dtype = packed, packing, key_dtype

    def _unpack(self) -> None:
        self._order, self._sorted_keys = self._packing.unpack(self._packed, self._key_dtype)
        self._packed = None

    @property
    def order(self) -> np.ndarray:
        """(N,) int64 stored indices, by cluster, then key, then index."""
        if self._order is None:
            self._unpack()
        return self._order

    @property
    def sorted_keys(self) -> np.ndarray:
        """(N,) keys[order], the dtype of the keys."""
        if self._sorted_keys is None:
            self._unpack()
        return self._sorted_keys

    def __len__(self) -> int:
        return int(self.offsets[-1])

    def members(self, cluster: int) -> np.ndarray:
        """Stored indices of cluster ``cluster``'s tuples (unpacking only that slice while still packed)."""
        start, stop = self.offsets[cluster], self.offsets[cluster + 1]
        if self._order is None:
            return self._packing.unpack(self._packed[start:stop], self._key_dtype)[0]
        return self._order[start:stop]


class Relabelled(NamedTuple):
    """Rows whose label an incremental rebuild changed: ``before`` is -1 for rows new to the buffer."""

    rows: np.ndarray  # (M,) int64
    before: np.ndarray  # (M,) int64
    after: np.ndarray  # (M,) int64


class _Packing(NamedTuple):
    """Bit widths of one packed uint64 per row: label | key | row, which sorts as lexsort((row, key, label))."""

    index_bits: int
    key_bits: int

    @classmethod
    def fitting(cls, n: int, n_clusters: int, keys: np.ndarray, key_range: tuple[int, int] | None = None) -> "_Packing | None":
        """The packing for n rows, labels < n_clusters and these keys (whose (min, max) is ``key_range``
        when given), or None when 64 bits cannot hold them."""
        index_bits = max(int(n - 1).bit_length(), 1)
        label_bits = max(int(n_clusters - 1).bit_length(), 1)
        if n == 0 or keys.dtype.kind not in "ui":
            return None
        low, high = _key_range(keys) if key_range is None else key_range
        if low < 0:
            return None
        key_bits = max(int(high).bit_length(), 1)
        if index_bits + label_bits + key_bits > 64:
            return None
        return cls(index_bits, key_bits)

    def pack(self, labels: np.ndarray, keys: np.ndarray, rows: np.ndarray) -> np.ndarray:
        packed = labels.astype(np.uint64) << np.uint64(self.index_bits + self.key_bits)
        packed |= keys.astype(np.uint64) << np.uint64(self.index_bits)
        packed |= rows.astype(np.uint64)
        return packed

    def unpack(self, packed: np.ndarray, key_dtype) -> tuple[np.ndarray, np.ndarray]:
        """Sorted packed entries -> (order int64, sorted keys)."""
        keys = np.right_shift(packed, np.uint64(self.index_bits))
        np.bitwise_and(keys, np.uint64((1 << self.key_bits) - 1), out=keys)
        order = np.bitwise_and(packed, np.uint64((1 << self.index_bits) - 1)).view(np.int64)
        return order, keys.astype(key_dtype, copy=False)


def _key_range(keys: np.ndarray) -> tuple[int, int]:
    return (int(keys.min()), int(keys.max())) if keys.size else (0, 0)


def _cluster_key_order(labels: np.ndarray, keys: np.ndarray, n_clusters: int | None = None):
    """``order = np.lexsort((keys, labels))`` (indices by label, then key, then index), ``keys[order]``
    and the sorted packed entries (None when they do not fit in 64 bits, e.g. hashed grid keys).

    Packed into one uint64 per row and sorted as plain integers, this costs a fraction of
    lexsort's two stable sorts and of a random gather of the keys.
    """
    n = labels.shape[0]
    n_clusters = (int(labels.max()) + 1 if n else 1) if n_clusters is None else n_clusters
    packing = _Packing.fitting(n, n_clusters, keys) if n and labels.min() >= 0 else None
    if packing is None:
        order = np.lexsort((keys, labels))
        return order, keys[order], None, None
    packed = packing.pack(labels, keys, np.arange(n))
    packed.sort()
    order, sorted_keys = packing.unpack(packed, keys.dtype)
    return order, sorted_keys, packed, packing


def _offsets(counts: np.ndarray) -> np.ndarray:
    offsets = np.zeros(counts.shape[0] + 1, dtype=np.int64)
    np.cumsum(counts, out=offsets[1:])
    return offsets


def _best_from_scratch(labels: np.ndarray, n_clusters: int, rewards: np.ndarray, order: np.ndarray,
                       offsets: np.ndarray) -> np.ndarray:
    counts = np.diff(offsets)
    best = np.full(n_clusters, -1, dtype=np.int64)
    nonempty = np.flatnonzero(counts)
    if nonempty.size:
        cluster_max = np.full(n_clusters, np.nan)
        cluster_max[nonempty] = np.maximum.reduceat(rewards[order], offsets[nonempty])
        ties = np.flatnonzero(rewards == cluster_max[labels])  # ascending: the lowest index per cluster wins
        lowest = np.full(n_clusters, np.iinfo(np.int64).max, dtype=np.int64)
        np.minimum.at(lowest, labels[ties], ties)
        best[nonempty] = lowest[nonempty]
    return best


def build_cluster_index(labels: np.ndarray, n_clusters: int, keys: np.ndarray, rewards: np.ndarray) -> ClusterIndex:
    """Group tuples by cluster (labels (N,), keys (N,), rewards (N,)) for O(log N) queries."""
    order, sorted_keys, _, _ = _cluster_key_order(labels, keys)
    offsets = _offsets(np.bincount(labels, minlength=n_clusters))
    return ClusterIndex(order, offsets, sorted_keys, _best_from_scratch(labels, n_clusters, rewards, order, offsets))


class ClusterIndexer:
    """The ClusterIndex of an append-only buffer, updated in place of a rebuild where it can be."""

    def __init__(self):
        self.index: ClusterIndex | None = None
        self.full_builds = 0  # how often ``update`` had to build from scratch (tests, benchmarks)
        self._packed = self._packing = None

    def build(self, labels: np.ndarray, n_clusters: int, keys: np.ndarray, rewards: np.ndarray) -> ClusterIndex:
        order, sorted_keys, self._packed, self._packing = _cluster_key_order(labels, keys, n_clusters)
        self._key_range = _key_range(keys) if keys.dtype.kind in "ui" else None
        offsets = _offsets(np.bincount(labels, minlength=n_clusters))
        best = _best_from_scratch(labels, n_clusters, rewards, order, offsets)
        self.index, self._n_clusters = ClusterIndex(order, offsets, sorted_keys, best), n_clusters
        self.full_builds += 1
        return self.index

    def update(self, labels: np.ndarray, n_clusters: int, keys: np.ndarray, rewards: np.ndarray,
               relabelled: Relabelled | None) -> ClusterIndex:
        """The index for (N,) labels, keys and rewards, given which rows changed since the last call.

        Builds from scratch when there is no previous index, no change list, the packing no
        longer fits (N crossed a power of two, new label or key bits) or clusters shrank.
        """
        n_old = 0 if self.index is None else len(self.index)
        if relabelled is None or self._packed is None or labels.shape[0] < n_old:
            return self.build(labels, n_clusters, keys, rewards)
        low, high = _key_range(keys[n_old:])  # stored keys never change: only the new ones can widen the range
        key_range = (min(low, self._key_range[0]), max(high, self._key_range[1])) if n_old < labels.shape[0] else self._key_range
        packing = _Packing.fitting(labels.shape[0], n_clusters, keys, key_range)
        if (packing != self._packing or n_clusters < self._n_clusters
                or not np.array_equal(relabelled.rows[relabelled.before < 0], np.arange(n_old, labels.shape[0]))):
            return self.build(labels, n_clusters, keys, rewards)
        rows, before, after = relabelled
        old = self.index
        moved = before >= 0
        removed = np.sort(packing.pack(before[moved], keys[rows[moved]], rows[moved]))
        at = np.searchsorted(self._packed, removed)
        kept = np.delete(self._packed, at)
        inserted = np.sort(packing.pack(after, keys[rows], rows))
        self._packed = np.insert(kept, np.searchsorted(kept, inserted), inserted)
        grown = n_clusters - self._n_clusters
        counts = np.concatenate([np.diff(old.offsets), np.zeros(grown, dtype=np.int64)])
        counts += np.bincount(after, minlength=n_clusters) - np.bincount(before[moved], minlength=n_clusters)
        offsets = _offsets(counts)
        best = np.concatenate([old.best, np.full(grown, -1, dtype=np.int64)])
        index = ClusterIndex(None, offsets, None, best, self._packed, packing, keys.dtype)
        self._update_best(best, rewards, index, rows, before, after)
        self.index, self._n_clusters, self._key_range = index, n_clusters, key_range
        return self.index

    @staticmethod
    def _update_best(best: np.ndarray, rewards: np.ndarray, index: ClusterIndex,
                     rows: np.ndarray, before: np.ndarray, after: np.ndarray) -> None:
        """Max reward per cluster, lowest index on ties: only clusters that lost their best are rescanned."""
        moved = before >= 0
        lost_best = np.unique(before[moved][best[before[moved]] == rows[moved]])
        # Clusters that gained rows: their best among the gained ones (largest reward, then lowest row).
        pick = np.lexsort((rows, -rewards[rows], after))
        first = np.concatenate([[True], after[pick][1:] != after[pick][:-1]]) if pick.size else np.zeros(0, bool)
        gainers, candidates = after[pick][first], rows[pick][first]
        current = best[gainers]
        has = current >= 0
        incumbent = np.where(has, rewards[np.maximum(current, 0)], -np.inf)
        wins = ~has | (rewards[candidates] > incumbent) | ((rewards[candidates] == incumbent) & (candidates < current))
        best[gainers[wins]] = candidates[wins]
        for cluster in lost_best:  # rare: a removed row was its cluster's best
            members = index.members(cluster)
            if members.size == 0:
                best[cluster] = -1
                continue
            top = rewards[members]
            best[cluster] = int(members[top == top.max()].min())
