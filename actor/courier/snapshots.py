"""Snapshot intake: each newer valid snapshot from the learner, checked once, into the loop's slot.

| check                 | a snapshot that fails it                                                 |
|-----------------------|--------------------------------------------------------------------------|
| decode and validate   | refused, counted in ``refused_messages`` (``protocol.wire``)              |
| signature (with ``verify_key``) | refused, counted in ``forged_snapshots`` (``protocol.signing``)  |
| newer than the newest taken (kept in ``snapshot_version.json``, so a replay after a restart is refused too) | ignored, counted in ``stale_snapshots`` |

What passes goes into the loop's latest-wins slot (``actor.ring.PolicySlot``) in its compact
form (``actor.compact``): the loop does not decode or check the wire's rules again. Snapshots
come latest-wins on a subscriber, and the newest the learner has answers a query at start-up.
"""

from __future__ import annotations

import json
import logging
import time

import zenoh

from actor import compact
from actor.courier.publisher import undeclare
from actor.courier.settings import CourierIdentity
from actor.ring import PolicySlot
from protocol import wire
from protocol.keys import RunKeys, actor_source
from protocol.recordlog import atomic_write
from protocol.signing import SnapshotVerifier

log = logging.getLogger(__name__)


class SnapshotIntake:
    """The learner's snapshots for one actor's loop."""

    def __init__(self, identity: CourierIdentity, session: zenoh.Session, slot: PolicySlot,
                 rejections: wire.Rejections):
        self.slot, self.rejections = slot, rejections
        self.source = actor_source(identity.actor)
        self.verifier = SnapshotVerifier(identity.verify_key, identity.run) if identity.verify_key else None
        self.forwarded = self.forged = self.stale = 0
        self._newest_made: float | None = None  # t_wall of the newest snapshot forwarded
        self._version_file = identity.state_dir / "snapshot_version.json"
        self._version_file.parent.mkdir(parents=True, exist_ok=True)
        self.best_version = self._read_best_version()  # a replay of an older one is refused after a restart too
        self._best_written = self.best_version
        keys = RunKeys(identity.run)
        self._subscriber = session.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
        self._initial = session.get(keys.snapshot, zenoh.handlers.FifoChannel(4), timeout=2.0)

    def take(self) -> None:
        """Offer the newest snapshot that came, and the answer to the query at start."""
        sample = self._subscriber.try_recv()
        if sample is not None:
            self.offer(str(sample.key_expr), sample.payload.to_bytes())
        if self._initial is not None:  # the answer to the get at start (the learner's newest)
            try:
                reply = self._initial.try_recv()
            except zenoh.ZError:  # no (more) replies: the get is over
                reply, self._initial = None, None
            if reply is not None and reply.ok is not None:
                self.offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

    def offer(self, key: str, payload: bytes) -> bool:
        """Check one snapshot (module doc); True if it went into the slot."""
        snapshot = self.rejections.decode(payload, key, expect="snapshot")
        if snapshot is None:
            return False
        if self.verifier is not None:
            try:
                self.verifier.check(snapshot)
            except wire.InvalidFieldError as error:
                self.rejections.note(error, key)
                self.forged += 1
                return False
        if snapshot.version <= self.best_version:
            self.stale += 1
            return False  # an old or replayed one: the loop keeps the newer policy it has
        self.best_version = snapshot.version
        self._newest_made = snapshot.t_wall
        self.slot.publish(compact.pack(snapshot, self.source))
        self.forwarded += 1
        return True

    def _read_best_version(self) -> int:
        try:
            return int(json.loads(self._version_file.read_text())["version"])
        except FileNotFoundError:
            return 0
        except (ValueError, KeyError, TypeError) as error:
            log.warning("%s: unreadable (%s); taking any valid snapshot", self._version_file, error)
            return 0

    def persist(self) -> None:
        """Keep the newest version taken on disk (atomically), if it changed."""
        if self.best_version != self._best_written:
            atomic_write(self._version_file, json.dumps({"version": self.best_version}).encode())
            self._best_written = self.best_version

    def figures(self) -> dict[str, float]:
        """Counts, and ``snapshot_age_s``: how long ago the learner made the newest one forwarded."""
        figures = {"snapshots_forwarded": self.forwarded, "forged_snapshots": self.forged, "stale_snapshots": self.stale}
        if self._newest_made is not None:
            figures["snapshot_age_s"] = max(time.time() - self._newest_made, 0.0)
        return figures

    def close(self) -> None:
        undeclare(self._subscriber)
