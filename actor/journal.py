"""The actor's journal: every transition batch as it was sent, on disk, until the learner has it.

Batches are the encoded ``protocol.wire.Transitions`` messages, appended to segment files
(``journal-<n>.log``, record logs of ``protocol.recordlog``) in the actor's state directory.
Memory holds only an index entry per batch. An acknowledgement drops the batches it covers;
a segment whose batches are all acknowledged is deleted, except the newest, which also tells
a restarted actor where its sequence numbers and episode numbers go on; ``acked.json`` keeps
the acknowledged prefix, so a restart does not send it again. So what was sent and not
acknowledged survives the actor's own restart, and numbers never repeat.
"""

from __future__ import annotations

import json
import logging
import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

from protocol import wire
from protocol.recordlog import RecordLog, atomic_write

log = logging.getLogger(__name__)

_SEGMENT = re.compile(r"journal-(\d{8})\.log")


@dataclass
class Entry:
    """One batch in the journal."""

    first_seq: int
    count: int
    segment: int
    offset: int
    length: int
    sent_at: float = 0.0
    """time.monotonic() of the last send (0: never, send at once)."""
    tries: int = 0
    """Sends so far; each resend waits twice as long as the one before."""

    @property
    def end_seq(self) -> int:
        return self.first_seq + self.count


class Journal:
    """Unacknowledged batches of one actor, in order of sequence number."""

    def __init__(self, directory: str | os.PathLike, segment_bytes: int = 32 << 20):
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.segment_bytes = segment_bytes
        self.entries: list[Entry] = []
        self.next_seq = 0
        self.next_episode = 0
        self._logs: dict[int, RecordLog] = {}
        self._acked_path = self.directory / "acked.json"
        self.acked_upto = self._read_acked()
        self._acked_written = self.acked_upto
        self._sync_lock = threading.Lock()
        self.highest_stored = self.acked_upto
        """The learner holds something up to here: an unacknowledged batch below it was lost on the way."""
        numbers = sorted(int(m.group(1)) for p in self.directory.iterdir() if (m := _SEGMENT.fullmatch(p.name)))
        for number in numbers:
            self._load(number)
        self.entries = [e for e in self.entries if e.end_seq > self.acked_upto]
        self._active = numbers[-1] if numbers else 0
        if self._active not in self._logs:
            self._logs[self._active] = RecordLog(self._path(self._active))

    def _read_acked(self) -> int:
        try:
            return int(json.loads(self._acked_path.read_text())["upto"])
        except FileNotFoundError:
            return 0
        except (ValueError, KeyError, TypeError) as error:  # then everything is sent again: harmless
            log.warning("%s: unreadable (%s); every journalled batch counts as unacknowledged", self._acked_path, error)
            return 0

    def _path(self, number: int) -> Path:
        return self.directory / f"journal-{number:08d}.log"

    def _load(self, number: int) -> None:
        journal = RecordLog(self._path(number))
        self._logs[number] = journal
        for (offset, length), payload in zip(journal.index(), journal.records()):
            try:
                batch = wire.decode(payload, expect="transitions")
            except wire.WireError as error:  # checksummed, so only a bug or a foreign file gets here
                log.error("%s: unreadable batch at %d skipped: %s", journal.path, offset, error)
                continue
            self.entries.append(Entry(batch.first_seq, batch.count, number, offset, length))
            self.next_seq = max(self.next_seq, batch.first_seq + batch.count)
            self.next_episode = max(self.next_episode, int(batch["episode"].max()) + 1)

    def append(self, payload: bytes, first_seq: int, count: int, last_episode: int) -> Entry:
        """Add a batch (its bytes as sent); numbers must follow on from the last batch."""
        if first_seq != self.next_seq:
            raise ValueError(f"journal: batch starts at {first_seq}, expected {self.next_seq}")
        active = self._logs[self._active]
        if active.end > self.segment_bytes and len(active):
            active.sync()
            self._active += 1
            active = self._logs[self._active] = RecordLog(self._path(self._active))
        offset, length = active.append(payload)
        entry = Entry(first_seq, count, self._active, offset, length)
        self.entries.append(entry)
        self.next_seq = first_seq + count
        self.next_episode = max(self.next_episode, last_episode + 1)
        return entry

    def read(self, entry: Entry) -> bytes:
        return self._logs[entry.segment].read_at(entry.offset, entry.length)

    def sync(self) -> None:
        """Make appended batches durable, and what is acknowledged (so a restart does not resend it)."""
        with self._sync_lock:  # the courier's sync thread and its drain both call this
            self._sync()

    def _sync(self) -> None:
        self._logs[self._active].sync()
        if self.acked_upto != self._acked_written:
            atomic_write(self._acked_path, json.dumps({"upto": self.acked_upto}).encode())
            self._acked_written = self.acked_upto

    @property
    def unacked_rows(self) -> int:
        return sum(e.count for e in self.entries)

    def acknowledge(self, upto: int, ranges: tuple[tuple[int, int], ...] = ()) -> int:
        """Drop every batch the learner has stored; returns how many were dropped."""
        def stored(entry: Entry) -> bool:
            return entry.end_seq <= upto or any(lo <= entry.first_seq and entry.end_seq <= hi for lo, hi in ranges)

        self.acked_upto = max(self.acked_upto, upto)
        self.highest_stored = max([self.highest_stored, upto, *(hi for _, hi in ranges)])
        kept = [e for e in self.entries if not stored(e)]
        dropped = len(self.entries) - len(kept)
        self.entries = kept
        if dropped:
            live = {e.segment for e in kept} | {self._active}
            for number in [n for n in self._logs if n not in live]:
                self._logs.pop(number).close()
                self._path(number).unlink(missing_ok=True)
        return dropped

    def close(self) -> None:
        self.sync()
        for journal in self._logs.values():
            journal.close()
