"""The courier composed: a loop's rows out through the tick, acknowledged, drained at the stop; the
episode numbering follows the journal's across restarts. Real Zenoh on loopback, real journal files."""

from __future__ import annotations

import dataclasses
import os
import threading
import time

import zenoh

from actor.courier import Courier, CourierSettings
from actor.ring import ABORTED, EPISODE_BASE, LOOP_PID, STOPPED, RingWriter
from protocol import wire
from protocol.keys import RunKeys
from tests.actor.courier_parts import RUN, block_with, decoded, identity, ring_rows, settle
from tests.system import received

KEYS = RunKeys(RUN)


def acknowledging(learner: zenoh.Session, actor: str):
    """A learner's stand-in: acknowledges every batch it receives."""
    def ack(sample: zenoh.Sample) -> None:
        batch = wire.decode(sample.payload.to_bytes(), expect="transitions")
        learner.put(KEYS.ack(actor), wire.encode(wire.Ack("learner-x", actor, upto=batch.first_seq + batch.count)))

    return learner.declare_subscriber(KEYS.transitions(actor), ack)


def test_a_tick_sends_the_loop_s_rows_and_the_run_drains_them_at_the_stop(sessions, tmp_path):
    actor_session, learner = sessions
    statuses = learner.declare_subscriber(KEYS.actor_status("sim-p-0"), zenoh.handlers.FifoChannel(64))
    episodes = learner.declare_subscriber(KEYS.episodes("sim-p-0"), zenoh.handlers.FifoChannel(64))
    acks = acknowledging(learner, "sim-p-0")
    block = block_with(ring_rows(250, episode=0, end=wire.END_CODES["time_limit"]), ring_rows(20, episode=1))
    block.header[LOOP_PID] = os.getpid()
    settings = dataclasses.replace(CourierSettings(), status_every_s=0.2)
    courier = Courier(identity(tmp_path), settings, block, actor_session)
    assert courier.outbox.episode_base == 0 and block.header[EPISODE_BASE] == 1
    settle()
    courier.tick()
    (episode,) = decoded(received(episodes, 1), "episode")
    assert (episode.episode, episode.steps, episode.end) == (0, 250, "time_limit")
    RingWriter(block).write(ring_rows(30, episode=1))      # the loop goes on, then stops mid-episode
    RingWriter(block).abort_below(2)
    stop = threading.Event()
    runner = threading.Thread(target=courier.run, args=(stop.is_set,))
    runner.start()
    time.sleep(0.3)
    stop.set()
    time.sleep(0.2)
    assert runner.is_alive()                                # told to stop, but the loop has not: it goes on
    block.header[STOPPED] = 1
    runner.join(10)
    assert not runner.is_alive()
    (aborted,) = decoded(received(episodes, 1), "episode")
    assert (aborted.episode, aborted.steps, aborted.end) == (1, 50, "aborted")
    last = decoded(received(statuses, 64, timeout_s=1), "status")[-1].values
    assert last["next_seq"] == 300 and last["unacked_rows"] == 0 and last["episodes"] == 1
    acks.undeclare()
    again = block_with(ring_rows(5))                        # a fresh loop after a restart
    courier = Courier(identity(tmp_path), settings, again, actor_session)
    assert again.header[EPISODE_BASE] == 3 and courier.outbox.episode_base == 2   # after the journal's episode 1
    assert courier.outbox.journal.next_seq == 300
    courier.close()


def test_the_courier_stops_when_its_loop_process_is_gone(sessions, tmp_path):
    actor_session, _ = sessions
    block = block_with(ring_rows(3))
    block.header[LOOP_PID] = 2 ** 22 + 12345                # no such process
    settings = dataclasses.replace(CourierSettings(), drain_seconds=0.2)
    courier = Courier(identity(tmp_path), settings, block, actor_session)
    began = time.monotonic()
    courier.run(lambda: True)                               # drains (nobody acknowledges) and closes
    assert time.monotonic() - began < 5 and block.header[ABORTED] == 0
    assert courier.outbox.journal.unacked_rows == 3         # kept for the next start
