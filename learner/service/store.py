"""The learner's dataset on disk: every transition it accepted, once, in an append-only log.

Each record is a ``protocol.wire.Transitions`` message holding only rows the store did not
have (a batch sent twice is stored once: duplicates are dropped by (actor, sequence number)).
``commit()`` makes the appended records durable (fsync); only then are they acknowledged, so
what an actor sees acknowledged is on disk. At start the log is replayed: a torn or corrupt
tail is cut off with a warning (``protocol.recordlog``), and the set of stored sequence
numbers per actor is rebuilt from what is left.
"""

from __future__ import annotations

import bisect
import logging
import os
from pathlib import Path
from typing import Iterator

import numpy as np

from protocol import wire
from protocol.recordlog import RecordLog

log = logging.getLogger(__name__)

MAX_ACK_RANGES = 256


class SeqSet:
    """Sequence numbers held, as sorted disjoint [lo, hi) ranges."""

    def __init__(self) -> None:
        self.ranges: list[list[int]] = []
        self.count = 0

    def missing(self, first: int, count: int) -> np.ndarray:
        """Mask over first .. first+count-1 of the numbers not held yet."""
        mask = np.ones(count, dtype=bool)
        end = first + count
        i = max(bisect.bisect_right(self.ranges, [first, float("inf")]) - 1, 0)
        while i < len(self.ranges) and self.ranges[i][0] < end:
            lo, hi = self.ranges[i]
            if hi > first:
                mask[max(lo, first) - first:min(hi, end) - first] = False
            i += 1
        return mask

    def add(self, first: int, count: int) -> None:
        """Hold first .. first+count-1 (call with numbers not held: see ``missing``)."""
        lo, hi = first, first + count
        i = bisect.bisect_left(self.ranges, [lo, lo])
        if i > 0 and self.ranges[i - 1][1] >= lo:
            i -= 1
        j = i
        while j < len(self.ranges) and self.ranges[j][0] <= hi:
            lo, hi = min(lo, self.ranges[j][0]), max(hi, self.ranges[j][1])
            j += 1
        self.ranges[i:j] = [[lo, hi]]
        self.count += count

    @property
    def upto(self) -> int:
        """Every number below this is held."""
        return self.ranges[0][1] if self.ranges and self.ranges[0][0] == 0 else 0

    def above(self) -> tuple[tuple[int, int], ...]:
        """The ranges held beyond ``upto`` (at most MAX_ACK_RANGES, the lowest first)."""
        rest = self.ranges[1:] if self.upto else self.ranges
        return tuple((lo, hi) for lo, hi in rest[:MAX_ACK_RANGES])


class DatasetStore:
    """Accepted transitions of every actor, on disk, without duplicates."""

    def __init__(self, directory: str | os.PathLike):
        self.directory = Path(directory)
        self.log = RecordLog(self.directory / "dataset.log")
        self.held: dict[str, SeqSet] = {}
        self.cut_bytes = self.log.cut_bytes
        self.duplicates = 0
        """Rows that arrived again and were dropped."""

    def replay(self) -> Iterator[wire.BatchHeader]:
        """Every stored batch's header, in order (its arrays unread: ``wire.peek_transitions``); rebuilds
        the held numbers as it goes."""
        for payload in self.log.records():
            try:
                header = wire.peek_transitions(payload)
            except wire.WireError as error:  # checksummed: only a foreign or buggy writer gets here
                log.error("%s: stored record unreadable, skipped: %s", self.log.path, error)
                continue
            self.held.setdefault(header.actor, SeqSet()).add(header.first_seq, header.count)
            yield header

    def add(self, batch: wire.Transitions, payload: bytes) -> wire.Transitions | None:
        """Append the rows of ``batch`` not held yet (not durable until ``commit``); returns them."""
        held = self.held.setdefault(batch.actor, SeqSet())
        new = held.missing(batch.first_seq, batch.count)
        fresh = int(new.sum())
        self.duplicates += batch.count - fresh
        if fresh == 0:
            return None
        if fresh < batch.count:  # part of it was here already: store the rest, one run at a time
            stored = None
            for start, stop in _runs(new):
                part = wire.Transitions(batch.actor, batch.source, batch.simulator, batch.first_seq + start,
                                        {k: v[start:stop] for k, v in batch.arrays.items()})
                self.log.append(wire.encode(part))
                held.add(part.first_seq, part.count)
                stored = part if stored is None else _concat(stored, part)
            return stored
        self.log.append(payload)
        held.add(batch.first_seq, batch.count)
        return batch

    def commit(self) -> None:
        self.log.sync()

    def ack(self, actor: str, learner: str) -> wire.Ack:
        held = self.held.get(actor, SeqSet())
        return wire.Ack(learner, actor, held.upto, held.above())

    @property
    def rows(self) -> int:
        return sum(s.count for s in list(self.held.values()))  # read by other threads than the writer

    def close(self) -> None:
        self.log.sync()
        self.log.close()


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of each run of True in ``mask``."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return list(zip(edges[::2].tolist(), edges[1::2].tolist()))


def _concat(a: wire.Transitions, b: wire.Transitions) -> wire.Transitions:
    """Rows of two parts as one batch for the fit (their numbers are not contiguous; only the
    rows matter past the store)."""
    return wire.Transitions(a.actor, a.source, a.simulator, a.first_seq,
                            {k: np.concatenate([a.arrays[k], b.arrays[k]]) for k in a.arrays})
