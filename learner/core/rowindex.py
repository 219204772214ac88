"""Row hashes to row numbers for one lane of a pattern set: an open-addressing table in two numpy
arrays, probed by a numba kernel.

``learner.core.patterns`` finds a repeated row again by its 64-bit hash. A Python dict did that
at about 0.3 us a row (a cache miss on the entry, another on the key object): beside 8
free-running sims, a tenth of the fit's time went into the intake's merges and the evictions'
rebuilds. Here a lookup is one or two probes of flat arrays.

| operation  | what it does                                                                 |
|------------|------------------------------------------------------------------------------|
| ``merge``  | each hash's row; a hash not yet held gets the next new row (its first occurrence) |
| ``rebuild``| the table of rows ``0..n-1`` from their hashes (after an eviction compacted the rows); the first row of a hash wins |
"""

from __future__ import annotations

import numpy as np
from numba import njit

EMPTY = -1
"""A free slot's row."""


class RowIndex:
    """Hash -> row of one lane; kept at most half full, so that probes stay short."""

    def __init__(self, slots: int = 1024):
        self.keys, self.rows = _table(slots)
        self.count = 0
        """Hashes held."""

    def __len__(self) -> int:
        return self.count

    def merge(self, hashes: np.ndarray, start: int) -> tuple[np.ndarray, np.ndarray]:
        """Every hash's row, and whether it is new: a hash not held yet (or the first of its repeats in
        ``hashes``) is entered with row ``start``, ``start + 1``, ... in the order of arrival."""
        hashes = np.ascontiguousarray(hashes, dtype=np.uint64)
        self._reserve(self.count + len(hashes))
        rows = np.empty(len(hashes), dtype=np.int64)
        fresh = np.empty(len(hashes), dtype=np.bool_)
        self.count += _merge(self.keys, self.rows, hashes, np.int64(start), rows, fresh)
        return rows, fresh

    def rebuild(self, hashes: np.ndarray) -> None:
        """Hold exactly rows ``0 .. len(hashes) - 1``, row i under ``hashes[i]``."""
        hashes = np.ascontiguousarray(hashes, dtype=np.uint64)
        if 2 * len(hashes) > len(self.keys):
            self.keys, self.rows = _table(4 * len(hashes))
        else:
            self.rows.fill(EMPTY)
        self.count = _enter(self.keys, self.rows, hashes)

    def _reserve(self, count: int) -> None:
        """Room for ``count`` hashes at most half full: grown to a quarter full, so growth is rare."""
        if 2 * count <= len(self.keys):
            return
        held = self.rows != EMPTY
        keys, rows = self.keys[held], self.rows[held]
        self.keys, self.rows = _table(4 * count)
        _insert(self.keys, self.rows, keys, rows)


def _table(slots: int) -> tuple[np.ndarray, np.ndarray]:
    """An empty table of at least ``slots`` slots (a power of two)."""
    size = _power_of_two(slots)
    return np.zeros(size, dtype=np.uint64), np.full(size, EMPTY, dtype=np.int64)
def _power_of_two(n: int) -> int:
    return 1 << max(10, int(n - 1).bit_length())


@njit(cache=True)
def _slot(keys: np.ndarray, rows: np.ndarray, key: np.uint64) -> int:
    """The slot that holds ``key``, or the free slot where it would go (linear probing)."""
    mask = np.uint64(len(keys) - 1)
    slot = np.int64(key & mask)
    while rows[slot] != EMPTY and keys[slot] != key:
        slot = np.int64(np.uint64(slot + 1) & mask)
    return slot


@njit(cache=True)
def _merge(keys: np.ndarray, rows: np.ndarray, hashes: np.ndarray, start: np.int64, out: np.ndarray,
           fresh: np.ndarray) -> int:
    added = 0
    for i in range(hashes.shape[0]):
        slot = _slot(keys, rows, hashes[i])
        if rows[slot] == EMPTY:
            keys[slot], rows[slot] = hashes[i], start + added
            out[i], fresh[i] = start + added, True
            added += 1
        else:
            out[i], fresh[i] = rows[slot], False
    return added


@njit(cache=True)
def _enter(keys: np.ndarray, rows: np.ndarray, hashes: np.ndarray) -> int:
    """Row i under ``hashes[i]``, unless an earlier row holds that hash; returns the hashes entered."""
    entered = 0
    for i in range(hashes.shape[0]):
        slot = _slot(keys, rows, hashes[i])
        if rows[slot] == EMPTY:
            keys[slot], rows[slot] = hashes[i], i
            entered += 1
    return entered


@njit(cache=True)
def _insert(keys: np.ndarray, rows: np.ndarray, hashes: np.ndarray, values: np.ndarray) -> None:
    for i in range(hashes.shape[0]):
        slot = _slot(keys, rows, hashes[i])
        keys[slot], rows[slot] = hashes[i], values[i]
