"""Rows out: batching, the journal, publishing, acknowledgements, resends and the resend window.

| step          | what the outbox does                                                                 |
|---------------|--------------------------------------------------------------------------------------|
| gather        | takes the loop's rows once ``min_batch_rows`` are waiting or ``max_batch_wait_s`` has passed, and not while ``max_unacked_rows`` are unacknowledged (flow control; 0: no bound) |
| number, keep  | numbers the rows on from the journal's last, renumbers episodes after the journal's, appends the encoded batch to the journal |
| publish       | puts the batch (DROP: a put never blocks for long; what Zenoh drops stays in the journal) |
| acknowledge   | an ack drops the batches the learner has stored (``Journal.acknowledge``)               |
| resend        | every ``resend_every_s``: a batch the learner has overtaken at once, one unacknowledged for ``resend_after_s`` while the learner acknowledges nothing new (doubling up to ``resend_max_s``), everything when a learner (re)appears |
| window        | a resend waits while ``resend_window_rows`` rows are in flight (sent within ``resend_after_s``, unacknowledged) |

A message that fails validation (a hostile ack) is counted and dropped (``wire.Rejections``).
"""

from __future__ import annotations

import time

import numpy as np
import zenoh

from actor.courier.publisher import Publisher, PutFailures, undeclare
from actor.courier.settings import CourierIdentity, CourierSettings
from actor.journal import Journal
from actor.ring import RingReader
from protocol import wire
from protocol.keys import RunKeys, actor_source


class Outbox:
    """One actor's transitions on their way to the learner, journalled until acknowledged."""

    def __init__(self, identity: CourierIdentity, settings: CourierSettings, session: zenoh.Session,
                 failures: PutFailures, rejections: wire.Rejections):
        self.identity, self.settings, self.rejections = identity, settings, rejections
        self.source = actor_source(identity.actor)
        self.journal = Journal(identity.state_dir / "journal")
        self.episode_base = 0
        """What the loop's episode 0 is numbered on the wire (the courier sets it from the journal)."""
        self.sent_batches = self.resent_batches = self.rows = self.late_steps = 0
        keys, actor = RunKeys(identity.run), identity.actor
        priority = zenoh.Priority.INTERACTIVE_HIGH if settings.urgent else zenoh.Priority.DATA_LOW
        self.publisher = Publisher(session, keys.transitions(actor), actor, failures, priority)
        self._sub_ack = session.declare_subscriber(keys.ack(actor), zenoh.handlers.RingChannel(1))
        self._learners = session.liveliness().declare_subscriber(keys.alive_learner, zenoh.handlers.FifoChannel(64),
                                                                 history=True)
        self._ack_progress_at = self._last_batch_at = self._last_resend = time.monotonic()
        self._acked_seen = 0

    # -- rows out --------------------------------------------------------------------------

    def due(self, pending: int) -> bool:
        """Whether it is time to take ``pending`` rows from the ring (module doc: gather, flow control)."""
        s = self.settings
        if s.max_unacked_rows and self.journal.unacked_rows >= s.max_unacked_rows:
            return False
        return pending >= s.min_batch_rows or time.monotonic() - self._last_batch_at >= s.max_batch_wait_s

    def take(self, reader: RingReader) -> list[tuple[np.ndarray, wire.Transitions]]:
        """Send what the ring held when called, in batches of ``batch_rows`` at most; the rows and batches
        sent. Rows written meanwhile wait for the next tick: a loop that refills the ring as fast as
        batches go out would otherwise keep the courier from its heartbeat and the snapshots."""
        self._last_batch_at = time.monotonic()
        sent = []
        left = reader.pending
        while left > 0:
            rows = reader.take(min(self.settings.batch_rows, left))
            if len(rows) == 0:
                break
            left -= len(rows)
            sent.append((rows, self.send(rows)))
        return sent

    def send(self, rows: np.ndarray) -> wire.Transitions:
        """Number, journal and publish one batch of ring rows."""
        first_seq = self.journal.next_seq
        episodes = rows["episode"] + self.episode_base
        arrays = {name: rows[name] for name in wire.TRANSITION_ARRAYS if name != "episode"}
        arrays["episode"] = episodes
        batch = wire.Transitions(self.identity.actor, self.source, self.identity.simulator, first_seq, arrays)
        payload = wire.encode(batch)
        entry = self.journal.append(payload, first_seq, len(rows), int(episodes.max()))
        self.publisher.put(payload)
        entry.sent_at, entry.tries = time.monotonic(), 0  # the first resend after resend_after_s, then twice as long
        self.sent_batches += 1
        self.rows += len(rows)
        self.late_steps += int(rows["late"].sum())
        return batch

    # -- acknowledgements and resends ------------------------------------------------------

    def take_acks(self) -> None:
        sample = self._sub_ack.try_recv()
        if sample is None:
            return
        key = str(sample.key_expr)
        ack = self.rejections.decode(sample.payload.to_bytes(), key, expect="ack")
        if ack is None:
            return
        if ack.actor != self.identity.actor:
            self.rejections.note(wire.InvalidFieldError(f"ack for '{ack.actor}' on this actor's key"), key)
            return
        if self.journal.acknowledge(ack.upto, ack.ranges) or ack.upto > self._acked_seen:
            self._ack_progress_at = time.monotonic()
        self._acked_seen = max(self._acked_seen, ack.upto)

    def maybe_resend(self, now: float) -> None:
        """A scan of the journal every ``resend_every_s``, not every tick."""
        if now - self._last_resend >= self.settings.resend_every_s:
            self.resend()
            self._last_resend = now

    def resend(self) -> None:
        while True:  # a learner that (re)appeared gets everything unacknowledged at once
            sample = self._learners.try_recv()
            if sample is None:
                break
            if sample.kind == zenoh.SampleKind.PUT:
                for entry in self.journal.entries:
                    entry.sent_at, entry.tries = 0.0, 0
        s, now = self.settings, time.monotonic()
        stalled = now - self._ack_progress_at > s.resend_after_s
        in_flight = sum(e.count for e in self.journal.entries if now - e.sent_at < s.resend_after_s)  # rows
        budget = s.resend_window_rows - in_flight
        for entry in self.journal.entries:  # oldest first
            if budget <= 0:
                break
            overtaken = entry.end_seq <= self.journal.highest_stored and now - entry.sent_at > s.resend_after_s / 4
            due = stalled and now - entry.sent_at > min(s.resend_after_s * 2 ** entry.tries, s.resend_max_s)
            if not (overtaken or due or entry.sent_at == 0.0):
                continue
            self.publisher.put(self.journal.read(entry))
            entry.sent_at = now
            entry.tries += 1
            budget -= entry.count
            self.resent_batches += 1

    # -- figures and the end ---------------------------------------------------------------

    def figures(self) -> dict[str, float]:
        return {"rows": self.rows, "late_steps": self.late_steps, "unacked_rows": self.journal.unacked_rows,
                "next_seq": self.journal.next_seq, "sent_batches": self.sent_batches,
                "resent_batches": self.resent_batches}

    def close(self) -> None:
        """Undeclare its Zenoh entities (the courier closes the journal once its sync thread has stopped)."""
        undeclare(self._learners, self._sub_ack)
        self.publisher.undeclare()
