"""The courier: everything an actor does on the network, on the far side of the ring from its loop.

Every tick (10 ms) it takes the rows the loop wrote, numbers them, appends the batch to the
journal and publishes it; sends episode summaries and a heartbeat; takes acknowledgements
(the journal forgets what they cover); resends what stays unacknowledged for a while, or at
once when a learner appears; and puts each newer valid snapshot into the loop's slot. A
message that fails validation is counted, logged and dropped; nothing here can stop the loop.

Publishing uses congestion control DROP (a put never blocks for long); what Zenoh drops, or
loses while a peer reconnects, stays in the journal until acknowledged, and is sent again.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import zenoh

from actor.journal import Journal
from actor.ring import (
    ABORTED,
    EPISODE_BASE,
    IN_USE,
    LOOP_PID,
    OVERRUNS,
    REFUSED,
    STOPPED,
    SWITCH_LATENCY_US,
    SWITCHES,
    PolicySlot,
    RingReader,
    SharedBlock,
)
from protocol import wire
from protocol.keys import RunKeys, actor_source
from protocol.recordlog import atomic_write
from protocol.signing import SnapshotVerifier
from protocol.task import TaskSettings, is_goal
from protocol.telemetry import Telemetry

log = logging.getLogger(__name__)

CART_SIGNALS = {"position": ("next_state", 0), "velocity": ("next_state", 1), "voltage": ("next_state", 2),
                "action": ("action", None), "cost": ("cost", None), "step_period_ms": ("period_ms", None),
                "reply_ms": ("reply_ms", None), "device_reply_ms": ("device_reply_ms", None),
                "snapshot_version": ("policy_version", None)}
"""Rerun entity under actor/<id>/ -> ring column (and index) for the hardware actor."""


SIMULATOR_FLOW = {"max_unacked_rows": 200_000}
"""Simulators run no further ahead of the learner than 200k unacknowledged rows (CourierSettings)."""
GATHERED_BATCHES = {"min_batch_rows": 1024, "max_batch_wait_s": 0.25, "urgent": False}
"""How simulators that are not paced at 50 Hz send: large batches (a paced one, like the cart, sends every tick)."""


@dataclass(frozen=True)
class CourierSettings:
    """Where an actor's courier sends, and how often it does what."""

    run: str
    actor: str
    simulator: str
    state_dir: Path
    """The journal lives here (one directory per actor id; keep it to keep the numbering)."""
    tick_s: float = 0.01
    batch_rows: int = 2048
    """Transitions per message at most."""
    min_batch_rows: int = 1
    """Rows gathered before a batch goes out, unless ``max_batch_wait_s`` has passed since the last
    one. The hardware actor sends every tick (1, 0 s: latency matters); free-running simulators
    gather (a message costs the learner about as much as a thousand rows in it)."""
    max_batch_wait_s: float = 0.0
    urgent: bool = True
    """Send transitions at Zenoh priority INTERACTIVE_HIGH, which the learner takes before the rest
    (the cart, and actors paced at 50 Hz); gathering simulators send at DATA_LOW."""
    max_unacked_rows: int = 0
    """Take no more rows from the loop while this many are unacknowledged (0: no bound, the
    hardware actor: its loop never waits). A simulator then waits on its full ring, so that it
    produces no faster than the learner stores: flow control, as a rate limiter would."""
    resend_after_s: float = 2.0
    """Send a batch again when it is unacknowledged this long and the learner has acknowledged
    nothing new meanwhile (a slow learner is not flooded); each further resend waits twice as
    long, up to ``resend_max_s``. A batch the learner has overtaken (it holds later ones) was
    lost on the way and goes again at once, as does everything when a learner (re)appears."""
    resend_max_s: float = 30.0
    resend_every_s: float = 0.1
    """How often the journal is scanned for batches to send again."""
    resend_window_rows: int = 65_536
    """Rows sent in the last ``resend_after_s`` and not yet acknowledged, at most, before a resend
    waits: resending keeps pace with what the learner takes in (as TCP's window does) instead of
    flooding it after an outage."""
    sync_every_s: float = 0.5
    status_every_s: float = 1.0
    telemetry_every_s: float = 0.25
    drain_timeout_s: float = 3.0
    """At shutdown, wait this long for the last acknowledgements."""
    verify_key: str | None = None
    """The learner's public key: act only on snapshots it signed (``protocol.signing``)."""


@dataclass
class _OpenEpisode:
    first_seq: int
    start_actual: float
    start_requested: float
    epsilon: float
    steps: int = 0
    cost: float = 0.0
    policy_version: int = 0


