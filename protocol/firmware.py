"""The Arduino's serial protocol, byte for byte (115200 baud, 8N1).

The Arduino is the clock. Every 20 ms it sends a 4-byte status, little-endian:

| bytes | type   | meaning                                                                  |
|-------|--------|--------------------------------------------------------------------------|
| 0-1   | int16  | encoder position in counts (11,208 per revolution), wrapping at 16 bits   |
| 2     | uint8  | quadrature errors counted so far                                         |
| 3     | uint8  | ms the PC took to answer the previous status; bit 7 set = an error code  |

Error codes (byte 3 with bit 7 set): 0x81 just powered up, 0x82 the PC answered more than
50 ms late (the motor was stopped). An error is repeated in every status until the PC
acknowledges it by sending 0x80.

The PC answers each status with one command byte: bit 7 = direction (set = negative),
bits 0-6 = magnitude 0..127. The firmware applies a command at the top of its next loop,
the same instant it samples the position it reports next.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

STATUS_SIZE = 4
STATUS_FORMAT = "<hBB"
BAUD_RATE = 115200
PERIOD_MS = 20
TIMEOUT_MS = 50
COUNTS_PER_REV = 11208

ERROR_FLAG = 0x80
ERROR_POWER_UP = 0x81
ERROR_TIMEOUT = 0x82
ACKNOWLEDGE = 0x80
"""The command byte that clears a latched error (it also commands zero)."""
MAX_MAGNITUDE = 127

ERROR_NAMES = {ERROR_POWER_UP: "powered up", ERROR_TIMEOUT: "answer over 50 ms late"}


class ProtocolError(ValueError):
    """Bytes that do not form a valid frame or command."""


@dataclass(frozen=True)
class StatusFrame:
    """One decoded status frame."""

    counts: int
    """Encoder position, signed 16-bit counts."""
    quadrature_errors: int
    """Quadrature errors the firmware has counted (uint8, wraps)."""
    reply_ms: int | None
    """ms the PC took to answer the previous status, or None when an error is reported."""
    error: int | None
    """The error code (0x81, 0x82, ...) when bit 7 of byte 3 is set, else None."""

    @property
    def position(self) -> float:
        """Position in fractions of a circle."""
        return counts_to_position(self.counts)


def encode_status(counts: int, quadrature_errors: int = 0, reply_ms: int = 0, error: int | None = None) -> bytes:
    """The 4 bytes the firmware sends. ``counts`` wraps to int16 as the firmware's counter does."""
    counts = wrap_counts(counts)
    if error is not None:
        if not ERROR_FLAG <= error <= 0xFF:
            raise ProtocolError(f"error code must have bit 7 set, got {error:#04x}")
        last = error
    else:
        last = min(max(int(reply_ms), 0), 0x7F)
    return struct.pack(STATUS_FORMAT, counts, quadrature_errors & 0xFF, last)


def decode_status(frame: bytes) -> StatusFrame:
    """Decode one 4-byte status frame."""
    if len(frame) != STATUS_SIZE:
        raise ProtocolError(f"status frame must be {STATUS_SIZE} bytes, got {len(frame)}")
    counts, errors, last = struct.unpack(STATUS_FORMAT, frame)
    if last & ERROR_FLAG:
        return StatusFrame(counts, errors, None, last)
    return StatusFrame(counts, errors, last, None)


def wrap_counts(counts: int) -> int:
    """Wrap an encoder count to the firmware's int16 counter."""
    return ((int(counts) + 0x8000) & 0xFFFF) - 0x8000


def counts_to_position(counts: int) -> float:
    """Encoder counts to fractions of a circle."""
    return counts / COUNTS_PER_REV


def voltage_to_command(voltage: float) -> int:
    """Normalised voltage in [-1, 1] to the command byte (truncating, as the authors' driver did)."""
    if not -1.0 - 1e-9 <= voltage <= 1.0 + 1e-9:
        raise ProtocolError(f"voltage must lie in [-1, 1], got {voltage}")
    # The epsilon keeps grid values exact: 0.3 * 127 is 38.1 and must give 38, never 37.
    magnitude = min(int(abs(voltage) * MAX_MAGNITUDE + 1e-9), MAX_MAGNITUDE)
    if voltage < 0 and magnitude:
        return ERROR_FLAG | magnitude
    return magnitude


def command_to_voltage(command: int) -> float:
    """Command byte to the normalised voltage it drives (0x80, the acknowledge, drives zero)."""
    if not 0 <= command <= 0xFF:
        raise ProtocolError(f"command must be one byte, got {command}")
    magnitude = (command & MAX_MAGNITUDE) / MAX_MAGNITUDE
    return -magnitude if command & ERROR_FLAG else magnitude


def command_to_pwm(command: int) -> int:
    """The 8-bit PWM compare value the firmware writes for a command (magnitude << 1)."""
    return (command & MAX_MAGNITUDE) << 1
