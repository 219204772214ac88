"""One status, one answer: where the exchange with the firmware stands, and its moves on the port.

``Exchange`` is the state ``SerialCart`` works on (no policy of its own): the open link or none,
the timing of the status waiting for an answer and of the last answer, the counters, and the
byte-level moves the other parts of the driver are made of:

| part             | what it holds or does                                                         |
|------------------|-------------------------------------------------------------------------------|
| the port         | ``open()``, ``close()``, ``guarded()``: a failed port is closed before its error goes up |
| timing           | ``awaiting``, ``received_ns``, ``answered_ns``, ``previous_reply_ms``          |
| being in step    | ``unsure``, ``probe_sent``, ``tentative_drain``, ``drains_in_row`` (``actor.driver.in_step``) |
| counters         | ``bad_frames``, ``drained_bytes``, ``last_command``                           |
| reading          | ``next_status()``: the next burst, framed and decoded (None when garbled)      |
| answering        | ``answer()``, ``send_unanswering()``, ``stop_motor()``, ``let_window_pass()``  |
| failing          | ``fail()``: command 0 while the port still works, then raise the named error  |
"""

from __future__ import annotations

import logging
import time
from typing import Callable, NoReturn, TypeVar

from actor.driver.errors import (
    CartDisconnectedError,
    CartError,
    CartFrameError,
    CartNotConnectedError,
    CartTimeoutError,
    firmware_error,
)
from actor.driver.frames import FrameTracker, split_burst
from actor.driver.link import SerialLink
from protocol.firmware import TIMEOUT_MS, StatusFrame

log = logging.getLogger("actor.driver.serial_cart")

STOP_COMMAND = 0x00
LAG_CHECK_S = 0.030
"""After leaving a status unanswered to drain a queued byte: if no next status comes this soon,
nothing was queued, and the answer is sent after all (still inside the 50 ms window)."""
WINDOW_MARGIN_S = 0.006

T = TypeVar("T")