@dataclass
class CourierCounters:
    sent_batches: int = 0
    resent_batches: int = 0
    put_errors: int = 0
    episodes: int = 0
    successes: int = 0
    rows: int = 0
    late_steps: int = 0
    snapshots_forwarded: int = 0
    forged_snapshots: int = 0
    stale_snapshots: int = 0
    extra: dict[str, float] = field(default_factory=dict)


class Courier:
    """One actor's network side."""

    def __init__(self, settings: CourierSettings, block: SharedBlock, session: zenoh.Session,
                 telemetry: Telemetry | None = None, task: TaskSettings = TaskSettings()):
        self.settings, self.block, self.session, self.task = settings, block, session, task
        self.telemetry = telemetry or Telemetry(settings.run)
        self.keys = RunKeys(settings.run)
        self.source = actor_source(settings.actor)
        self.reader = RingReader(block)
        self.slot = PolicySlot(block)
        self.journal = Journal(Path(settings.state_dir) / "journal")
        if block.header[EPISODE_BASE] == 0:  # a fresh loop: its episode 0 follows the journal's last
            block.header[EPISODE_BASE] = self.journal.next_episode + 1
        self.episode_base = int(block.header[EPISODE_BASE]) - 1
        self.rejections = wire.Rejections(f"actor {settings.actor}")
        self.counters = CourierCounters()
        self._open: dict[int, _OpenEpisode] = {}
        self._aborted_seen = 0
        self.verifier = SnapshotVerifier(settings.verify_key, settings.run) if settings.verify_key else None
        self._version_file = Path(settings.state_dir) / "snapshot_version.json"
        self._best_version = self._read_best_version()  # a replay of an older one is refused after a restart too
        self._best_written = self._best_version
        self._telemetry_rows: list[np.ndarray] = []
        self._reply_ms: deque[float] = deque(maxlen=3000)  # the loop's own view of its recent replies
        self._switch_ms: deque[tuple[float, float]] = deque(maxlen=5000)  # (when, snapshot made -> used)
        self._switches_seen = 0
        self._ack_progress_at = self._last_batch_at = time.monotonic()
        self._acked_seen = 0
        self._syncing = threading.Event()
        self._closing = threading.Event()
        self._syncer = threading.Thread(target=self._sync_loop, name="journal-sync", daemon=True)
        self._syncer.start()
        self._episode_log: list[tuple[int, float, float]] = []
        now = time.monotonic()
        self._last_sync = self._last_status = self._last_telemetry = self._last_resend = now
        key = settings.actor
        drop = zenoh.CongestionControl.DROP
        priority = zenoh.Priority.INTERACTIVE_HIGH if settings.urgent else zenoh.Priority.DATA_LOW
        self._pub_transitions = session.declare_publisher(self.keys.transitions(key), congestion_control=drop,
                                                          priority=priority)
        self._pub_episodes = session.declare_publisher(self.keys.episodes(key), congestion_control=drop)
        self._pub_status = session.declare_publisher(self.keys.actor_status(key), congestion_control=drop)
        self._sub_snapshot = session.declare_subscriber(self.keys.snapshot, zenoh.handlers.RingChannel(1))
        self._sub_ack = session.declare_subscriber(self.keys.ack(key), zenoh.handlers.RingChannel(1))
        self._learners = session.liveliness().declare_subscriber(self.keys.alive_learner, zenoh.handlers.FifoChannel(64),
                                                                 history=True)
        self._token = session.liveliness().declare_token(self.keys.alive_actor(key))
        self._initial = session.get(self.keys.snapshot, zenoh.handlers.FifoChannel(4), timeout=2.0)

    # -- the tick --------------------------------------------------------------------------

    def tick(self) -> None:
        switches = int(self.block.header[SWITCHES])
        if switches != self._switches_seen:  # sampled: at most one per tick when snapshots come faster
            self._switches_seen = switches
            self._switch_ms.append((time.monotonic(), self.block.header[SWITCH_LATENCY_US] / 1e3))
        self._take_rows()
        self._take_snapshots()
        self._take_acks()
        now = time.monotonic()
        if now - self._last_resend >= self.settings.resend_every_s:  # a scan of the journal: not every tick
            self._resend()
            self._last_resend = now
        if now - self._last_sync >= self.settings.sync_every_s and not self._syncing.is_set():
            self._syncing.set()  # the fsync runs beside the tick: a busy disk must not delay sending
            self._last_sync = now
        if now - self._last_status >= self.settings.status_every_s:
            self._publish_status()
            self._last_status = now
        if now - self._last_telemetry >= self.settings.telemetry_every_s:
            self._log_telemetry()
            self._last_telemetry = now

    def run(self, should_stop: Callable[[], bool]) -> None:
        """Tick until told to stop and the loop has stopped, then drain and close."""
        try:
            while not (should_stop() and (self.block.header[STOPPED] or not _alive(int(self.block.header[LOOP_PID])))):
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
        deadline = time.monotonic() + self.settings.drain_timeout_s
        while self.reader.pending:
            self._take_rows(flush=True)
        self._close_aborted()
        self.journal.sync()
        self._publish_status()
        last_status = time.monotonic()
        while self.journal.entries and time.monotonic() < deadline:
            self._take_acks()
            self._resend()
            if time.monotonic() - last_status >= self.settings.status_every_s:
                self._publish_status()  # so that a watcher sees the backlog go down
                last_status = time.monotonic()
            time.sleep(self.settings.tick_s)
        self._publish_status()
        self._log_telemetry()

    def _sync_loop(self) -> None:
        while not self._closing.is_set():
            if self._syncing.wait(0.2):
                self.journal.sync()
                self._write_best_version()
                self._syncing.clear()

    def close(self) -> None:
        self._closing.set()
        self._syncer.join(timeout=5)
        self._write_best_version()
        self.journal.close()
        self.telemetry.close()
        for entity in (self._token, self._learners, self._sub_ack, self._sub_snapshot, self._pub_status,
                       self._pub_episodes, self._pub_transitions):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass

    # -- transitions out -------------------------------------------------------------------

    def _take_rows(self, flush: bool = False) -> None:
        s = self.settings
        if not flush:
            if s.max_unacked_rows and self.journal.unacked_rows >= s.max_unacked_rows:
                return
            if self.reader.pending < s.min_batch_rows and time.monotonic() - self._last_batch_at < s.max_batch_wait_s:
                return
        self._last_batch_at = time.monotonic()
        while True:
            rows = self.reader.take(self.settings.batch_rows)
            if len(rows) == 0:
                break
            self._send_rows(rows)
            if len(rows) < self.settings.batch_rows:
                break
        self._close_aborted()

    def _send_rows(self, rows: np.ndarray) -> None:
        first_seq = self.journal.next_seq
        episodes = rows["episode"] + self.episode_base
        arrays = {name: rows[name] for name in wire.TRANSITION_ARRAYS if name != "episode"}
        arrays["episode"] = episodes
        batch = wire.Transitions(self.settings.actor, self.source, self.settings.simulator, first_seq, arrays)
        payload = wire.encode(batch)
        entry = self.journal.append(payload, first_seq, len(rows), int(episodes.max()))
        self._put(self._pub_transitions, payload)
        entry.sent_at, entry.tries = time.monotonic(), 1
        self.counters.sent_batches += 1
        self.counters.rows += len(rows)
        self.counters.late_steps += int(rows["late"].sum())
        self._follow_episodes(rows, first_seq)
        if self.source == "real":
            self._reply_ms.extend(rows["reply_ms"].tolist())
        if self.telemetry.enabled and self.source == "real":
            self._telemetry_rows.append(np.column_stack([batch.seqs, rows["t_wall"]] + [
                rows[column][:, index] if index is not None else rows[column] for column, index in CART_SIGNALS.values()]))

    def _follow_episodes(self, rows: np.ndarray, first_seq: int) -> None:
        for i, row in enumerate(rows):
            local = int(row["episode"])
            episode = self._open.get(local)
            if episode is None:
                episode = self._open[local] = _OpenEpisode(first_seq + i, float(row["state"][0]),
                                                           float(row["start_requested"]), float(row["epsilon"]))
            episode.steps += 1
            episode.cost += float(row["cost"])
            episode.policy_version = int(row["policy_version"])
            if row["end"]:
                success = bool(row["end"] == wire.END_CODES["time_limit"]
                               and is_goal(row["next_state"][0], row["next_state"][1], self.task))
                self._finish(local, wire.END_NAMES[int(row["end"])], success)

    def _close_aborted(self) -> None:
        aborted = int(self.block.header[ABORTED])
        if aborted != self._aborted_seen:
            self._aborted_seen = aborted
            for local in [e for e in self._open if e < aborted]:
                self._finish(local, "aborted", False)

    def _finish(self, local: int, end: str, success: bool) -> None:
        episode = self._open.pop(local)
        message = wire.Episode(self.settings.actor, local + self.episode_base, episode.steps, episode.cost, success,
                               episode.start_requested, episode.start_actual, min(max(episode.epsilon, 0.0), 1.0),
                               episode.policy_version, end, episode.first_seq, time.time())
        self._put(self._pub_episodes, wire.encode(message))
        if end != "aborted":
            self.counters.episodes += 1
            self.counters.successes += success
        self._episode_log.append((local + self.episode_base, float(success), episode.cost))

    def _put(self, publisher, payload: bytes) -> None:
        try:
            publisher.put(payload)
        except zenoh.ZError as error:
            self.counters.put_errors += 1
            log.warning("%s: put failed (kept in the journal, will be sent again): %s", self.settings.actor, error)

    # -- acknowledgements and resends ------------------------------------------------------

    def _take_acks(self) -> None:
        sample = self._sub_ack.try_recv()
        if sample is None:
            return
        key = str(sample.key_expr)
        ack = self.rejections.decode(sample.payload.to_bytes(), key, expect="ack")
        if ack is None:
            return
        if ack.actor != self.settings.actor:
            self.rejections.note(wire.InvalidFieldError(f"ack for '{ack.actor}' on this actor's key"), key)
            return
        if self.journal.acknowledge(ack.upto, ack.ranges) or ack.upto > self._acked_seen:
            self._ack_progress_at = time.monotonic()
        self._acked_seen = max(self._acked_seen, ack.upto)

    def _resend(self) -> None:
        while True:  # a learner that (re)appeared gets everything unacknowledged at once
            sample = self._learners.try_recv()
            if sample is None:
                break
            if sample.kind == zenoh.SampleKind.PUT:
                for entry in self.journal.entries:
                    entry.sent_at, entry.tries = 0.0, 0
        s, now = self.settings, time.monotonic()
        stalled = now - self._ack_progress_at > s.resend_after_s
        in_flight = sum(e.length for e in self.journal.entries if now - e.sent_at < s.resend_after_s)  # sent, unacked
        budget = s.resend_window_rows - in_flight
        for entry in self.journal.entries:  # oldest first
            if budget <= 0:
                break
            overtaken = entry.end_seq <= self.journal.highest_stored and now - entry.sent_at > s.resend_after_s / 4
            due = stalled and now - entry.sent_at > min(s.resend_after_s * 2 ** entry.tries, s.resend_max_s)
            if not (overtaken or due or entry.sent_at == 0.0):
                continue
            self._put(self._pub_transitions, self.journal.read(entry))
            entry.sent_at = now
            entry.tries += 1
            budget -= entry.length
            self.counters.resent_batches += 1

    # -- snapshots in ----------------------------------------------------------------------

    def _take_snapshots(self) -> None:
        payloads = []
        sample = self._sub_snapshot.try_recv()
        if sample is not None:
            payloads.append((str(sample.key_expr), sample.payload.to_bytes()))
        if self._initial is not None:  # the answer to the get at start (the learner's newest)
            try:
                reply = self._initial.try_recv()
            except zenoh.ZError:  # no (more) replies: the get is over
                reply, self._initial = None, None
            if reply is not None and reply.ok is not None:
                payloads.append((str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
        for key, payload in payloads:
            snapshot = self.rejections.decode(payload, key, expect="snapshot")
            if snapshot is None:
                continue
            if self.verifier is not None:
                try:
                    self.verifier.check(snapshot)
                except wire.InvalidFieldError as error:
                    self.rejections.note(error, key)
                    self.counters.forged_snapshots += 1
                    continue
            if snapshot.version <= self._best_version:
                self.counters.stale_snapshots += 1
                continue  # an old or replayed one: the loop keeps the newer policy it has
            self._best_version = snapshot.version
            self.slot.publish(payload)
            self.counters.snapshots_forwarded += 1

    def _read_best_version(self) -> int:
        try:
            return int(json.loads(self._version_file.read_text())["version"])
        except FileNotFoundError:
            return 0
        except (ValueError, KeyError, TypeError) as error:
            log.warning("%s: unreadable (%s); taking any valid snapshot", self._version_file, error)
            return 0

    def _write_best_version(self) -> None:
        if self._best_version != self._best_written:
            atomic_write(self._version_file, json.dumps({"version": self._best_version}).encode())
            self._best_written = self._best_version

    # -- status and telemetry --------------------------------------------------------------

    def status_values(self) -> dict[str, float]:
        c, header = self.counters, self.block.header
        return {"rows": c.rows, "episodes": c.episodes, "successes": c.successes, "late_steps": c.late_steps,
                "unacked_rows": self.journal.unacked_rows, "next_seq": self.journal.next_seq,
                "sent_batches": c.sent_batches, "resent_batches": c.resent_batches, "put_errors": c.put_errors,
                "snapshot_in_use": int(header[IN_USE]), "snapshots_forwarded": c.snapshots_forwarded,
                "forged_snapshots": c.forged_snapshots, "stale_snapshots": c.stale_snapshots,
                "refused_by_loop": int(header[REFUSED]), "refused_messages": self.rejections.total,
                "ring_overruns": int(header[OVERRUNS]), **self._reply_summary(), **c.extra}

    def _reply_summary(self) -> dict[str, float]:
        figures = {}
        if self._reply_ms:
            replies = np.fromiter(self._reply_ms, float)
            figures.update(reply_p99_ms=float(np.percentile(replies, 99)), reply_max_ms=float(replies.max()))
        recent = np.array([ms for when, ms in self._switch_ms if when > time.monotonic() - 30])
        if recent.size:
            figures.update(snapshot_latency_p50_ms=float(np.percentile(recent, 50)),
                           snapshot_latency_p99_ms=float(np.percentile(recent, 99)),
                           snapshot_latency_max_ms=float(recent.max()))
        return figures

    def _publish_status(self) -> None:
        status = wire.Status("actor", self.settings.actor, self.status_values(), self.settings.simulator)
        self._put(self._pub_status, wire.encode(status))

    def _log_telemetry(self) -> None:
        t = self.telemetry
        if not t.enabled:
            self._telemetry_rows.clear()
            self._episode_log.clear()
            return
        base = f"actor/{self.settings.actor}"
        if self._telemetry_rows:
            table = np.concatenate(self._telemetry_rows)
            self._telemetry_rows.clear()
            times = {"step": table[:, 0].astype(np.int64), "wall": table[:, 1]}
            for column, name in enumerate(CART_SIGNALS, start=2):
                t.columns(f"{base}/{name}", times, table[:, column])
            t.scalar(f"{base}/late_steps", self.counters.late_steps, wall=time.time())
        if self._episode_log:
            episodes = np.array(self._episode_log)
            self._episode_log.clear()
            times = {"episode": episodes[:, 0].astype(np.int64)}
            t.columns(f"{base}/success", times, episodes[:, 1])
            t.columns(f"{base}/episode_cost", times, episodes[:, 2])
            t.scalar(f"{base}/episodes", self.counters.episodes, wall=time.time())


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run_courier(block: SharedBlock, options: dict, should_stop: Callable[[], bool]) -> None:
    """Open the session and telemetry ``options`` name, then run a Courier until told to stop."""
    import argparse

    from protocol import transport

    args = argparse.Namespace(run=options["run"], zenoh_config=options.get("zenoh_config"),
                              connect=options.get("connect"), listen=options.get("listen"))
    simulated = actor_source(options["actor"]) == "sim"
    settings = CourierSettings(run=options["run"], actor=options["actor"], simulator=options["simulator"],
                               state_dir=Path(options["state_dir"]), verify_key=options.get("verify_key"),
                               drain_timeout_s=float(options.get("drain_seconds", 3.0)),
                               **(SIMULATOR_FLOW if simulated else {}), **(GATHERED_BATCHES if options.get("gather") else {}))
    telemetry = Telemetry(options["run"], options.get("rerun_save"), options.get("rerun_connect"))
    with transport.open_session(transport.config_from_options(args), f"session of {options['actor']}") as session:
        Courier(settings, block, session, telemetry).run(should_stop)


def main(argv: list[str]) -> int:
    """``python -m actor.courier RING CAPACITY OPTIONS_JSON``: the hardware actor's courier process."""
    import json
    import signal

    from actor.realtime import leave_realtime

    leave_realtime()  # a courier started again by a real-time loop must not compete with it
    path, capacity, options = argv[0], int(argv[1]), json.loads(argv[2])
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s courier {options['actor']} %(levelname)s %(message)s")
    block = SharedBlock(capacity, path, create=False)
    loop_pid = int(block.header[LOOP_PID])
    for signum in (signal.SIGINT, signal.SIGTERM):  # the loop stops us in turn, once it has stopped
        signal.signal(signum, signal.SIG_IGN)
    run_courier(block, options, lambda: bool(block.header[STOPPED]) or not _alive(loop_pid))
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main(sys.argv[1:]))
