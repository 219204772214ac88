"""The courier's outbox alone: rows out, journalled until acknowledged, sent again when lost, with a
real Zenoh session on loopback and a real journal in a temporary folder."""

from __future__ import annotations

import dataclasses
import time

import numpy as np
import zenoh

from actor.courier.outbox import Outbox
from actor.courier.publisher import PutFailures
from actor.courier.settings import CourierSettings, preset
from actor.journal import Journal
from actor.ring import RingReader, RingWriter
from protocol import wire
from protocol.keys import RunKeys
from tests.actor.courier_parts import RUN, block_with, decoded, identity, ring_rows, settle
from tests.protocol.test_wire import transitions
from tests.system import received

KEYS = RunKeys(RUN)


def outbox(actor_session, state_dir, settings=CourierSettings(), actor="sim-p-0") -> Outbox:
    return Outbox(identity(state_dir, actor), settings, actor_session, PutFailures(), wire.Rejections(actor))


def test_rows_are_numbered_journalled_published_and_forgotten_once_acknowledged(sessions, tmp_path):
    actor_session, learner = sessions
    subscriber = learner.declare_subscriber(KEYS.transitions("sim-p-0"), zenoh.handlers.FifoChannel(64))
    box = outbox(actor_session, tmp_path, dataclasses.replace(CourierSettings(), batch_rows=100))
    box.episode_base = 7
    settle()
    block = block_with(ring_rows(150, episode=0, end=2), ring_rows(30, episode=1))
    sent = box.take(RingReader(block))
    assert [len(rows) for rows, _ in sent] == [100, 80]                # batch_rows at most
    batches = decoded(received(subscriber, 2), "transitions")
    assert [(b.first_seq, b.count) for b in batches] == [(0, 100), (100, 80)]
    assert set(np.concatenate([b["episode"] for b in batches])) == {7, 8}   # after the journal's episodes
    assert box.figures() == {"rows": 180, "late_steps": 0, "unacked_rows": 180, "next_seq": 180, "sent_batches": 2,
                             "resent_batches": 0}
    learner.put(KEYS.ack("sim-p-0"), wire.encode(wire.Ack("learner-x", "sim-p-0", upto=100)))
    deadline = time.monotonic() + 5
    while box.journal.unacked_rows == 180 and time.monotonic() < deadline:
        box.take_acks()
        time.sleep(0.01)
    assert box.journal.unacked_rows == 80 and [e.first_seq for e in box.journal.entries] == [100]
    box.close()
    box.journal.close()
    again = Journal(tmp_path / "journal")                              # a restart: numbering goes on
    assert again.next_seq == 180 and again.next_episode == 9 and again.unacked_rows == 80


class RefillingReader(RingReader):
    """A ring whose loop writes as many rows again each time the courier takes some (20 times: a
    courier that takes until the ring is empty fails the test instead of hanging)."""

    refills = 20

    def take(self, limit: int) -> np.ndarray:
        rows = super().take(limit)
        if len(rows) and self.refills:
            self.refills -= 1
            RingWriter(self.block).write(ring_rows(len(rows), episode=0))
        return rows


def test_a_loop_that_refills_the_ring_as_fast_as_batches_go_out_does_not_hold_the_courier_in_one_take(sessions, tmp_path):
    actor_session, _ = sessions
    box = outbox(actor_session, tmp_path, dataclasses.replace(CourierSettings(), batch_rows=100))
    reader = RefillingReader(block_with(ring_rows(250)))
    sent = box.take(reader)
    assert [len(rows) for rows, _ in sent] == [100, 100, 50]  # what the ring held when the take began
    assert reader.pending == 250                               # the refill waits for the next tick
    box.close()


def test_an_ack_for_another_actor_or_a_hostile_one_is_refused(sessions, tmp_path):
    actor_session, learner = sessions
    box = outbox(actor_session, tmp_path)
    box.take(RingReader(block_with(ring_rows(10))))
    settle()
    for payload in (b"\xc1garbage", wire.encode(wire.Ack("learner-x", "sim-q-0", upto=10))):
        learner.put(KEYS.ack("sim-p-0"), payload)
        deadline = time.monotonic() + 5
        before = box.rejections.total
        while box.rejections.total == before and time.monotonic() < deadline:
            box.take_acks()
            time.sleep(0.01)
    assert box.rejections.total == 2 and box.journal.unacked_rows == 10
    box.close()
    box.journal.close()


