"""The fault soak's hostile messages, and what became of each at every receiver (a helper of
``chaos.py``, not a benchmark of its own).

They go out from a session of their own that subscribes to nothing (Zenoh delivers a session's
puts to its own subscribers: sent from the watcher's, the watcher's refusals were counted among
the receivers'). One kind of message at a time goes on every key, then the probe waits for every
receiver's next heartbeat and reads what its counters say happened to it:

| outcome              | how it is read                                                                  |
|----------------------|---------------------------------------------------------------------------------|
| refused              | the receiver's ``refused_messages`` grew (and an actor's ``stale_snapshots``: a replay) |
| acted on             | an actor's ``snapshot_in_use`` became a hostile snapshot's version                |
| overwritten unread   | the rest, at a latest-wins receiver (an actor's snapshot and ack subscribers): the learner's next message took its place before it was read |
| unaccounted          | the rest at a receiver that reads every message (the learner's intake): should be 0 |
| not running          | the receiver restarted or sent no heartbeat meanwhile (a fault): not judged       |

Receivers: the learner (every actor's transitions key), each actor (the snapshot key, its ack
key). Messages on the episode and status keys reach no receiver but watchers, and are counted as
sent only. Rows stored beyond what the actors sent are counted as acted on by ``chaos.py``.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import zenoh

from protocol import wire
from protocol.keys import RunKeys
from tests.protocol.test_wire import pack_snapshot, raw, snapshot, transitions

HOSTILE_VERSION = 2**62
OLD_VERSION = 5
KINDS = ("random_bytes", "truncated", "unknown_version", "wrong_type", "nan_weights", "infinite_values", "wrong_shape",
         "short_arrays", "huge", "valid_unsigned_snapshot", "replayed_old_snapshot")
LATEST_WINS = ("snapshot", "ack")


def payload(kind: str, rng: np.random.Generator, old_signed: bytes) -> bytes:
    """One bad message of ``kind`` (made fresh each time)."""
    good = raw(snapshot(version=HOSTILE_VERSION))
    if kind == "random_bytes":
        return rng.bytes(int(rng.integers(1, 400)))
    if kind == "truncated":
        return wire.encode(snapshot(version=HOSTILE_VERSION))[: int(rng.integers(5, 200))]
    if kind == "unknown_version":
        return pack_snapshot(good, schema=99)
    if kind == "wrong_type":
        return pack_snapshot(dict(good, version="latest"))
    if kind == "nan_weights":
        return pack_snapshot(dict(good, layers=[dict(good["layers"][0], weight=np.full(32, np.nan, "<f4").tobytes()),
                                                *good["layers"][1:]]))
    if kind == "infinite_values":
        return pack_snapshot(dict(good, input_scale=[float("inf")] * 3))
    if kind == "wrong_shape":
        return pack_snapshot(dict(good, layers=good["layers"][:1]))
    if kind == "short_arrays":
        return msgpack.packb(dict(msgpack.unpackb(wire.encode(transitions(n=4, actor="sim-chaos-0"))), count=60_000))
    if kind == "huge":
        return b"\x81" + b"\x00" * (wire.MAX_MESSAGE_BYTES + 1)
    if kind == "valid_unsigned_snapshot":
        return wire.encode(snapshot(version=HOSTILE_VERSION))
    assert kind == "replayed_old_snapshot"
    return old_signed


class HostileProbe:
    """Sends each kind in turn on every key (``huge`` on one key per round) and tallies outcomes."""

    def __init__(self, session: zenoh.Session, run: str, actors: list[str], old_signed: bytes, settle_s: float = 1.0):
        self.session, self.actors, self.old_signed, self.settle_s = session, actors, old_signed, settle_s
        keys = RunKeys(run)
        self.keys: list[tuple[str, str, str | None]] = [(keys.snapshot, "snapshot", None),
                                                         (keys.learner_status, "status", None)]
        for actor in actors:
            self.keys += [(keys.transitions(actor), "transitions", actor), (keys.episodes(actor), "episodes", actor),
                          (keys.actor_status(actor), "status", actor), (keys.ack(actor), "ack", actor)]
        self.rng = np.random.default_rng(0)
        self.sent = 0
        self.rounds = 0
        self.table = {kind: {"sent": 0, "receivers": {}} for kind in KINDS}
        self._next = 0
        self._pending: dict | None = None

    def _receivers(self, key_kind: str, actor: str | None) -> list[tuple[str, str]]:
        """(receiver, how it reads) for a key: 'fifo' reads every message, 'latest' keeps the newest."""
        if key_kind == "transitions":
            return [("learner", "fifo")]
        if key_kind == "snapshot":
            return [(a, "latest") for a in self.actors]
        if key_kind == "ack":
            return [(actor, "latest")]
        return []

    def step(self, watcher) -> None:
        """Send the next kind, or judge the one in flight once every receiver has spoken since."""
        watcher.poll()
        if self._pending is None:
            if self._learner_past_old_version(watcher):
                self._send(watcher)
        elif all(watcher.heard.get(r, 0.0) > self._pending["at"] + self.settle_s for r in self._pending["expected"]):
            self._judge(watcher)

    def _learner_past_old_version(self, watcher) -> bool:
        """Whether every actor uses a snapshot newer than the replayed one's version. A fresh learner
        numbers its snapshots from 1: before it is past OLD_VERSION, its own snapshot of that version
        would be read as the replay acted on (a fit slow to start made 15 such in one run)."""
        return all(max(watcher.in_use.get(actor, []), default=0) > OLD_VERSION for actor in self.actors)

    def interrupt(self) -> None:
        """A fault begins: what is in flight is not judged (its receivers may restart)."""
        self._pending = None

    def _figures(self, watcher, receiver: str) -> tuple[float, float, list[int]]:
        values = watcher.status.get(receiver, {})
        return (values.get("refused_messages", 0.0), values.get("stale_snapshots", 0.0),
                list(watcher.in_use.get(receiver, [])))

    def _send(self, watcher) -> None:
        kind = KINDS[self._next]
        huge_key = self.rounds % len(self.keys)
        expected: dict[str, list] = {}
        for index, (key, key_kind, actor) in enumerate(self.keys):
            if kind == "huge" and index != huge_key:
                continue
            self.session.put(key, payload(kind, self.rng, self.old_signed))
            self.sent += 1
            self.table[kind]["sent"] += 1
            for receiver, reads in self._receivers(key_kind, actor):
                expected.setdefault(receiver, [0, reads])[0] += 1
        baseline = {r: self._figures(watcher, r) for r in expected}
        self._pending = {"kind": kind, "at": time.monotonic(), "expected": expected, "baseline": baseline}

    def _judge(self, watcher) -> None:
        pending, self._pending = self._pending, None
        for receiver, (count, reads) in pending["expected"].items():
            refused0, stale0, in_use0 = pending["baseline"][receiver]
            refused1, stale1, in_use1 = self._figures(watcher, receiver)
            tally = self.table[pending["kind"]]["receivers"].setdefault(
                receiver, {"delivered": 0, "refused": 0, "acted_on": 0, "overwritten_unread": 0, "unaccounted": 0,
                           "not_running": 0})
            tally["delivered"] += count
            if refused1 < refused0 or stale1 < stale0:       # it restarted meanwhile: its counters began again
                tally["not_running"] += count
                continue
            refused = min(int(refused1 - refused0 + stale1 - stale0), count)
            acted = min(sum(1 for v in in_use1[len(in_use0):] if v in (HOSTILE_VERSION, OLD_VERSION)), count - refused)
            rest = count - refused - acted
            tally["refused"] += refused
            tally["acted_on"] += acted
            tally["overwritten_unread" if reads == "latest" else "unaccounted"] += rest
        self._next = (self._next + 1) % len(KINDS)
        if self._next == 0:
            self.rounds += 1

    def totals(self) -> dict[str, int]:
        totals = {"refused": 0, "acted_on": 0, "overwritten_unread": 0, "unaccounted": 0, "not_running": 0}
        for entry in self.table.values():
            for tally in entry["receivers"].values():
                for name in totals:
                    totals[name] += tally[name]
        return totals
