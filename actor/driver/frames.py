"""Turning bursts of status bytes into trusted readings (no I/O here, so it is testable alone).

The firmware writes each 4-byte status in one burst every 20 ms, so the driver frames by
burst: a burst whose length is not a multiple of 4 lost or gained bytes and is discarded
whole (that is the resynchronisation: the next burst starts a fresh frame). A well-sized
frame can still carry flipped bits; ``FrameTracker`` rejects what physics and the protocol
rule out: a reply time over the 50 ms window without an error flag, a position jump the
wheel cannot make in the time elapsed, and a quadrature error count that falls or leaps.
(A reply time shorter than the PC's own measurement is a sign of a queued byte rather than
of a bad frame; ``SerialCart`` handles it.)
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.firmware import (
    PERIOD_MS,
    STATUS_SIZE,
    TIMEOUT_MS,
    StatusFrame,
    counts_to_position,
    decode_status,
    wrap_counts,
)

# The recorded sessions peak at 448 counts per step and change speed by at most 215 counts per
# step per step; the limits below leave a margin of about 1.5x over both.
DEFAULT_MAX_SPEED_COUNTS = 700
DEFAULT_MAX_SPEED_CHANGE_COUNTS = 320
DEFAULT_MAX_QUADRATURE_STEP = 0
"""Quadrature errors are rare and their counter only rises, so any change is held suspect; a
genuine rise costs one status (the next one agrees with it and is accepted)."""
REPLY_SLACK_MS = 2
"""The device measures from its send, the PC from its receive, and the device rounds down to ms."""


@dataclass(frozen=True)
class CartReading:
    """One accepted status, in the units the actor uses."""

    counts: int
    """Encoder position in counts, unwrapped across the firmware's 16-bit wrap."""
    position: float
    """Wheel position in fractions of a circle (0 = straight ahead)."""
    quadrature_errors: int
    """The firmware's quadrature error counter (uint8, wraps)."""
    reply_ms: int
    """ms the firmware says the PC took to answer the previous status."""
    received_ns: int
    """time.perf_counter_ns() when the first byte of the burst arrived."""
    skipped_frames: int
    """Statuses discarded before this one (stale backlog, garbled or implausible)."""


def split_burst(burst: bytes) -> tuple[list[bytes], str | None]:
    """Cut a burst into 4-byte frames, or say why it cannot be trusted."""
    if not burst:
        return [], "empty burst"
    if len(burst) % STATUS_SIZE:
        return [], f"burst of {len(burst)} bytes is not whole {STATUS_SIZE}-byte statuses (bytes lost or garbled)"
    return [burst[i:i + STATUS_SIZE] for i in range(0, len(burst), STATUS_SIZE)], None


class FrameTracker:
    """Unwraps counts and judges each status against the last accepted one."""

    def __init__(
        self,
        max_speed_counts: int = DEFAULT_MAX_SPEED_COUNTS,
        max_speed_change_counts: int = DEFAULT_MAX_SPEED_CHANGE_COUNTS,
        max_quadrature_step: int = DEFAULT_MAX_QUADRATURE_STEP,
    ) -> None:
        if max_speed_counts <= 0 or max_speed_change_counts <= 0 or max_quadrature_step < 0:
            raise ValueError("frame limits must be positive (max_quadrature_step may be 0)")
        self.max_speed_counts = max_speed_counts
        self.max_speed_change_counts = max_speed_change_counts
        self.max_quadrature_step = max_quadrature_step
        self.reset()

    def reset(self) -> None:
        """Forget history (after connect or acknowledge: the next status is taken as it is)."""
        self._counts: int | None = None
        self._raw: int = 0
        self._velocity: float | None = None
        self._quadrature: int = 0
        self._received_ns: int = 0
        self._rejected: tuple[StatusFrame, int] | None = None

    @staticmethod
    def decode(frame: bytes) -> StatusFrame:
        return decode_status(frame)

    def _steps_since_last(self, received_ns: int) -> int:
        return max(1, round((received_ns - self._received_ns) / (PERIOD_MS * 1e6)))

    def judge(self, status: StatusFrame, received_ns: int) -> str | None:
        """Why this error-free status is implausible, or None when it may be trusted.

        When two statuses in a row
        disagree with the last accepted one but agree with each other, that accepted one was
        the bad one (a flipped bit that looked plausible): the second pair wins.
        """
        if status.reply_ms is None:
            return "status carries an error code"
        if status.reply_ms > TIMEOUT_MS:
            return f"reply time {status.reply_ms} ms exceeds the {TIMEOUT_MS} ms window without an error flag"
        reason = self._against_history(status, received_ns)
        rejected, self._rejected = self._rejected, None
        if reason is not None and rejected is not None and self._consistent(rejected, status, received_ns):
            self.reset()
            self.accept(*rejected, skipped_frames=0)
            reason = self._against_history(status, received_ns)
        if reason is not None:
            self._rejected = (status, received_ns)
        return reason

    def _against_history(self, status: StatusFrame, received_ns: int) -> str | None:
        if self._counts is None:
            return None
        steps = self._steps_since_last(received_ns)
        delta = wrap_counts(status.counts - self._raw)
        if abs(delta) > self.max_speed_counts * steps:
            return f"position jumped {delta} counts in {steps} step(s)"
        if self._velocity is not None:
            surprise = abs(delta - self._velocity * steps)
            if surprise > self.max_speed_change_counts * steps * steps:
                return f"position {delta:+d} counts is {surprise:.0f} counts off the current speed"
        rise = ((status.quadrature_errors - self._quadrature + 0x80) & 0xFF) - 0x80
        if not 0 <= rise <= self.max_quadrature_step:
            return f"quadrature error count went from {self._quadrature} to {status.quadrature_errors}"
        return None

    def _consistent(self, earlier: tuple[StatusFrame, int], status: StatusFrame, received_ns: int) -> bool:
        earlier_status, earlier_ns = earlier
        steps = max(1, round((received_ns - earlier_ns) / (PERIOD_MS * 1e6)))
        rise = ((status.quadrature_errors - earlier_status.quadrature_errors + 0x80) & 0xFF) - 0x80
        return (abs(wrap_counts(status.counts - earlier_status.counts)) <= self.max_speed_counts * steps
                and 0 <= rise <= self.max_quadrature_step)

    def accept(self, status: StatusFrame, received_ns: int, skipped_frames: int) -> CartReading:
        """Take a status as the new truth and return it as a reading."""
        if self._counts is None:
            counts = status.counts
        else:
            steps = self._steps_since_last(received_ns)
            delta = wrap_counts(status.counts - self._raw)
            counts = self._counts + delta
            self._velocity = delta / steps
        self._counts, self._raw = counts, status.counts
        self._quadrature, self._received_ns = status.quadrature_errors, received_ns
        return CartReading(
            counts=counts,
            position=counts_to_position(counts),
            quadrature_errors=status.quadrature_errors,
            reply_ms=int(status.reply_ms or 0),
            received_ns=received_ns,
            skipped_frames=skipped_frames,
        )
