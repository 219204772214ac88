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


class Latencies:
    """Latencies in ms per actor over the last ``window_s``, for percentiles in the status."""

    def __init__(self, window_s: float = 60.0, size: int = 50_000):
        self.window_s, self.size = window_s, size
        self.values: dict[str, deque[tuple[float, float]]] = {}
        self._lock = threading.Lock()  # filled by one thread, read by another

    def extend(self, actor: str, values) -> None:
        now = time.monotonic()
        with self._lock:
            recent = self.values.setdefault(actor, deque(maxlen=self.size))
            recent.extend((now, float(v)) for v in values)

    def summary(self, name: str, per_actor: bool = True) -> dict[str, float]:
        """p50/p99/max over every actor, and p99 per actor (``<name>_p99_ms/<actor>``)."""
        since = time.monotonic() - self.window_s
        figures, everything = {}, []
        with self._lock:
            copies = {actor: list(recent) for actor, recent in list(self.values.items())[:50]}
        for actor, recent in copies.items():
            values = np.array([v for t, v in recent if t >= since])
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
        # Two queues: batches sent at a high priority (the cart's, anything paced at 50 Hz) are
        # taken before the bulk of free-running simulators', however much of that is waiting.
        self._urgent: deque[zenoh.Sample] = deque()
        self._bulk: deque[zenoh.Sample] = deque()
        self.overflowed = 0
        self._sub_transitions = session.declare_subscriber(keys.transitions(), self._on_sample)
        self._lock = threading.Lock()       # store.add and the committer's view of it
        self._appended: list[wire.Transitions] = []
        self._dirty: set[str] = set()
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._receive_loop, name="receiver", daemon=True),
                         threading.Thread(target=self._commit_loop, name="committer", daemon=True)]

    def start(self) -> None:
        for thread in self._threads:
            thread.start()

    def stop(self) -> None:
        self._stop.set()
        for thread in self._threads:
            if thread.is_alive():
                thread.join(timeout=5)
        self._commit()  # whatever came last is durable and acknowledged too
        try:
            self._sub_transitions.undeclare()  # (episode summaries are for watchers: the rows carry the ends)
        except zenoh.ZError:
            pass

    # -- the receiver ----------------------------------------------------------------------

    def _on_sample(self, sample: zenoh.Sample) -> None:
        """On a Zenoh thread: only sort the sample into its queue (the receiver does the work)."""
        queue = self._urgent if sample.priority in URGENT else self._bulk
        if len(queue) >= QUEUE_LIMIT:  # a flood beyond flow control: dropped unacknowledged, so sent again
            self.overflowed += 1
            return
        queue.append(sample)

    def _receive_loop(self) -> None:
        while not self._stop.is_set():
            queue = self._urgent or self._bulk
            if not queue:
                time.sleep(0.001)
                continue
            self._accept(queue.popleft())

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