class Exchange:
    """The link to one cart and where its exchange stands."""

    def __init__(self, port: str, baudrate: int, frame_gap_s: float, tracker: FrameTracker, max_bad_frames: int) -> None:
        self.port, self.baudrate, self.frame_gap_s = port, baudrate, frame_gap_s
        self.tracker, self.max_bad_frames = tracker, max_bad_frames
        self.link: SerialLink | None = None
        self.last_command: int | None = None
        """The last command byte written."""
        self.bad_frames = 0
        """Statuses discarded as garbled or implausible since open()."""
        self.drained_bytes = 0
        """Answers left out because a byte sent earlier was found queued at the firmware."""
        self.reset()

    def reset(self) -> None:
        self.awaiting = False        # a status is waiting for our answer
        self.received_ns = 0         # when that status arrived
        self.answered_ns: int | None = None
        self.unsure = False          # a byte went out with no status waiting: answers may lag
        self.probe_sent = False      # the last answer was a probe (sent PROBE_DELAY_S late)
        self.tentative_drain = False
        self.expect_late = False     # we let the window pass: the next error is 0x82 for sure
        self.previous_reply_ms: float | None = None  # how long we took to answer the previous status
        self.drains_in_row = 0

    # -- the port --------------------------------------------------------------------------

    @property
    def is_open(self) -> bool:
        return self.link is not None and self.link.is_open

    def open(self) -> None:
        """A fresh exchange on a newly opened port (CartDisconnectedError if it cannot be opened)."""
        self.reset()
        self.tracker.reset()
        self.bad_frames = self.drained_bytes = 0
        self.link = SerialLink(self.port, self.baudrate, self.frame_gap_s)

    def close(self) -> None:
        link, self.link = self.link, None
        self.tracker.reset()
        if link is not None:
            link.close()

    def require_link(self) -> SerialLink:
        if self.link is None:
            raise CartNotConnectedError(f"{self.port}: not connected; call connect() first")
        return self.link

    def guarded(self, call: Callable[..., T], *args: object) -> T:
        """Run a link operation; a failed port is closed before the error goes up."""
        try:
            return call(*args)
        except CartDisconnectedError:
            self.close()
            raise

    # -- reading ---------------------------------------------------------------------------

    def read_burst(self, timeout_s: float) -> bytes | None:
        return self.guarded(self.require_link().read_burst, timeout_s)  # None: nothing came

    def next_status(self, timeout_s: float) -> StatusFrame | None:
        """Wait for the next status (None when garbled); it then waits for one answer."""
        link = self.require_link()
        if self.tentative_drain:
            self.tentative_drain = False
            left = self.received_ns / 1e9 + LAG_CHECK_S - time.perf_counter_ns() / 1e9
            if not self.guarded(link.wait_readable, left):
                log.info("%s: nothing was queued after all; answering late", self.port)
                self.answer(self.last_or_stop())
        burst = self.read_burst(timeout_s)
        if burst is None:
            self.fail(CartTimeoutError(f"{self.port}: no status within {timeout_s * 1000:.0f} ms"))
        return self.take_burst(burst)

    def take_burst(self, burst: bytes) -> StatusFrame | None:
        link = self.require_link()
        answered = self.answered_ns
        self.previous_reply_ms = None if answered is None else (answered - self.received_ns) / 1e6
        self.awaiting, self.received_ns, self.answered_ns = True, link.burst_started_ns, None
        frames, problem = split_burst(burst)
        if problem is not None:
            log.warning("%s: %s", self.port, problem)
            return None
        if len(frames) > 1:
            self.previous_reply_ms = None  # byte 3 is about a status we never saw
            log.info("%s: skipped %d stale status(es)", self.port, len(frames) - 1)
        return self.tracker.decode(frames[-1])

    # -- answering -------------------------------------------------------------------------

    def last_or_stop(self) -> int:
        """The command to repeat where a status must be answered without a new one."""
        return self.last_command if self.last_command is not None else STOP_COMMAND

    def answer(self, command: int) -> None:
        self.answered_ns = self.write(command)
        self.awaiting = False

    def write(self, command: int) -> int:
        sent_ns = self.guarded(self.require_link().write_byte, command)
        self.last_command = command
        return sent_ns

    def send_unanswering(self, command: int, force: bool = False) -> None:
        """A byte with no status waiting; one at a time unless forced (answers may lag after it)."""
        if self.unsure and not force:
            return
        self.write(command)
        self.unsure = True

    def stop_motor(self) -> None:
        if self.awaiting:
            self.answer(STOP_COMMAND)
        else:
            self.send_unanswering(STOP_COMMAND, force=self.last_command != STOP_COMMAND)

    def let_window_pass(self) -> None:
        """The last status went unanswered: the firmware stops the motor 50 ms after it, latches
        0x82 and waits for a byte it will discard. Send that byte once the window has surely passed."""
        wait = self.received_ns / 1e9 + TIMEOUT_MS / 1000 + WINDOW_MARGIN_S - time.perf_counter_ns() / 1e9
        if wait > 0:
            time.sleep(wait)
        log.warning("%s: the last status went unanswered for over %d ms", self.port, TIMEOUT_MS)
        self.write(STOP_COMMAND)
        self.awaiting, self.answered_ns, self.expect_late = False, None, True

    # -- failing ---------------------------------------------------------------------------

    def note_bad(self, reason: str | None, consecutive: int) -> None:
        self.bad_frames += 1
        log.warning("%s: discarded status: %s", self.port, reason)
        if consecutive >= self.max_bad_frames:  # the third in a row, by default
            self.fail(CartFrameError(f"{self.port}: {consecutive} bad statuses in a row; last: {reason}"))

    def raise_firmware_error(self, code: int, detail: str = "") -> NoReturn:
        self.fail(firmware_error(self.port, code, detail))

    def fail(self, error: CartError) -> NoReturn:
        """Command 0 while the port still works, then raise."""
        if self.link is not None and not isinstance(error, CartDisconnectedError):
            try:
                self.stop_motor()
            except CartError as second:
                log.warning("%s: could not command 0 after %s: %s", self.port, type(error).__name__, second)
        raise error
