"""What an actor tells the world about itself: the heartbeat's values and its part of the Rerun recording.

The heartbeat (``wire.Status``, every ``status_every_s``) gathers the figures of the courier's
parts with the loop's own from the ring's header:

| values                                                                   | from                       |
|--------------------------------------------------------------------------|----------------------------|
| rows, late_steps, unacked_rows, next_seq, sent_batches, resent_batches    | ``Outbox.figures``         |
| episodes, successes                                                      | ``EpisodeBook.figures``    |
| snapshots_forwarded, forged_snapshots, stale_snapshots, snapshot_age_s   | ``SnapshotIntake.figures`` |
| put_errors, refused_messages                                             | the courier's counts        |
| snapshot_in_use (a version), snapshots_taken (how many distinct snapshots the loop switched to), refused_by_loop, ring_overruns | the ring's header (the loop) |
| reply_p99_ms, reply_max_ms (the cart's last 3000 replies, as the loop saw them) | the rows sent         |
| snapshot_latency_p50_ms, _p99_ms, _max_ms (learner made it -> loop acts on it, last 30 s) | the ring's header |

Telemetry (``protocol.telemetry``, every ``telemetry_every_s``): the cart's signals per step
(``CART_SIGNALS``), and every actor's episodes (success, cost).
"""

from __future__ import annotations

import time
from collections import deque
from typing import Callable, Iterable, Mapping

import numpy as np

from actor.courier.publisher import Publisher
from actor.ring import IN_USE, OVERRUNS, REFUSED, SWITCH_LATENCY_US, SWITCHES, SharedBlock
from protocol import wire
from protocol.telemetry import Telemetry, percentiles

CART_SIGNALS = {"position": ("next_state", 0), "velocity": ("next_state", 1), "voltage": ("next_state", 2),
                "action": ("action", None), "cost": ("cost", None), "step_period_ms": ("period_ms", None),
                "reply_ms": ("reply_ms", None), "device_reply_ms": ("device_reply_ms", None),
                "snapshot_version": ("policy_version", None)}
"""Rerun entity under actor/<id>/ -> ring column (and index) for the hardware actor."""

Figures = Callable[[], Mapping[str, float]]


class Heartbeat:
    """One actor's status values, published as its heartbeat."""

    def __init__(self, actor: str, simulator: str, block: SharedBlock, publisher: Publisher, parts: Iterable[Figures]):
        self.actor, self.simulator, self.block, self.publisher = actor, simulator, block, publisher
        self.parts = list(parts)
        self.reply_ms: deque[float] = deque(maxlen=3000)  # the loop's own view of its recent replies
        self.switch_ms: deque[tuple[float, float]] = deque(maxlen=5000)  # (when, snapshot made -> used)
        self._switches_seen = 0

    def note_switch(self) -> None:
        """Sample the loop's last snapshot switch: at most one per tick when snapshots come faster."""
        switches = int(self.block.header[SWITCHES])
        if switches != self._switches_seen:
            self._switches_seen = switches
            self.switch_ms.append((time.monotonic(), self.block.header[SWITCH_LATENCY_US] / 1e3))

    def note_replies(self, rows: np.ndarray) -> None:
        """The reply times of the cart's rows just sent."""
        self.reply_ms.extend(rows["reply_ms"].tolist())

    def values(self) -> dict[str, float]:
        header = self.block.header
        values: dict[str, float] = {}
        for part in self.parts:
            values.update(part())
        values.update(snapshot_in_use=int(header[IN_USE]), snapshots_taken=int(header[SWITCHES]),
                      refused_by_loop=int(header[REFUSED]), ring_overruns=int(header[OVERRUNS]))
        values.update(self._latencies())
        return values

    def _latencies(self) -> dict[str, float]:
        figures = {f"reply_{name}_ms": value for name, value in percentiles(self.reply_ms, (99,)).items()}
        recent = [ms for when, ms in self.switch_ms if when > time.monotonic() - 30]
        figures.update({f"snapshot_latency_{name}_ms": value for name, value in percentiles(recent, (50, 99)).items()})
        return figures

    def publish(self) -> None:
        self.publisher.put(wire.encode(wire.Status("actor", self.actor, self.values(), self.simulator)))


class TelemetryLog:
    """One actor's part of the run's Rerun recording; does nothing when no sink is set."""

    def __init__(self, actor: str, telemetry: Telemetry):
        self.base, self.telemetry = f"actor/{actor}", telemetry
        self._rows: list[np.ndarray] = []

    def note_batch(self, rows: np.ndarray, seqs: np.ndarray) -> None:
        """The cart's signals of one batch sent (``seqs``: the rows' sequence numbers)."""
        if self.telemetry.enabled:
            self._rows.append(np.column_stack([seqs, rows["t_wall"]] + [
                rows[column][:, index] if index is not None else rows[column] for column, index in CART_SIGNALS.values()]))

    def log(self, episodes: list[tuple[int, float, float]], late_steps: int, episode_count: int) -> None:
        """Write what was noted, and ``episodes`` ((number, success, cost) rows) with the counts."""
        t = self.telemetry
        if not t.enabled:
            self._rows.clear()
            return
        if self._rows:
            table = np.concatenate(self._rows)
            self._rows.clear()
            times = {"step": table[:, 0].astype(np.int64), "wall": table[:, 1]}
            for column, name in enumerate(CART_SIGNALS, start=2):
                t.columns(f"{self.base}/{name}", times, table[:, column])
            t.scalar(f"{self.base}/late_steps", late_steps, wall=time.time())
        if episodes:
            table = np.array(episodes)
            times = {"episode": table[:, 0].astype(np.int64)}
            t.columns(f"{self.base}/success", times, table[:, 1])
            t.columns(f"{self.base}/episode_cost", times, table[:, 2])
            t.scalar(f"{self.base}/episodes", episode_count, wall=time.time())

    def close(self) -> None:
        self.telemetry.close()
