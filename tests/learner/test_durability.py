"""Durable pieces on their own: record logs, the actor's journal, the learner's store, checkpoints."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from actor.journal import Journal
from actor.ring import OVERRUNS, ROW, SLOT_SEQ, PolicySlot, RingReader, RingWriter, SharedBlock
from learner.service.checkpoint import VERSION_BLOCK, Checkpoint, CheckpointError, VersionCounter
from learner.service.store import DatasetStore, SeqSet
from protocol import wire
from protocol.recordlog import LogCorruptError, LogLockedError, RecordLog
from tests.protocol.test_wire import transitions


def test_a_torn_or_corrupt_tail_is_cut_off_with_a_warning(tmp_path, caplog):
    path = tmp_path / "x.log"
    with RecordLog(path) as log:
        for i in range(5):
            log.append(bytes([i]) * 100)
        log.sync()
    whole = path.stat().st_size
    with open(path, "r+b") as f:  # a crash in the middle of the last record
        f.truncate(whole - 30)
    with RecordLog(path) as log:
        assert [r[0] for r in log.records()] == [0, 1, 2, 3]
        assert log.cut_bytes == 108 - 30                          # a record is 8 header bytes + 100
        log.append(b"after")
    assert "cutting off the last 78 bytes (4 whole records kept)" in caplog.text
    with open(path, "r+b") as f:  # a flipped bit inside the third record
        f.seek(8 + 2 * 108 + 8 + 50)
        f.write(b"\xff")
    with RecordLog(path) as log:
        assert len(log) == 2 and log.cut_bytes > 0
    assert "failing its checksum" in caplog.text


def test_a_foreign_file_is_refused_and_a_log_has_one_writer(tmp_path):
    foreign = tmp_path / "notes.log"
    foreign.write_text("not a record log")
    with pytest.raises(LogCorruptError, match="bad magic"):
        RecordLog(foreign)
    assert foreign.read_text() == "not a record log"
    with RecordLog(tmp_path / "a.log"):
        with pytest.raises(LogLockedError, match="in use"):
            RecordLog(tmp_path / "a.log")


def test_ring_and_slot_between_loop_and_courier(tmp_path):
    block = SharedBlock(8, tmp_path / "ring")
    writer, reader = RingWriter(block), RingReader(SharedBlock(8, tmp_path / "ring", create=False))
    rows = np.zeros(5, ROW)
    rows["step"] = np.arange(5)
    writer.write(rows)
    assert list(reader.take(3)["step"]) == [0, 1, 2]
    rows["step"] += 5
    writer.write(rows)                        # wraps around the end of the ring
    assert list(reader.take(100)["step"]) == [3, 4, 5, 6, 7, 8, 9]
    rows["step"] += 5
    writer.write(np.concatenate([rows, rows]))  # 10 rows into 8 slots: the loop never waits
    assert reader.header[OVERRUNS] == 2       # two rows overwritten unread, and counted
    assert len(reader.take(100)) == 8
    slot, other = PolicySlot(block), PolicySlot(SharedBlock(8, tmp_path / "ring", create=False))
    assert other.poll() is None
    slot.publish(b"first")
    slot.publish(b"second")
    assert other.poll() == b"second" and other.poll() is None  # latest wins, once
    slot.publish(b"third")
    block.header[SLOT_SEQ] += 1               # caught mid-write (odd counter): try again later
    assert other.poll() is None
    block.header[SLOT_SEQ] += 1
    block.slot[0] ^= 0xFF                     # torn bytes fail the CRC
    assert other.poll() is None
    block.slot[0] ^= 0xFF
    assert other.poll() == b"third"


def test_the_journal_survives_a_restart_and_forgets_what_is_acknowledged(tmp_path):
    journal = Journal(tmp_path, segment_bytes=2000)
    for first in range(0, 50, 5):
        batch = transitions(n=5, first_seq=first, episode=np.full(5, first // 10))
        journal.append(wire.encode(batch), first, 5, first // 10)
    segments = sorted(tmp_path.glob("journal-*.log"))
    assert len(segments) > 2 and journal.unacked_rows == 50
    journal.close()
    again = Journal(tmp_path)                # the actor restarted
    assert (again.next_seq, again.next_episode, again.unacked_rows) == (50, 5, 50)
    assert wire.decode(again.read(again.entries[3])).first_seq == 15
    with pytest.raises(ValueError, match="starts at 40, expected 50"):
        again.append(b"", 40, 5, 0)
    again.acknowledge(upto=30, ranges=((40, 45),))
    assert [e.first_seq for e in again.entries] == [30, 35, 45]
    assert len(sorted(tmp_path.glob("journal-*.log"))) < len(segments)  # fully acknowledged segments go
    again.acknowledge(upto=50)
    assert again.entries == []
    again.close()
    last = Journal(tmp_path)                  # the newest segment stays: numbering goes on
    assert last.next_seq == 50 and last.unacked_rows == 0


def test_seqset_tracks_what_is_held():
    held = SeqSet()
    assert held.upto == 0 and held.missing(0, 3).all()
    held.add(0, 10)
    held.add(20, 5)
    assert held.upto == 10 and held.above() == ((20, 25),)
    np.testing.assert_array_equal(held.missing(8, 14), [False] * 2 + [True] * 10 + [False] * 2)
    held.add(10, 10)
    assert held.ranges == [[0, 25]] and held.count == 25 and held.upto == 25


def test_the_store_keeps_each_row_once_and_replays_it(tmp_path):
    store = DatasetStore(tmp_path)
    first = transitions(n=10, first_seq=0)
    assert store.add(first, wire.encode(first)).count == 10
    assert store.add(first, wire.encode(first)) is None          # sent again: dropped
    overlap = transitions(n=10, first_seq=5)
    assert store.add(overlap, wire.encode(overlap)).count == 5    # only 10..14 are new
    store.commit()
    assert store.duplicates == 15 and store.ack("sim-a", "l").upto == 15
    store.close()
    again = DatasetStore(tmp_path)
    replayed = list(again.replay())
    assert sum(b.count for b in replayed) == 15 and again.ack("sim-a", "l").upto == 15
    np.testing.assert_array_equal(np.concatenate([np.arange(b.first_seq, b.first_seq + b.count) for b in replayed]),
                                  np.arange(15))


def test_checkpoints_are_atomic_and_versions_only_grow(tmp_path):
    path = tmp_path / "checkpoint.npz"
    Checkpoint(np.ones((1, 91), np.float32), np.zeros((1, 91), np.float32), np.zeros((1, 91), np.float32), 7, 30, 12, 91
               ).save(path)
    loaded = Checkpoint.load(path)
    assert (loaded.iteration, loaded.episodes, loaded.version) == (7, 30, 12)
    assert not list(tmp_path.glob(".*tmp"))                      # no temporary left behind
    path.write_bytes(b"PK\x03\x04 torn")
    with pytest.raises(CheckpointError, match="unreadable checkpoint"):
        Checkpoint.load(path)
    versions = VersionCounter(tmp_path / "versions.json")
    used = [versions.next() for _ in range(3)]
    assert used == sorted(used) and len(set(used)) == 3 and used[0] >= time.time() * 1000 - 60_000
    restarted = VersionCounter(tmp_path / "versions.json")       # killed, started again
    assert restarted.next() > used[0] + VERSION_BLOCK - 1        # above the whole reserved block
    time.sleep(0.01)                                             # a learner takes seconds to start again
    elsewhere = VersionCounter(tmp_path / "lost" / "versions.json")  # its state lost: the clock keeps it above
    assert elsewhere.next() > max(used)


def test_snapshot_versions_rewrite_their_reservation_once_per_block_not_per_snapshot(tmp_path, monkeypatch):
    """An iteration every 2 s for an hour: the reservation is rewritten (an fsync on each snapshot's way
    out) once per ten minutes, not at every snapshot; the versions still only grow."""
    clock = [time.time()]

    def tick() -> float:
        clock[0] += 2.0
        return clock[0]

    monkeypatch.setattr("learner.service.checkpoint.time.time", tick)  # an hour of the wall clock in no time
    path = tmp_path / "versions.json"
    versions, written, used = VersionCounter(path), set(), []
    for _ in range(1800):
        used.append(versions.next())
        written.add(json.loads(path.read_text())["reserved"])   # each rewrite reserves a new block
    assert used == sorted(set(used))
    assert len(written) <= 7                                     # 60 min in 10-minute blocks (+ the first)
    assert VersionCounter(path).next() > max(used)               # a restart still continues above them
