"""Faults the virtual cart can inject, so the driver's error paths run against a real pty.

Byte faults (drop, corrupt) hit status bytes at random with a seeded generator, so a run is
reproducible; a stall fires at the first loop top at or after its time; an unplug at its time,
whatever the device is doing (the device ends its waits then, the silent wait for a PC included).
Every injected fault is returned as a record for the device's log.
"""

from __future__ import annotations

import random
from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class FaultPlan:
    """What to break and when (times in seconds since the device started)."""

    drop_rate: float = 0.0
    """Probability that each status byte is not sent."""
    corrupt_rate: float = 0.0
    """Probability that each status byte has one random bit flipped."""
    stall_ms: float = 0.0
    """The device freezes (no I/O) this long at ``stall_at_s``; the motor keeps its command."""
    stall_at_s: float | None = None
    unplug_at_s: float | None = None
    """The device closes its end of the port (as a pulled USB cable), at this time even mid-wait."""

    def __post_init__(self) -> None:
        for name in ("drop_rate", "corrupt_rate"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"--{name.replace('_', '-')} must be a probability in [0, 1], got {value}")
        if self.stall_ms < 0:
            raise ValueError(f"--stall-ms must be >= 0, got {self.stall_ms}")
        if (self.stall_ms > 0) != (self.stall_at_s is not None):
            raise ValueError("--stall-ms and --stall-at go together (a length and a time)")
        for name in ("stall_at_s", "unplug_at_s"):
            value = getattr(self, name)
            if value is not None and value < 0:
                raise ValueError(f"--{name[:-2].replace('_', '-')} must be >= 0 seconds, got {value}")


class FaultInjector:
    """Applies a ``FaultPlan`` loop by loop."""

    def __init__(self, plan: FaultPlan, seed: int | None) -> None:
        self.plan = plan
        # A generator of its own, so the plant's noise and the faults do not disturb each other.
        self._random = random.Random(None if seed is None else seed + 7919)
        self.stalled = False
        self.unplugged = False

    def mangle(self, frame: bytes, loop: int) -> tuple[bytes, list[dict[str, Any]]]:
        """The bytes actually sent for ``frame`` and a record of each fault applied."""
        if not self.plan.drop_rate and not self.plan.corrupt_rate:
            return frame, []
        sent = bytearray()
        faults: list[dict[str, Any]] = []
        for index, value in enumerate(frame):
            if self._random.random() < self.plan.drop_rate:
                faults.append({"kind": "drop", "loop": loop, "index": index, "byte": value})
                continue
            if self._random.random() < self.plan.corrupt_rate:
                bit = self._random.randrange(8)
                faults.append({"kind": "corrupt", "loop": loop, "index": index, "bit": bit,
                               "byte": value, "sent": value ^ (1 << bit)})
                value ^= 1 << bit
            sent.append(value)
        return bytes(sent), faults

    def stall_due(self, elapsed_s: float) -> bool:
        """True once, at the first loop top at or after the stall time."""
        if self.stalled or self.plan.stall_at_s is None or elapsed_s < self.plan.stall_at_s:
            return False
        self.stalled = True
        return True

    def unplug_due(self, elapsed_s: float) -> bool:
        if self.unplugged or self.plan.unplug_at_s is None or elapsed_s < self.plan.unplug_at_s:
            return False
        self.unplugged = True
        return True
