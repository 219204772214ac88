"""``SerialCart``: the PC's side of the Arduino protocol over a serial port (pyserial).

In the style of LeRobot's motors layer: a device object with connect()/disconnect(), usable as
a context manager, raising named errors. The Arduino is the clock, so the control loop is::

    with SerialCart("/dev/ttyACM0") as cart:      # handshake: flush, 0x81, ack 0x80, cleared
        while running:
            reading = cart.read_status()         # blocks until the next 20 ms status
            cart.send_voltage(policy(reading))   # answer well inside the 50 ms window

The firmware (``protocol.firmware_logic``) consumes exactly one byte per status, so the driver
keeps count: each status gets one answer. A byte sent with no status waiting (a wake-up at
connect, the 0 sent after a read timeout) may be consumed as the answer to a later status and
put every answer one loop late. Until the driver is sure that has not happened it *probes*:
it answers one status 9 ms late and checks that the next status reports >= 7 ms; a report
of ~0 means a byte was queued, and one answer is then left out to drain it.

The driver by responsibility:

| module                  | what it does                                                            |
|-------------------------|-------------------------------------------------------------------------|
| ``serial_cart``         | ``SerialCart``: connect and the power-up handshake, acknowledge, commands, disconnect |
| ``reading``             | which status to trust: garbled, implausible and lone error statuses skipped |
| ``in_step``             | the probe and draining a queued byte (answers in step with statuses)    |
| ``exchange``            | one status, one answer: the port, timing, counters, the byte-level moves |
| ``frames``              | bursts into statuses, and the plausibility of each (no I/O)             |
| ``link``                | the serial port itself: whole bursts in, one byte out                  |

Whatever goes wrong ends in a ``CartError`` subclass (``actor.driver.errors``); before one is
raised, and in disconnect(), the driver commands 0 if the port is still open.
"""

from __future__ import annotations

import operator
import time
from types import TracebackType

from actor.driver.errors import CartAlreadyConnectedError, CartError, CartFrameError, CartTimeoutError
from actor.driver.exchange import STOP_COMMAND, Exchange, log
from actor.driver.frames import CartReading, FrameTracker
from actor.driver.reading import read_trusted
from protocol.firmware import ACKNOWLEDGE, BAUD_RATE, ERROR_POWER_UP, TIMEOUT_MS, StatusFrame, voltage_to_command


