"""What the control loop shares with its courier: a ring of transitions and a slot for the policy.

The control loop never waits on the courier (the thread or process that talks to the network):
it writes each transition into a preallocated ring of numpy rows and bumps a counter; it reads
the newest snapshot from a slot the courier fills. Both live in one ``SharedBlock``: plain
memory when loop and courier are threads of one process (sim actors), a memory-mapped file in
/dev/shm when they are two processes (the hardware actor, whose loop must not share a GIL).

Ring rows carry everything the wire's ``Transitions`` needs but the sequence number (the
courier numbers rows as it journals them, so that numbers stay gap-free across restarts), plus
what only telemetry needs (reply times, lateness). The slot holds the newest snapshot, checked
by the courier, in its compact form (``actor.compact``), behind a sequence counter and a CRC, so
a torn read is simply retried.
"""

from __future__ import annotations

import os
import zlib
from pathlib import Path

import numpy as np

ROW = np.dtype([
    ("episode", "<i8"), ("step", "<i4"), ("t_monotonic", "<f8"), ("t_wall", "<f8"),
    ("state", "<f8", (4,)), ("action", "u1"), ("command", "<f8"), ("cost", "<f8"),
    ("next_state", "<f8", (4,)), ("end", "u1"), ("policy_version", "<i8"), ("period_ms", "<f4"),
    ("reply_ms", "<f4"), ("device_reply_ms", "<f4"), ("late", "u1"), ("epsilon", "<f4"),
    ("start_requested", "<f4"),
])
"""One transition as the loop writes it (episode numbers are the loop's own, from 0)."""

_HEADER_WORDS = 16
(WRITTEN, CONSUMED, ABORTED, OVERRUNS, LOOP_PID, HEARTBEAT_NS, SLOT_SEQ, SLOT_LENGTH, SLOT_CRC, IN_USE,
 EPISODE_BASE, REFUSED, STOPPED, SWITCHES, SWITCH_LATENCY_US) = range(15)
"""Header words: rows written by the loop; rows the courier has taken; A where every episode
below A that has not ended was aborted (device lost, shutdown); rows overwritten unread; the
loop's pid; its last heartbeat (monotonic ns); the policy slot's sequence counter, length and
CRC; the snapshot version the loop acts on; 1 + the number the courier gives the loop's
episode 0 (0: not yet chosen); snapshots the loop refused; 1 once the loop has stopped; how
many snapshots the loop has taken, and for the last, microseconds from the learner making it
to the loop acting on it (wall clocks: on one machine, or NTP-synchronised ones)."""
SLOT_BYTES = 1 << 16


class SharedBlock:
    """Header words, a policy slot and ``capacity`` ring rows, in memory or in a shared file."""

    def __init__(self, capacity: int, path: str | os.PathLike | None = None, create: bool = True):
        if capacity < 2:
            raise ValueError(f"ring capacity must be at least 2 rows, got {capacity}")
        self.capacity = capacity
        self.path = Path(path) if path is not None else None
        size = _HEADER_WORDS * 8 + SLOT_BYTES + capacity * ROW.itemsize
        if self.path is None:
            self._buffer = np.zeros(size, np.uint8)
        else:
            if create:
                with open(self.path, "wb") as f:
                    f.truncate(size)
            elif self.path.stat().st_size != size:
                raise ValueError(f"{self.path}: {self.path.stat().st_size} bytes, expected {size} for {capacity} rows")
            self._buffer = np.memmap(self.path, np.uint8, "r+", shape=(size,))
        self.header = self._buffer[:_HEADER_WORDS * 8].view("<i8")
        self.slot = self._buffer[_HEADER_WORDS * 8:_HEADER_WORDS * 8 + SLOT_BYTES]
        self.rows = self._buffer[_HEADER_WORDS * 8 + SLOT_BYTES:].view(ROW)

    def unlink(self) -> None:
        """Remove the shared file (the loop that created it does this at a clean exit)."""
        if self.path is not None:
            self.path.unlink(missing_ok=True)


class RingWriter:
    """The loop's side of the ring: never blocks unless asked to (``wait_for_room``)."""

    def __init__(self, block: SharedBlock):
        self.block = block
        self.header = block.header

    def room(self) -> int:
        return self.block.capacity - int(self.header[WRITTEN] - self.header[CONSUMED])

    def write(self, rows: np.ndarray) -> None:
        """Append rows; where the courier has fallen a whole ring behind, the oldest unread rows
        are overwritten and counted (``OVERRUNS``) rather than the loop kept waiting."""
        n = len(rows)
        written = int(self.header[WRITTEN])
        capacity = self.block.capacity
        lost = n - self.room()
        if lost > 0:
            self.header[OVERRUNS] += lost
        start = written % capacity
        first = min(n, capacity - start)
        self.block.rows[start:start + first] = rows[:first]
        if first < n:
            self.block.rows[:n - first] = rows[first:]
        self.header[WRITTEN] = written + n  # published after the rows

    def abort_below(self, episode: int) -> None:
        """Every episode numbered below ``episode`` that has not ended is aborted."""
        self.header[ABORTED] = max(int(self.header[ABORTED]), episode)


class RingReader:
    """The courier's side: takes what the loop wrote since the last call."""

    def __init__(self, block: SharedBlock):
        self.block = block
        self.header = block.header

    def take(self, limit: int) -> np.ndarray:
        """A copy of up to ``limit`` unread rows, oldest first; marks them consumed."""
        consumed, written = int(self.header[CONSUMED]), int(self.header[WRITTEN])
        capacity = self.block.capacity
        if written - consumed > capacity:  # overrun: the oldest were overwritten
            consumed = written - capacity
        n = min(written - consumed, limit)
        if n <= 0:
            return self.block.rows[:0].copy()
        start = consumed % capacity
        first = min(n, capacity - start)
        rows = np.concatenate([self.block.rows[start:start + first], self.block.rows[:n - first]])
        self.header[CONSUMED] = consumed + n
        return rows

    @property
    def pending(self) -> int:
        return int(self.header[WRITTEN] - self.header[CONSUMED])


class PolicySlot:
    """The newest snapshot's bytes, single writer (courier) and single reader (loop)."""

    def __init__(self, block: SharedBlock):
        self.block = block
        self.header = block.header
        self._seen = 0

    def publish(self, payload: bytes) -> None:
        if len(payload) > SLOT_BYTES:
            raise ValueError(f"snapshot of {len(payload)} bytes exceeds the {SLOT_BYTES}-byte slot")
        seq = int(self.header[SLOT_SEQ])
        self.header[SLOT_SEQ] = seq + 1          # odd: being written
        self.block.slot[:len(payload)] = np.frombuffer(payload, np.uint8)
        self.header[SLOT_LENGTH] = len(payload)
        self.header[SLOT_CRC] = zlib.crc32(payload)
        self.header[SLOT_SEQ] = seq + 2          # even: complete

    def poll(self) -> bytes | None:
        """New bytes since the last poll, or None (nothing new, or caught mid-write: try again)."""
        seq = int(self.header[SLOT_SEQ])
        if seq == self._seen or seq % 2:
            return None
        length, crc = int(self.header[SLOT_LENGTH]), int(self.header[SLOT_CRC])
        if not 0 < length <= SLOT_BYTES:
            return None
        payload = self.block.slot[:length].tobytes()
        if int(self.header[SLOT_SEQ]) != seq or zlib.crc32(payload) != crc:
            return None
        self._seen = seq
        return payload