def test_gathering_and_flow_control_decide_when_rows_go(sessions, tmp_path):
    actor_session, _ = sessions
    gathering = dataclasses.replace(preset("sim-p-0", gathers=True), max_unacked_rows=50)
    box = outbox(actor_session, tmp_path, gathering)
    assert (gathering.min_batch_rows, gathering.max_batch_wait_s, gathering.urgent) == (1024, 0.25, False)
    assert not box.due(10)                       # fewer than 1024 rows, and the last batch just went
    assert box.due(1024)
    time.sleep(gathering.max_batch_wait_s)
    assert box.due(10)                           # or once 0.25 s have passed
    box.take(RingReader(block_with(ring_rows(60))))
    assert not box.due(5000)                     # 60 unacknowledged >= 50: the loop's ring fills, it waits
    cart = preset("cart-0", gathers=False)
    assert (cart.min_batch_rows, cart.max_unacked_rows, cart.urgent) == (1, 0, True)   # every tick, never waits
    box.close()
    box.journal.close()


def journal_of(state_dir, batches: int, rows: int) -> None:
    """A journal left by an earlier run: ``batches`` unacknowledged batches of ``rows`` rows."""
    journal = Journal(state_dir / "journal")
    for index in range(batches):
        first = index * rows
        journal.append(wire.encode(transitions(n=rows, actor="sim-p-0", first_seq=first, episode=np.full(rows, index))),
                       first, rows, index)
    journal.close()


def test_the_resend_window_counts_rows_not_bytes(sessions, tmp_path):
    """After a restart the whole journal is due at once; 65,536 rows of it go out (32 sim batches of
    2,048), the rest once those are acknowledged. Counting bytes, the window held ~540 rows: one batch."""
    actor_session, _ = sessions
    journal_of(tmp_path, batches=40, rows=2048)
    box = outbox(actor_session, tmp_path)
    assert box.journal.entries[0].length > CourierSettings().resend_window_rows    # a batch is larger in bytes
    box.resend()
    assert box.resent_batches == 32
    assert sum(e.count for e in box.journal.entries if e.tries) == CourierSettings().resend_window_rows
    box.resend()
    assert box.resent_batches == 32                                                 # the window is full
    box.journal.acknowledge(upto=16 * 2048)
    box.resend()
    assert box.resent_batches == 40                                                 # room again: the rest goes
    box.close()
    box.journal.close()


def test_a_learner_that_appears_gets_everything_unacknowledged_again(sessions, tmp_path):
    actor_session, learner = sessions
    subscriber = learner.declare_subscriber(KEYS.transitions("sim-p-0"), zenoh.handlers.FifoChannel(64))
    box = outbox(actor_session, tmp_path)
    settle()
    box.take(RingReader(block_with(ring_rows(20))))
    box.take(RingReader(block_with(ring_rows(20, episode=1))))
    assert len(received(subscriber, 2)) == 2
    box.resend()
    assert box.resent_batches == 0                                   # just sent, nothing lost yet
    token = learner.liveliness().declare_token(KEYS.alive_learner)
    deadline = time.monotonic() + 5
    while box.resent_batches < 2 and time.monotonic() < deadline:
        box.resend()
        time.sleep(0.05)
    assert box.resent_batches == 2
    assert [b.first_seq for b in decoded(received(subscriber, 2), "transitions")] == [0, 20]
    token.undeclare()
    box.close()
    box.journal.close()


def test_an_unacknowledged_batch_goes_again_after_resend_after_s_then_twice_as_long(sessions, tmp_path):
    """WIRE.md: the first resend after 2 s (``resend_after_s``) without acknowledgement progress,
    then 4, 8, ...; here with resend_after_s 1 s: again at 1 s, then 2 s after that (it was 2 and 4)."""
    actor_session, _ = sessions
    box = outbox(actor_session, tmp_path, dataclasses.replace(CourierSettings(), resend_after_s=1.0))
    box.take(RingReader(block_with(ring_rows(10))))
    sent_at, resent_at = time.monotonic(), []
    while len(resent_at) < 2 and time.monotonic() - sent_at < 8:
        before = box.resent_batches
        box.resend()
        if box.resent_batches > before:
            resent_at.append(time.monotonic() - sent_at)
        time.sleep(0.02)
    assert len(resent_at) == 2, resent_at
    assert 1.0 <= resent_at[0] < 1.6 and 2.0 <= resent_at[1] - resent_at[0] < 2.8, resent_at
    box.close()
    box.journal.close()
