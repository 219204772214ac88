"""The byte level of the cart's serial link: open a port, read whole bursts, write one byte.

The port is a device path or a pyserial URL (``unix:///path``: the virtual cart's socket).
pyserial's POSIX read() ignores ``inter_byte_timeout``, so bursts are framed here with select():
the firmware writes each 4-byte status at once, and a silence of ``frame_gap_s`` ends a burst
that is shorter. Every OS or pyserial failure becomes ``CartDisconnectedError``.
"""

from __future__ import annotations

import select
import time

import serial

from actor.driver.errors import CartDisconnectedError
from protocol.firmware import STATUS_SIZE

if "actor.driver" not in serial.protocol_handler_packages:
    serial.protocol_handler_packages.append("actor.driver")  # unix:///path (actor.driver.protocol_unix)


class SerialLink:
    """An open serial port to the cart, read in bursts."""

    def __init__(self, port: str, baudrate: int, frame_gap_s: float) -> None:
        self.name = port
        self.frame_gap_s = frame_gap_s
        try:
            # timeout=0: reads return what is there; all waiting is done with select() below.
            # a device path, or a URL: unix:///path (the virtual cart's --socket), socket://host:port
            self._serial = serial.serial_for_url(port, baudrate, timeout=0, write_timeout=0.1, exclusive=True)
            self._serial.reset_input_buffer()  # statuses sent before we listened are stale
        except (serial.SerialException, OSError, ValueError) as error:
            raise CartDisconnectedError(f"{port}: cannot open: {error}") from error
        self.burst_started_ns = 0
        """time.perf_counter_ns() when the first byte of the last burst arrived."""

    @property
    def is_open(self) -> bool:
        return self._serial.is_open

    def close(self) -> None:
        try:
            self._serial.close()
        except (serial.SerialException, OSError):
            pass  # closing a port whose device is gone can fail; it is closed either way

    def write_byte(self, value: int) -> int:
        """Write one byte; returns time.perf_counter_ns() just before it left (a lower bound on
        the send time, so a reply time measured with it never exceeds the firmware's figure)."""
        before_ns = time.perf_counter_ns()
        try:
            written = self._serial.write(bytes((value,)))
            self._serial.flush()
        except (serial.SerialException, OSError) as error:
            raise CartDisconnectedError(f"{self.name}: write failed (device gone?): {error}") from error
        if written != 1:
            raise CartDisconnectedError(f"{self.name}: write took {written} of 1 byte")
        return before_ns

    def wait_readable(self, timeout_s: float) -> bool:
        """True when a byte is waiting (or the port failed, which the next read reports)."""
        try:
            ready, _, _ = select.select([self._serial.fileno()], [], [], max(timeout_s, 0.0))
        except (OSError, ValueError, serial.SerialException) as error:
            raise CartDisconnectedError(f"{self.name}: port failed while waiting: {error}") from error
        return bool(ready)

    def _read_available(self) -> bytes:
        try:
            return self._serial.read(max(self._serial.in_waiting, 1))
        except (serial.SerialException, OSError) as error:
            raise CartDisconnectedError(f"{self.name}: read failed (device gone?): {error}") from error

    def read_burst(self, timeout_s: float) -> bytes | None:
        """One burst: waits up to timeout_s for a first byte (None if none came), then reads until
        a whole number of statuses is in with nothing more pending, or frame_gap_s of silence."""
        if not self.wait_readable(timeout_s):
            return None
        self.burst_started_ns = time.perf_counter_ns()
        burst = bytearray(self._read_available())
        while True:
            if len(burst) >= STATUS_SIZE and len(burst) % STATUS_SIZE == 0:
                if not self.wait_readable(0.0):
                    return bytes(burst)
            elif not self.wait_readable(self.frame_gap_s):
                return bytes(burst)
            burst.extend(self._read_available())
