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

Whatever goes wrong ends in a ``CartError`` subclass (``actor.driver.errors``); before one is
raised, and in disconnect(), the driver commands 0 if the port is still open.
"""

from __future__ import annotations

import logging
import operator
import time
from types import TracebackType
from typing import NoReturn

from actor.driver.errors import (
    CartAlreadyConnectedError,
    CartDisconnectedError,
    CartError,
    CartFrameError,
    CartNotConnectedError,
    CartTimeoutError,
    firmware_error,
)
from actor.driver.frames import REPLY_SLACK_MS, CartReading, FrameTracker, split_burst
from actor.driver.link import SerialLink
from protocol.firmware import (
    ACKNOWLEDGE,
    BAUD_RATE,
    ERROR_NAMES,
    ERROR_POWER_UP,
    ERROR_TIMEOUT,
    TIMEOUT_MS,
    Status,
    voltage_to_command,
)

log = logging.getLogger(__name__)

STOP_COMMAND = 0x00
PROBE_DELAY_S = 0.009
PROBE_MIN_REPORTED_MS = 7
"""A probe answered 9 ms after receipt is reported as >= 9 ms; a queued byte as ~0 ms, or a few
ms when the device is slow to read it (a virtual cart sharing the GIL)."""
LAG_CHECK_S = 0.030
"""After leaving a status unanswered to drain a queued byte: if no next status comes this soon,
nothing was queued, and the answer is sent after all (still inside the 50 ms window)."""
WINDOW_MARGIN_S = 0.006
REPLY_LATE_SLACK_MS = 25
"""How much longer than we took the firmware may report (its own delay reading the byte)."""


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
        max_bad_frames: consecutive garbled/implausible statuses tolerated before CartFrameError.
        """
        for name, value in (("read_timeout_s", read_timeout_s), ("connect_timeout_s", connect_timeout_s),
                            ("wake_interval_s", wake_interval_s), ("frame_gap_s", frame_gap_s)):
            if not value > 0:
                raise ValueError(f"SerialCart: {name} must be > 0, got {value}")
        if max_bad_frames < 0:
            raise ValueError(f"SerialCart: max_bad_frames must be >= 0, got {max_bad_frames}")
        self.port, self.baudrate, self.max_bad_frames = port, baudrate, max_bad_frames
        self.read_timeout_s, self.connect_timeout_s = read_timeout_s, connect_timeout_s
        self.wake_interval_s, self.frame_gap_s = wake_interval_s, frame_gap_s
        self.tracker = tracker or FrameTracker()
        self._link: SerialLink | None = None
        self.last_command: int | None = None
        """The last command byte written."""
        self.last_reading: CartReading | None = None
        self.handshake_error: int | None = None
        """The error code connect() found and acknowledged (0x81 after a fresh power-up)."""
        self.bad_frames = 0
        """Statuses discarded as garbled or implausible since connect()."""
        self.drained_bytes = 0
        """Answers left out because a byte sent earlier was found queued at the firmware."""
        self._reset_exchange()

    def _reset_exchange(self) -> None:
        self._awaiting = False       # a status is waiting for our answer
        self._received_ns = 0        # when that status arrived
        self._answered_ns: int | None = None
        self._unsure = False         # a byte went out with no status waiting: answers may lag
        self._probe_sent = False     # the last answer was a probe (sent PROBE_DELAY_S late)
        self._tentative_drain = False
        self._expect_late = False    # we let the window pass: the next error is 0x82 for sure
        self._previous_reply_ms: float | None = None  # how long we took to answer the previous status
        self._drains_in_row = 0

    # -- lifecycle -------------------------------------------------------------------------

    @property
    def is_connected(self) -> bool:
        return self._link is not None and self._link.is_open

    def connect(self) -> CartReading:
        """Open the port and do the power-up handshake; returns the first clean reading.

        Flushes what the device sent before we listened, waits for a status (waking a device
        that timed out waiting for a PC), acknowledges its error (0x81 after power-up; any
        error is acknowledged) and confirms the next status is clean. That reading is answered
        with 0 here; the next read_status() also checks the link is in step (see module doc).
        """
        if self.is_connected:
            raise CartAlreadyConnectedError(f"{self.port}: already connected; disconnect() first")
        self._reset_exchange()
        self.tracker.reset()
        self.bad_frames = self.drained_bytes = 0
        self._link = SerialLink(self.port, self.baudrate, self.frame_gap_s)
        try:
            status = self._first_status()
            self.handshake_error = status.error
            if status.error != ERROR_POWER_UP:
                log.warning("%s: first status reports %s, not the power-up error 0x81; acknowledging it",
                            self.port, "no error" if status.error is None else hex(status.error))
            reading = self.acknowledge()
            self._answer(STOP_COMMAND)
            self._unsure = True  # wake-up bytes, or bytes a previous session left, may be queued
            return reading
        except CartError:
            self._close_link()
            raise

    def _first_status(self) -> Status:
        deadline = time.monotonic() + self.connect_timeout_s
        bad = 0
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self._fail(CartTimeoutError(f"{self.port}: no status within {self.connect_timeout_s:.1f} s of opening"))
            burst = self._read_burst(min(self.wake_interval_s, remaining))
            if burst is None:
                # Wakes a firmware waiting after a timeout (it discards the byte); if it was not
                # waiting, the byte answers a status early and the probe drains it later.
                self._send_unanswering(STOP_COMMAND, force=True)
                continue
            status = self._take_burst(burst)
            if status is not None:
                return status
            bad, self.bad_frames = bad + 1, self.bad_frames + 1
            if bad > self.max_bad_frames:
                self._fail(CartFrameError(f"{self.port}: {bad} garbled statuses during the handshake"))
            self._answer(STOP_COMMAND)

    def disconnect(self) -> None:
        """Command 0 (if the port still works) and close the port. Safe to call twice."""
        if self._link is None:
            return
        try:
            self._stop_motor()
        except CartError as error:
            log.warning("%s: could not command 0 on disconnect: %s", self.port, error)
        self._close_link()

    def _close_link(self) -> None:
        link, self._link = self._link, None
        self.tracker.reset()
        if link is not None:
            link.close()

    def __enter__(self) -> "SerialCart":
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.disconnect()

    # -- the exchange ----------------------------------------------------------------------

    def read_status(self) -> CartReading:
        """The next trusted status; answer it with send_voltage() within the 50 ms window.

        Garbled or implausible statuses are answered with the last command (the firmware must
        not starve) and skipped, up to ``max_bad_frames`` in a row. An error code is believed
        when two consecutive statuses carry it (one alone may be a flipped bit).
        """
        self._require_link()
        if self._awaiting:
            self._let_window_pass()
        skipped, bad, pending_error = 0, 0, None
        while True:
            status = self._next_status(self.read_timeout_s)
            reason: str | None = None
            if status is None:
                reason = "garbled burst"
            elif status.error is not None and status.error not in ERROR_NAMES:
                reason = f"unknown error code {status.error:#04x}"
            elif status.error is not None:
                if status.error == pending_error or (self._expect_late and status.error == ERROR_TIMEOUT):
                    self._raise_firmware_error(status.error)
                if pending_error is not None:
                    reason = f"error {pending_error:#04x} then {status.error:#04x}"
                pending_error = status.error
                if reason is None:
                    self._answer(STOP_COMMAND)  # safe while we find out whether it is real
                    skipped += 1
                    continue
            else:
                if pending_error is not None:
                    bad, pending_error = bad + 1, None
                    self._note_bad("lone error code not repeated", bad)
                if self._unsure and not self._probe_step(status):
                    skipped += 1
                    continue
                measured = self._previous_reply_ms
                if measured is not None and status.reply_ms < measured - REPLY_SLACK_MS:
                    # The firmware saw our answer sooner than we sent it: it used a byte queued
                    # earlier, and every answer now lags a loop. Drain one and probe again.
                    log.warning("%s: reply time %d ms < the %.1f ms we took: an earlier byte answered it",
                                self.port, status.reply_ms, measured)
                    self._unsure, self._probe_sent = True, False
                    self._drain_one()
                    skipped += 1
                    continue
                reason = self.tracker.judge(status, self._received_ns)
                if reason is None and measured is not None and status.reply_ms > measured + REPLY_LATE_SLACK_MS:
                    reason = f"reply time {status.reply_ms} ms is far over the {measured:.1f} ms we took"
                if reason is None:
                    self._drains_in_row = 0
                    self.last_reading = self.tracker.accept(status, self._received_ns, skipped)
                    return self.last_reading
            skipped, bad = skipped + 1, bad + 1
            self._note_bad(reason, bad)
            self._answer(self.last_command if self.last_command is not None else STOP_COMMAND)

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
        self._require_link()
        if self._awaiting:
            if time.perf_counter_ns() - self._received_ns > TIMEOUT_MS * 1_000_000:
                self._expect_late = True  # the firmware timed out already; it will discard this byte
            self._answer(command)
        else:
            log.warning("%s: command %#04x sent with no status waiting; it will be applied a loop late", self.port, command)
            self._send_unanswering(command, force=True)

    def acknowledge(self) -> CartReading:
        """Clear a latched firmware error with 0x80; returns the first clean status after it.

        Answer that status with send_voltage() as usual. Raises CartPowerUpError or
        CartLateReplyError if the error does not clear within a few statuses.
        """
        self._require_link()
        if self._awaiting:
            self._answer(ACKNOWLEDGE)
        code: int | None = None
        for _ in range(self.max_bad_frames + 3):
            status = self._next_status(self.read_timeout_s)
            if status is not None and status.error is None:
                self._expect_late = False
                self.tracker.reset()
                self.last_reading = self.tracker.accept(status, self._received_ns, 0)
                return self.last_reading
            if status is not None:
                code = status.error
            else:
                self.bad_frames += 1
            self._answer(ACKNOWLEDGE)
        if code is None:
            self._fail(CartFrameError(f"{self.port}: no whole status after acknowledging"))
        self._raise_firmware_error(code, "it did not clear after acknowledging")

    # -- internals: one status, one answer -------------------------------------------------

    def _require_link(self) -> SerialLink:
        if self._link is None:
            raise CartNotConnectedError(f"{self.port}: not connected; call connect() first")
        return self._link

    def _next_status(self, timeout_s: float) -> Status | None:
        """Wait for the next status (None when garbled); it then waits for one answer."""
        link = self._require_link()
        if self._tentative_drain:
            self._tentative_drain = False
            left = self._received_ns / 1e9 + LAG_CHECK_S - time.perf_counter_ns() / 1e9
            if not self._guarded(link.wait_readable, left):
                log.info("%s: nothing was queued after all; answering late", self.port)
                self._answer(self.last_command if self.last_command is not None else STOP_COMMAND)
        burst = self._read_burst(timeout_s)
        if burst is None:
            self._fail(CartTimeoutError(f"{self.port}: no status within {timeout_s * 1000:.0f} ms"))
        return self._take_burst(burst)

    def _guarded(self, call, *args):
        """Run a link operation; a failed port is closed before the error goes up."""
        try:
            return call(*args)
        except CartDisconnectedError:
            self._close_link()
            raise

    def _read_burst(self, timeout_s: float) -> bytes | None:
        return self._guarded(self._require_link().read_burst, timeout_s)  # None: nothing came

    def _take_burst(self, burst: bytes) -> Status | None:
        link = self._require_link()
        answered = self._answered_ns
        self._previous_reply_ms = None if answered is None else (answered - self._received_ns) / 1e6
        self._awaiting, self._received_ns, self._answered_ns = True, link.burst_started_ns, None
        frames, problem = split_burst(burst)
        if problem is not None:
            log.warning("%s: %s", self.port, problem)
            return None
        if len(frames) > 1:
            self._previous_reply_ms = None  # byte 3 is about a status we never saw
            log.info("%s: skipped %d stale status(es)", self.port, len(frames) - 1)
        return self.tracker.decode(frames[-1])

    def _probe_step(self, status: Status) -> bool:
        """One step of getting in step (module doc) on a clean status that waits for an answer.
        True when the link is now known to be in step and ``status`` is the caller's to answer."""
        if self._probe_sent:
            self._probe_sent = False
            if status.reply_ms is not None and status.reply_ms >= PROBE_MIN_REPORTED_MS:
                self._unsure = False
                log.info("%s: link in step (probe reported %d ms)", self.port, status.reply_ms)
                return True
            self._drain_one()
            return False
        time.sleep(PROBE_DELAY_S)
        self._answer(self.last_command if self.last_command is not None else STOP_COMMAND)
        self._probe_sent = True
        return False

    def _drain_one(self) -> None:
        """A queued byte answered the status now waiting: leave it unanswered (tentatively: if no
        status follows within LAG_CHECK_S, nothing was queued and it is answered after all)."""
        self.drained_bytes += 1
        self._drains_in_row += 1
        if self._drains_in_row > 2 * (self.max_bad_frames + 1):
            self._fail(CartFrameError(f"{self.port}: cannot get the link in step (answers keep lagging)"))
        self._awaiting, self._tentative_drain = False, True

    def _let_window_pass(self) -> None:
        """The last status went unanswered: the firmware stops the motor 50 ms after it, latches
        0x82 and waits for a byte it will discard. Send that byte once the window has surely passed."""
        wait = self._received_ns / 1e9 + TIMEOUT_MS / 1000 + WINDOW_MARGIN_S - time.perf_counter_ns() / 1e9
        if wait > 0:
            time.sleep(wait)
        log.warning("%s: the last status went unanswered for over %d ms", self.port, TIMEOUT_MS)
        self._write(STOP_COMMAND)
        self._awaiting, self._answered_ns, self._expect_late = False, None, True

    def _answer(self, command: int) -> None:
        self._answered_ns = self._write(command)
        self._awaiting = False

    def _send_unanswering(self, command: int, force: bool = False) -> None:
        """A byte with no status waiting; one at a time unless forced (answers may lag after it)."""
        if self._unsure and not force:
            return
        self._write(command)
        self._unsure = True

    def _stop_motor(self) -> None:
        if self._awaiting:
            self._answer(STOP_COMMAND)
        else:
            self._send_unanswering(STOP_COMMAND, force=self.last_command != STOP_COMMAND)

    def _write(self, command: int) -> int:
        sent_ns = self._guarded(self._require_link().write_byte, command)
        self.last_command = command
        return sent_ns

    def _note_bad(self, reason: str | None, consecutive: int) -> None:
        self.bad_frames += 1
        log.warning("%s: discarded status: %s", self.port, reason)
        if consecutive > self.max_bad_frames:
            self._fail(CartFrameError(f"{self.port}: {consecutive} bad statuses in a row; last: {reason}"))

    def _raise_firmware_error(self, code: int, detail: str = "") -> NoReturn:
        self._fail(firmware_error(self.port, code, detail))

    def _fail(self, error: CartError) -> NoReturn:
        """Command 0 while the port still works, then raise."""
        if self._link is not None and not isinstance(error, CartDisconnectedError):
            try:
                self._stop_motor()
            except CartError as second:
                log.warning("%s: could not command 0 after %s: %s", self.port, type(error).__name__, second)
        raise error
