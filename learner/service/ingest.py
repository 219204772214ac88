"""The learner's intake: transition batches in, validated, stored once, durable, acknowledged.

Two threads, so that a slow disk never holds up receiving. The *receiver* takes batches from
every actor of the run as they come, refuses what fails validation or arrives on another
actor's key, and appends the rows the store does not hold yet (``learner.service.store``). The
*committer*, every ``commit_interval_s``, takes what was appended so far and the
acknowledgements it allows, makes it durable (one fdatasync for all of it: a group commit),
and only then publishes the acknowledgements. So what an actor sees acknowledged is on disk.
The fit process follows the dataset file on its own.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from collections import deque

import numpy as np
import zenoh

from learner.service.store import DatasetStore
from protocol import wire
from protocol.keys import RunKeys
from protocol.telemetry import percentiles

log = logging.getLogger("dcmotor.learner")

URGENT = (zenoh.Priority.REAL_TIME, zenoh.Priority.INTERACTIVE_HIGH, zenoh.Priority.INTERACTIVE_LOW, zenoh.Priority.DATA_HIGH)
"""Zenoh priorities whose batches the receiver takes first (actor.courier: the cart and paced actors)."""
QUEUE_LIMIT = 8192
"""Batches waiting per queue at most; more are dropped unacknowledged, and their actors send them again."""
CHANNEL_SIZE = 65_536
"""Samples Zenoh holds for the receiver (far more than flow control lets the actors have in flight)."""
SWITCH_INTERVAL_S = 0.001
"""The learner process's GIL switch interval: a thread that wants the GIL (the snapshot's
publisher, the committer) gets it within 1 ms of a busy receiver, not Python's default 5."""


class Latencies:
    """Latencies in ms per actor over the last ``window_s``, for percentiles in the status.

    Each actor's are kept in two numpy rings (when, how long) of ``size`` entries, written a batch
    at a time (``PER_BATCH`` rows of it at most) and summarised with one mask, so that neither
    costs Python work per row: the
    receiver, which extends them, and the status, which summarises them, must not hold the GIL
    for long (a deque of tuples did, for 0.4 s per heartbeat with 9 actors, and the intake
    waited behind it)."""

    PER_BATCH = 64
    """Rows of one batch kept at most, evenly spaced with its first and last (the oldest and the
    newest step): the cart's batches hold a row or two and are kept whole; a simulator's
    thousand-row batches are sampled, their rows' latencies being one sorted run."""

    def __init__(self, window_s: float = 60.0, size: int = 8192):
        self.window_s, self.size = window_s, size
        self._rings: dict[str, list] = {}   # actor -> [times, values, next index, filled]
        self._lock = threading.Lock()       # filled by one thread, read by another

    def extend(self, actor: str, values) -> None:
        values = np.atleast_1d(np.asarray(values, dtype=np.float64))
        if len(values) > self.PER_BATCH:
            values = values[np.linspace(0, len(values) - 1, self.PER_BATCH).round().astype(np.intp)]
        values = values[-self.size:]
        now = time.monotonic()
        with self._lock:
            ring = self._rings.get(actor)
            if ring is None:
                ring = self._rings[actor] = [np.zeros(self.size), np.zeros(self.size), 0, 0]
            times, kept, at, _ = ring
            first = min(len(values), self.size - at)
            kept[at:at + first], times[at:at + first] = values[:first], now
            rest = len(values) - first
            kept[:rest], times[:rest] = values[first:], now
            ring[2] = (at + len(values)) % self.size
            ring[3] = min(ring[3] + len(values), self.size)

    def summary(self, name: str, per_actor: bool = True) -> dict[str, float]:
        """p50/p99/max over every actor, and p99 per actor (``<name>_p99_ms/<actor>``)."""
        since = time.monotonic() - self.window_s
        figures, everything = {}, []
        with self._lock:
            recent = {actor: ring[1][:ring[3]][ring[0][:ring[3]] >= since] for actor, ring in list(self._rings.items())[:50]}
        for actor, values in recent.items():
            if values.size:
                if per_actor:
                    figures[f"{name}_p99_ms/{actor}"] = percentiles(values, (99,))["p99"]
                everything.append(values)
        if everything:
            values = np.concatenate(everything)
            figures.update({f"{name}_{quantile}_ms": value for quantile, value in percentiles(values).items()})
        return figures