class SerialCart:
    """The cart's Arduino on a serial port (a USB serial device or a virtual cart's pty)."""

    def __init__(self, port: str, baudrate: int = BAUD_RATE, *, read_timeout_s: float = 0.1,
                 connect_timeout_s: float = 3.0, wake_interval_s: float = 0.1, frame_gap_s: float = 0.004,
                 max_bad_frames: int = 3, tracker: FrameTracker | None = None) -> None:
        """
        read_timeout_s: how long read_status() waits for a status (5 periods by default).
        connect_timeout_s: how long connect() waits for the first status (an Arduino resets on
            open; its boot loader takes a second or two).
        wake_interval_s: at connect, silence after which one byte is sent: a firmware that timed
            out waits silently for a byte before it sends again.
        frame_gap_s: silence that ends a burst shorter than one status.
        max_bad_frames: this many garbled/implausible statuses in a row raise CartFrameError (the
            ones before it are answered and skipped).
        """
        for name, value in (("read_timeout_s", read_timeout_s), ("connect_timeout_s", connect_timeout_s),
                            ("wake_interval_s", wake_interval_s), ("frame_gap_s", frame_gap_s)):
            if not value > 0:
                raise ValueError(f"SerialCart: {name} must be > 0, got {value}")
        if max_bad_frames < 1:
            raise ValueError(f"SerialCart: max_bad_frames must be >= 1, got {max_bad_frames}")
        self.port, self.baudrate, self.max_bad_frames = port, baudrate, max_bad_frames
        self.read_timeout_s, self.connect_timeout_s = read_timeout_s, connect_timeout_s
        self.wake_interval_s, self.frame_gap_s = wake_interval_s, frame_gap_s
        self.tracker = tracker or FrameTracker()
        self._exchange = Exchange(port, baudrate, frame_gap_s, self.tracker, max_bad_frames)
        self.last_reading: CartReading | None = None
        self.handshake_error: int | None = None
        """The error code connect() found and acknowledged (0x81 after a fresh power-up)."""

    @property
    def last_command(self) -> int | None:
        """The last command byte written."""
        return self._exchange.last_command

    @property
    def bad_frames(self) -> int:
        """Statuses discarded as garbled or implausible since connect()."""
        return self._exchange.bad_frames

    @property
    def drained_bytes(self) -> int:
        """Answers left out because a byte sent earlier was found queued at the firmware."""
        return self._exchange.drained_bytes

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._exchange.is_open

    def connect(self) -> CartReading:
        """Open the port and do the power-up handshake; returns the first clean reading.

        Flushes what the device sent before we listened, waits for a status (waking a device
        that timed out waiting for a PC), acknowledges its error (0x81 after power-up; any
        error is acknowledged) and confirms the next status is clean. That reading is answered
        with 0 here; the next read_status() also checks the link is in step (see module doc).
        """
        if self.is_connected:
            raise CartAlreadyConnectedError(f"{self.port}: already connected; disconnect() first")
        exchange = self._exchange
        exchange.open()
        try:
            status = self._first_status()
            self.handshake_error = status.error
            if status.error != ERROR_POWER_UP:
                log.warning("%s: first status reports %s, not the power-up error 0x81; acknowledging it",
                            self.port, "no error" if status.error is None else hex(status.error))
            reading = self.acknowledge()
            exchange.answer(STOP_COMMAND)
            exchange.unsure = True  # wake-up bytes, or bytes a previous session left, may be queued
            return reading
        except CartError:
            exchange.close()
            raise

    def _first_status(self) -> StatusFrame:
        exchange = self._exchange
        deadline = time.monotonic() + self.connect_timeout_s
        bad = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                exchange.fail(CartTimeoutError(f"{self.port}: no status within {self.connect_timeout_s:.1f} s of opening"))
            burst = exchange.read_burst(min(self.wake_interval_s, remaining))
            if burst is None:
                # Wakes a firmware waiting after a timeout (it discards the byte); if it was not
                # waiting, the byte answers a status early and the probe drains it later.
                exchange.send_unanswering(STOP_COMMAND, force=True)
                continue
            status = exchange.take_burst(burst)
            if status is not None:
                return status
            bad, exchange.bad_frames = bad + 1, exchange.bad_frames + 1
            if bad >= self.max_bad_frames:
                exchange.fail(CartFrameError(f"{self.port}: {bad} garbled statuses during the handshake"))
            exchange.answer(STOP_COMMAND)

    def disconnect(self) -> None:
        """Command 0 (if the port still works) and close the port. Safe to call twice."""
        exchange = self._exchange
        if exchange.link is None:
            return
        try:
            exchange.stop_motor()
        except CartError as error:
            log.warning("%s: could not command 0 on disconnect: %s", self.port, error)
        exchange.close()

    def __enter__(self) -> "SerialCart":
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.disconnect()

    # -- the exchange ----------------------------------------------------------------------

    def read_status(self) -> CartReading:
        """The next trusted status (``actor.driver.reading``); answer it with send_voltage()
        within the 50 ms window."""
        self.last_reading = read_trusted(self._exchange, self.read_timeout_s)
        return self.last_reading

    def send_voltage(self, voltage: float) -> None:
        """Answer the last status with a normalised voltage in [-1, 1] (ProtocolError otherwise)."""
        self.send_command(voltage_to_command(voltage))

    def send_command(self, command: int) -> None:
        """Answer the last status with a raw command byte."""
        try:
            command = operator.index(command)
        except TypeError:
            raise ValueError(f"command must be an int in 0..255, got {command!r}") from None
        if not 0 <= command <= 0xFF:
            raise ValueError(f"command must be an int in 0..255, got {command!r}")
        exchange = self._exchange
        exchange.require_link()
        if exchange.awaiting:
            if time.perf_counter_ns() - exchange.received_ns > TIMEOUT_MS * 1_000_000:
                exchange.expect_late = True  # the firmware timed out already; it will discard this byte
            exchange.answer(command)
        else:
            log.warning("%s: command %#04x sent with no status waiting; it will be applied a loop late", self.port, command)
            exchange.send_unanswering(command, force=True)

    def acknowledge(self) -> CartReading:
        """Clear a latched firmware error with 0x80; returns the first clean status after it.

        Answer that status with send_voltage() as usual. Raises CartPowerUpError or
        CartLateReplyError if the error does not clear within a few statuses.
        """
        exchange = self._exchange
        exchange.require_link()
        if exchange.awaiting:
            exchange.answer(ACKNOWLEDGE)
        code: int | None = None
        for _ in range(self.max_bad_frames + 3):
            status = exchange.next_status(self.read_timeout_s)
            if status is not None and status.error is None:
                exchange.expect_late = False
                self.tracker.reset()
                self.last_reading = self.tracker.accept(status, exchange.received_ns, 0)
                return self.last_reading
            if status is not None:
                code = status.error
            else:
                exchange.bad_frames += 1
            exchange.answer(ACKNOWLEDGE)
        if code is None:
            exchange.fail(CartFrameError(f"{self.port}: no whole status after acknowledging"))
        exchange.raise_firmware_error(code, "it did not clear after acknowledging")
