"""The courier itself: its parts composed, and the tick that drives them.

Every tick (``tick_s``: 10 ms, a free-running simulator's 50 ms, ``actor.courier.settings``):

| order | part                       | what happens                                                   |
|-------|----------------------------|----------------------------------------------------------------|
| 1     | ``Heartbeat.note_switch``  | sample the loop's last snapshot switch (its latency)           |
| 2     | ``Outbox.take``            | rows from the ring: numbered, journalled, published; then followed by ``EpisodeBook`` (and the cart's by ``Heartbeat``, ``TelemetryLog``); episodes the loop aborted end |
| 3     | ``SnapshotIntake.take``    | a newer valid snapshot into the loop's slot                     |
| 4     | ``Outbox.take_acks``       | the journal forgets what the learner has stored                  |
| 5     | ``Outbox.maybe_resend``    | every ``resend_every_s``                                         |
| 6     | sync                       | every ``sync_every_s``, beside the tick: the journal's fsync and the snapshot version file (a busy disk must not delay sending) |
| 7     | ``Heartbeat.publish``      | every ``status_every_s``                                         |
| 8     | ``TelemetryLog.log``       | every ``telemetry_every_s``                                      |

``run`` ticks until told to stop and the loop has stopped, then ``drain``s (what is left in the
ring goes out; the learner gets ``drain_seconds`` to acknowledge it) and closes. Nothing here
can stop the loop: it only reads the ring and fills the slot.
"""

from __future__ import annotations

import os
import threading
import time
from typing import Callable

import zenoh

from actor.courier.episodes import EpisodeBook
from actor.courier.launch import CourierLaunch
from actor.courier.models import ModelIntake, ModelSink
from actor.courier.outbox import Outbox
from actor.courier.publisher import Publisher, PutFailures, undeclare
from actor.courier.settings import CourierIdentity, CourierSettings
from actor.courier.snapshots import SnapshotIntake
from actor.courier.status import Heartbeat, TelemetryLog
from actor.ring import ABORTED, EPISODE_BASE, LOOP_PID, STOPPED, PolicySlot, RingReader, SharedBlock
from protocol import transport, wire
from protocol.keys import RunKeys
from protocol.task import TaskSettings
from protocol.telemetry import Telemetry