class Ingest:
    """Receives, stores and acknowledges every actor's transitions (see the module doc)."""

    def __init__(self, session: zenoh.Session, keys: RunKeys, store: DatasetStore, learner_id: str,
                 commit_interval_s: float = 0.02, ack_every_s: float = 1.0, latency_window_s: float = 30.0):
        self.session, self.keys, self.store, self.id = session, keys, store, learner_id
        self.commit_interval_s, self.ack_every_s = commit_interval_s, ack_every_s
        self.rejections = wire.Rejections("learner")
        self.transition_latency = Latencies(latency_window_s)
        """A row's step at its actor -> in the dataset (appended: the fit reads it from here)."""
        self.durable_latency = Latencies(latency_window_s)
        """A row's step at its actor -> durable in the dataset, and so acknowledged."""
        self.commit_time = Latencies(latency_window_s)
        # Samples wait in Zenoh's own channel (its threads never take the GIL, so no link waits
        # behind another's Python callback); the receiver sorts them into two queues: batches sent
        # at a high priority (the cart's, anything paced at 50 Hz) are taken before the bulk of
        # free-running simulators', however much of that is waiting.
        self._urgent: deque[zenoh.Sample] = deque()
        self._bulk: deque[zenoh.Sample] = deque()
        self.overflowed = 0
        self._sub_transitions = session.declare_subscriber(keys.transitions(), zenoh.handlers.FifoChannel(CHANNEL_SIZE))
        self._lock = threading.Lock()       # store.add and the committer's view of it
        self._appended: list[wire.Transitions] = []
        self._dirty: set[str] = set()
        self._stop = threading.Event()
        self._switch_interval = sys.getswitchinterval()
        self._threads = [threading.Thread(target=self._receive_loop, name="receiver", daemon=True),
                         threading.Thread(target=self._commit_loop, name="committer", daemon=True)]

    def start(self) -> None:
        self._switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(SWITCH_INTERVAL_S)
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        self._stop.set()
        try:
            # the receiver may be waiting in Zenoh's channel; the wake-up stays in this session
            self.session.put(self.keys.transitions_wake(), b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except zenoh.ZError as error:
            log.warning("could not wake the receiver to stop it: %s", error)
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=5)
        self._commit()  # whatever came last is durable and acknowledged too
        sys.setswitchinterval(self._switch_interval)
        if self._threads[0].is_alive():  # still in Zenoh's channel (the wake-up lost): closing the session ends it
            log.warning("the receiver did not stop within 5 s; its subscriber goes with the session")
            return
        try:
            self._sub_transitions.undeclare()  # (episode summaries are for watchers: the rows carry the ends)
        except zenoh.ZError:
            pass

    # -- the receiver ----------------------------------------------------------------------

    def _sort_arrivals(self) -> None:
        """Every sample waiting in Zenoh's channel into its queue (a few microseconds each)."""
        while (sample := self._sub_transitions.try_recv()) is not None:
            self._sort(sample)

    def _sort(self, sample: zenoh.Sample) -> None:
        queue = self._urgent if sample.priority in URGENT else self._bulk
        if len(queue) >= QUEUE_LIMIT:  # a flood beyond flow control: dropped unacknowledged, so sent again
            self.overflowed += 1
            return
        queue.append(sample)

    def _receive_loop(self) -> None:
        """Take the urgent batches first: between any two bulk batches, whatever came meanwhile is
        sorted, so that an urgent one waits for one bulk batch at most. With nothing waiting it
        blocks in Zenoh's channel, without the GIL, until a sample comes (``stop`` sends one): a
        nap of 0.5 ms between looks cost 7 % of a CPU here, a wake-up taking about 37 us."""
        while not self._stop.is_set():
            self._sort_arrivals()
            queue = self._urgent or self._bulk
            if queue:
                self._accept(queue.popleft())
            else:
                self._sort(self._sub_transitions.recv())

    def _accept(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        batch = self.rejections.decode(payload, key, expect="transitions")
        if batch is None:
            return
        if self.keys.actor_of(key) != batch.actor:
            self.rejections.note(wire.InvalidFieldError(f"batch of actor '{batch.actor}' on another actor's key"), key)
            return
        with self._lock:
            fresh = self.store.add(batch, payload)
            if fresh is not None:
                self._appended.append(fresh)
        if fresh is not None:
            self.transition_latency.extend(batch.actor, (time.monotonic() - fresh["t_monotonic"]) * 1e3)
            self._dirty.add(batch.actor)  # a batch it holds already is acknowledged again: its ack was lost

    # -- the committer ---------------------------------------------------------------------

    def _commit_loop(self) -> None:
        last_ack_all = time.monotonic()
        while not self._stop.wait(self.commit_interval_s):
            self._commit()
            if time.monotonic() - last_ack_all >= self.ack_every_s:  # so that a restarted actor learns where it is
                with self._lock:
                    acks = [self.store.ack(actor, self.id) for actor in list(self.store.held)]
                for ack in acks:
                    self._publish_ack(ack)
                last_ack_all = time.monotonic()

    def _commit(self) -> None:
        with self._lock:  # what was appended before this point, and the acks it allows
            batches, self._appended = self._appended, []
            acks = [self.store.ack(actor, self.id) for actor in self._dirty]
            self._dirty = set()
        if not batches and not acks:
            return
        began = time.monotonic()
        self.store.commit()
        committed = time.monotonic()
        self.commit_time.extend("learner", [(committed - began) * 1e3])
        for batch in batches:
            self.durable_latency.extend(batch.actor, (committed - batch["t_monotonic"]) * 1e3)
        for ack in acks:
            self._publish_ack(ack)

    def _publish_ack(self, ack: wire.Ack) -> None:
        try:
            self.session.put(self.keys.ack(ack.actor), wire.encode(ack), congestion_control=zenoh.CongestionControl.DROP,
                             priority=zenoh.Priority.DATA_HIGH)
        except zenoh.ZError as error:
            log.warning("ack to %s failed (it will be repeated): %s", ack.actor, error)

    def figures(self) -> dict[str, float]:
        values = {"duplicates": self.store.duplicates, "refused_messages": self.rejections.total,
                  "queued_urgent": len(self._urgent), "queued_bulk": len(self._bulk), "overflowed": self.overflowed}
        values.update(self.transition_latency.summary("transition_latency", per_actor=False))
        values.update(self.durable_latency.summary("durable_latency", per_actor=False))
        values.update(self.commit_time.summary("commit", per_actor=False))
        return values

    def actor_figures(self) -> dict[str, dict[str, float]]:
        """Per actor, for the learner's status about it: ``transition_latency_p99_ms`` and
        ``durable_latency_p99_ms`` (``figures`` holds only what does not grow with the actors)."""
        figures: dict[str, dict[str, float]] = {}
        for latencies, name in ((self.transition_latency, "transition_latency"), (self.durable_latency, "durable_latency")):
            for key, value in latencies.summary(name).items():
                figure, _, actor = key.partition("/")
                if actor:
                    figures.setdefault(actor, {})[figure] = value
        return figures
