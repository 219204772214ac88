"""A courier's publishers: congestion control DROP (a put never blocks for long) and a put that never raises.

A put Zenoh refuses is counted (``PutFailures``, one count for all of an actor's publishers,
reported as ``put_errors``) and logged; transitions stay in the journal and go out again, an
episode summary or a heartbeat is simply the next one's to carry.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import zenoh

log = logging.getLogger(__name__)


@dataclass
class PutFailures:
    """Puts that failed, over every publisher of one courier."""

    count: int = 0


class Publisher:
    """One key's publisher of one actor."""

    def __init__(self, session: zenoh.Session, key: str, owner: str, failures: PutFailures,
                 priority: zenoh.Priority | None = None):
        self.key, self.owner, self.failures = key, owner, failures
        options = {"congestion_control": zenoh.CongestionControl.DROP}
        if priority is not None:
            options["priority"] = priority
        self._publisher = session.declare_publisher(key, **options)

    def put(self, payload: bytes) -> bool:
        """Publish; False (counted and logged) where Zenoh refused."""
        try:
            self._publisher.put(payload)
            return True
        except zenoh.ZError as error:
            self.failures.count += 1
            log.warning("%s: put failed (kept in the journal, will be sent again): %s", self.owner, error)
            return False

    def undeclare(self) -> None:
        undeclare(self._publisher)


def undeclare(*entities: object) -> None:
    """Undeclare Zenoh entities, each whatever became of the others (a closed session refuses)."""
    for entity in entities:
        try:
            entity.undeclare()
        except zenoh.ZError:
            pass
