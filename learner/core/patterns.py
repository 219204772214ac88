"""NFQ's growing batch: every lane's transitions and hint rows, with repeated rows merged.

A deterministic simulator (the 1-NN model) sends the wheel through the same recorded states
again and again: at the end of a 300-episode run almost half of the transitions repeat one
seen before, with the same input, next state, cost and terminal flag. Such a row enters the
fit once, weighted by how often it occurred, so the loss, its gradient and the targets are
exactly those of the full batch while an epoch touches only the distinct rows.

Rows remember their *source* (0 for hint rows and for a synchronous run; the learner process
gives each actor its own), so that sources can be weighted against each other, and when each
was last seen, so that a source's oldest rows can be dropped to bound the fit (``evict``), and
the lowest cost-to-go any of its episodes went on to pay (``bound``, infinite where none finished;
``NFQSettings.return_bound``).
"""

from __future__ import annotations

import numpy as np
import torch

from learner.core.rowindex import RowIndex


_PER_ROW = ("inputs", "next_states", "costs", "bootstrap", "bound", "counts", "source", "last_seen", "hashes")
"""The per-row tensors of a ``PatternSet`` (the row is their last axis): grown and evicted together."""


class PatternSet:
    """Each lane's pattern set, feature-major, padded to a common length; duplicates carry a count."""

    def __init__(self, lanes: int, capacity: int, width: int = 3):
        self.capacity = capacity
        self.width = width
        """State features per row (3: pos, vel, voltage; 4 with the pending command)."""
        self.inputs = torch.zeros(lanes, width + 1, capacity)      # the state's features, then the action
        self.next_states = torch.zeros(lanes, width, capacity)
        self.costs = torch.zeros(lanes, capacity)
        self.bootstrap = torch.zeros(lanes, capacity)      # 0 on terminal and hint rows
        self.bound = torch.full((lanes, capacity), float("inf"))  # the lowest cost-to-go observed after the row
        self.counts = torch.zeros(lanes, capacity)         # how often each distinct row occurred
        self.source = torch.zeros(lanes, capacity, dtype=torch.long)
        self.last_seen = torch.zeros(lanes, capacity, dtype=torch.long)  # the append call that last brought it
        self.hashes = torch.zeros(lanes, capacity, dtype=torch.long)  # each row's hash (uint64 bits), to re-index
        self._calls = 0
        self.rows = np.zeros(lanes, dtype=np.int64)
        """Distinct rows per lane (the length the fit runs over)."""
        self.transitions = np.zeros(lanes, dtype=np.int64)
        """Transitions collected per lane, repeats included."""
        self.hints = np.zeros(lanes, dtype=np.int64)
        self.evicted = np.zeros(lanes, dtype=np.int64)
        """Transitions (repeats included) whose rows ``evict`` dropped."""
        self._seen = [RowIndex() for _ in range(lanes)]  # row hash -> row

    def _grow(self, needed: int) -> None:
        if needed <= self.capacity:
            return
        new = max(needed, int(self.capacity * 1.5))
        for name in _PER_ROW:
            old = getattr(self, name)
            grown = torch.zeros(old.shape[:-1] + (new,), dtype=old.dtype)
            grown[..., :self.capacity] = old
            setattr(self, name, grown)
        self.capacity = new

    def append(self, lane: int, inputs: np.ndarray, next_states: np.ndarray, costs: np.ndarray,
               bootstrap: np.ndarray, hint: bool = False, source: int = 0, bound: np.ndarray | None = None) -> None:
        """Add rows to one lane; a row equal (in float32, as stored) to an earlier one of the same
        source raises its count.

        Rows are found again by a 64-bit hash of their bits; a hash that matches a row with other
        bits (a collision, never seen in practice) is simply stored as a row of its own, which
        leaves the loss unchanged: merging is only a saving."""
        rows = np.concatenate([inputs, next_states, costs[:, None], bootstrap[:, None]], axis=1).astype(np.float32)
        bound = np.full(len(rows), np.inf, np.float32) if bound is None else np.asarray(bound, np.float32)
        self._calls += 1
        hashes = _row_hashes(rows, source)
        found, new = self._seen[lane].merge(hashes, int(self.rows[lane]))
        fresh, where = np.flatnonzero(new), np.flatnonzero(~new)
        self._store(lane, rows[fresh], source, bound[fresh], hashes[fresh])
        if len(where):  # after the fresh rows are written: a repeat may be of a row new in this call
            index = torch.from_numpy(found[where])
            same = (self._stored_rows(lane, index).view(np.uint32) == rows[where].view(np.uint32)).all(axis=1)
            if not same.all():  # a hash collision: keep those rows as rows of their own
                other = where[~same]
                self._store(lane, rows[other], source, bound[other], hashes[other])
                index = index[torch.from_numpy(same)]
                where = where[same]
            self.counts[lane].index_add_(0, index, torch.ones(len(index)))
            self.bound[lane].scatter_reduce_(0, index, torch.from_numpy(bound[where]), reduce="amin")
            self.last_seen[lane, index] = self._calls
        if hint:
            self.hints[lane] += len(rows)
        else:
            self.transitions[lane] += len(rows)

    def _store(self, lane: int, rows: np.ndarray, source: int, bound: np.ndarray, hashes: np.ndarray) -> None:
        """Write new distinct rows at the end of a lane."""
        if not len(rows):
            return
        start = int(self.rows[lane])
        self._grow(start + len(rows))
        new = torch.from_numpy(np.ascontiguousarray(rows.T))
        span = slice(start, start + len(rows))
        w = self.width
        self.inputs[lane, :, span] = new[0:w + 1]
        self.next_states[lane, :, span] = new[w + 1:2 * w + 1]
        self.costs[lane, span] = new[2 * w + 1]
        self.bootstrap[lane, span] = new[2 * w + 2]
        self.counts[lane, span] = 1.0
        self.bound[lane, span] = torch.from_numpy(np.ascontiguousarray(bound))
        self.source[lane, span] = source
        self.last_seen[lane, span] = self._calls
        self.hashes[lane, span] = torch.from_numpy(hashes.view(np.int64))
        self.rows[lane] += len(rows)

    def _stored_rows(self, lane: int, index: torch.Tensor) -> np.ndarray:
        """The float32 rows at ``index``, as ``append`` builds them."""
        return torch.cat([self.inputs[lane][:, index], self.next_states[lane][:, index],
                          self.costs[lane][index][None], self.bootstrap[lane][index][None]]).T.contiguous().numpy()

    def view(self, source_weights: torch.Tensor | None = None, repeats: bool = True
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """(inputs, next_states, costs, bootstrap, row_weight) trimmed to the longest lane.

        ``row_weight`` is count / (rows collected, repeats included): each lane's loss is the
        mean squared error over its whole pattern set; padding weighs 0. With
        ``source_weights`` (one factor per source index) each row's count is first multiplied
        by its source's factor. With ``repeats`` off every distinct row counts once (a wheel
        that sat still for 200 steps weighs as one row).
        """
        used = int(self.rows.max())
        counts = self.counts[:, :used] if repeats else (self.counts[:, :used] > 0).to(self.counts.dtype)
        if source_weights is not None:
            counts = counts * source_weights[self.source[:, :used]]
        weight = counts / counts.sum(dim=1, keepdim=True).clamp_min(1.0)
        return (self.inputs[..., :used], self.next_states[..., :used], self.costs[:, :used],
                self.bootstrap[:, :used], weight)

    def of_sources(self, lane: int, sources: torch.Tensor, drawn: torch.Tensor | None = None) -> torch.Tensor:
        """Which of ``lane``'s rows (or of the rows at ``drawn``) come from one of ``sources``: a lookup
        in a table over the source indices (``torch.isin`` took 2 ms on 240k rows)."""
        source = self.source[lane, :int(self.rows[lane])] if drawn is None else self.source[lane][drawn]
        table = torch.zeros(1 + max(_largest(source), _largest(sources)), dtype=torch.bool)
        table[sources] = True
        return table[source]

    def source_rows(self, lane: int, sources: torch.Tensor) -> int:
        """Distinct rows of ``lane`` whose source is one of ``sources``."""
        return int(self.of_sources(lane, sources).sum())

    def evict(self, lane: int, sources: torch.Tensor, keep: int) -> int:
        """Keep at most ``keep`` distinct rows of ``sources`` in ``lane``, the most recently seen;
        returns how many were dropped. The other rows and the order of the kept ones stay."""
        used = int(self.rows[lane])
        mine = self.of_sources(lane, sources)
        excess = int(mine.sum()) - keep
        if excess <= 0:
            return 0
        stamps = torch.where(mine, self.last_seen[lane, :used], torch.iinfo(torch.long).max)
        oldest = torch.argsort(stamps, stable=True)[:excess]
        keep_mask = torch.ones(used, dtype=torch.bool)
        keep_mask[oldest] = False
        kept = int(keep_mask.sum())
        for name in _PER_ROW:
            tensor = getattr(self, name)
            tensor[lane, ..., :kept] = tensor[lane, ..., :used][..., keep_mask].clone()
            tensor[lane, ..., kept:used] = 0
        self.evicted[lane] += int(self.counts[lane, oldest].sum())
        self._seen[lane].rebuild(self.hashes[lane, :kept].numpy().view(np.uint64))
        self.rows[lane] = kept
        return excess


def _largest(values: torch.Tensor) -> int:
    return int(values.max()) if values.numel() else 0


_FNV_OFFSET, _FNV_PRIME = np.uint64(0xCBF29CE484222325), np.uint64(0x100000001B3)


def _row_hashes(rows: np.ndarray, source: int) -> np.ndarray:
    """A 64-bit FNV-1a-style hash of each float32 row's bits and its source, vectorised."""
    words = np.ascontiguousarray(rows).view(np.uint32).astype(np.uint64)
    hashes = np.full(len(rows), _FNV_OFFSET ^ np.uint64(source & 0xFFFFFFFF), dtype=np.uint64)
    for column in words.T:
        hashes ^= column
        hashes *= _FNV_PRIME
    return hashes