class Courier:
    """One actor's network side."""

    def __init__(self, identity: CourierIdentity, settings: CourierSettings, block: SharedBlock, session: zenoh.Session,
                 telemetry: Telemetry | None = None, task: TaskSettings = TaskSettings(),
                 model_sink: ModelSink | None = None):
        self.identity, self.settings, self.block = identity, settings, block
        actor, keys = identity.actor, RunKeys(identity.run)
        self.reader = RingReader(block)
        self.rejections = wire.Rejections(f"actor {actor}")
        self.failures = PutFailures()
        self.outbox = Outbox(identity, settings, session, self.failures, self.rejections)
        if block.header[EPISODE_BASE] == 0:  # a fresh loop: its episode 0 follows the journal's last
            block.header[EPISODE_BASE] = self.outbox.journal.next_episode + 1
        self.outbox.episode_base = int(block.header[EPISODE_BASE]) - 1
        self.episodes = EpisodeBook(actor, self.outbox.episode_base,
                                    Publisher(session, keys.episodes(actor), actor, self.failures), task)
        self.snapshots = SnapshotIntake(identity, session, PolicySlot(block), self.rejections)
        self.models = None if model_sink is None else ModelIntake(identity.run, session, model_sink, self.rejections)
        parts = [self.outbox.figures, self.episodes.figures, self.snapshots.figures, self._counts]
        self.heartbeat = Heartbeat(actor, identity.simulator, block,
                                   Publisher(session, keys.actor_status(actor), actor, self.failures),
                                   parts + ([self.models.figures] if self.models is not None else []))
        self.telemetry = TelemetryLog(actor, telemetry or Telemetry(identity.run))
        self._token = session.liveliness().declare_token(keys.alive_actor(actor))
        self._sync = SyncThread([self.outbox.journal.sync, self.snapshots.persist])
        now = time.monotonic()
        self._last_sync = self._last_status = self._last_telemetry = now

    def _counts(self) -> dict[str, float]:
        return {"put_errors": self.failures.count, "refused_messages": self.rejections.total}

    # -- the tick --------------------------------------------------------------------------

    def tick(self) -> None:
        self.heartbeat.note_switch()
        self._take_rows()
        self.snapshots.take()
        if self.models is not None:
            self.models.take()
        self.outbox.take_acks()
        now = time.monotonic()
        self.outbox.maybe_resend(now)
        if now - self._last_sync >= self.settings.sync_every_s and self._sync.request():
            self._last_sync = now
        if now - self._last_status >= self.settings.status_every_s:
            self.heartbeat.publish()
            self._last_status = now
        if now - self._last_telemetry >= self.settings.telemetry_every_s:
            self._log_telemetry()
            self._last_telemetry = now

    def _take_rows(self, flush: bool = False) -> None:
        if not (flush or self.outbox.due(self.reader.pending)):
            return
        real = self.outbox.source == "real"
        for rows, batch in self.outbox.take(self.reader):
            self.episodes.follow(rows, batch.first_seq)
            if real:
                self.heartbeat.note_replies(rows)
                self.telemetry.note_batch(rows, batch.seqs)
        self.episodes.close_aborted(int(self.block.header[ABORTED]))

    def _log_telemetry(self) -> None:
        self.telemetry.log(self.episodes.take_log(), self.outbox.late_steps, self.episodes.episodes)

    def status_values(self) -> dict[str, float]:
        return self.heartbeat.values()

    def run(self, should_stop: Callable[[], bool]) -> None:
        """Tick until told to stop and the loop has stopped, then drain and close."""
        try:
            while not (should_stop() and (self.block.header[STOPPED] or not alive(int(self.block.header[LOOP_PID])))):
                began = time.monotonic()
                self.tick()
                rest = self.settings.tick_s - (time.monotonic() - began)
                if rest > 0:
                    time.sleep(rest)
            self.drain()
        finally:
            self.close()

    def drain(self) -> None:
        """Send what is left in the ring and wait a little for its acknowledgement."""
        deadline = time.monotonic() + self.settings.drain_seconds
        while self.reader.pending:
            self._take_rows(flush=True)
        self.episodes.close_aborted(int(self.block.header[ABORTED]))
        journal = self.outbox.journal
        journal.sync()
        self.heartbeat.publish()
        last_status = time.monotonic()
        while journal.entries and time.monotonic() < deadline:
            self.outbox.take_acks()
            self.outbox.resend()
            if time.monotonic() - last_status >= self.settings.status_every_s:
                self.heartbeat.publish()  # so that a watcher sees the backlog go down
                last_status = time.monotonic()
            time.sleep(self.settings.tick_s)
        self.heartbeat.publish()
        self._log_telemetry()

    def close(self) -> None:
        self._sync.stop()
        self.snapshots.persist()
        self.outbox.journal.close()
        self.telemetry.close()
        undeclare(self._token)
        self.outbox.close()
        self.snapshots.close()
        if self.models is not None:
            self.models.close()
        self.heartbeat.publisher.undeclare()
        self.episodes.publisher.undeclare()


class SyncThread:
    """Runs ``jobs`` (fsyncs) on a thread of their own when asked, one round at a time."""

    def __init__(self, jobs: list[Callable[[], None]]):
        self.jobs = jobs
        self._asked = threading.Event()
        self._closing = threading.Event()
        self._thread = threading.Thread(target=self._run, name="journal-sync", daemon=True)
        self._thread.start()

    def request(self) -> bool:
        """Ask for a round; False while the last one is still running (ask again later)."""
        if self._asked.is_set():
            return False
        self._asked.set()
        return True

    def _run(self) -> None:
        while not self._closing.is_set():
            if self._asked.wait(0.2):
                for job in self.jobs:
                    job()
                self._asked.clear()

    def stop(self) -> None:
        self._closing.set()
        self._thread.join(timeout=5)


def alive(pid: int) -> bool:
    """Whether process ``pid`` exists (the loop a courier serves)."""
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_courier(block: SharedBlock, launch: CourierLaunch, should_stop: Callable[[], bool],
                model_sink: ModelSink | None = None) -> None:
    """Open the session and telemetry ``launch`` names, then run a Courier until told to stop
    (``model_sink``: a sim actor that runs the learner's model of the cart)."""
    identity = launch.identity
    telemetry = Telemetry(identity.run, launch.rerun_save, launch.rerun_connect)
    config = transport.config_from_options(launch.network)
    with transport.open_session(config, f"session of {identity.actor}", should_stop=should_stop) as session:
        Courier(identity, launch.settings, block, session, telemetry, model_sink=model_sink).run(should_stop)
