"""Which status to trust: reading until a clean, plausible status waits for its answer.

Garbled or implausible statuses are answered with the last command (the firmware must not
starve) and skipped; the ``max_bad_frames``-th in a row (3) raises ``CartFrameError``. An error code
is believed when two consecutive statuses carry it (one alone may be a flipped bit), or at once
when the driver let the window pass and so knows 0x82 is coming. Before the link is known to be
in step, clean statuses go to the probe (``actor.driver.in_step``).

| status                                   | what happens                                       |
|------------------------------------------|----------------------------------------------------|
| garbled burst, unknown error code        | answered with the last command, counted bad        |
| an error code, the first time            | answered 0 while we see whether the next repeats it |
| the same error code again                | ``CartFirmwareError`` (``CartLateReplyError``, ``CartPowerUpError``) |
| clean, but answers may lag               | probe step; skipped                                 |
| clean, reply time under what we took     | a queued byte answered it: drained; skipped         |
| clean, a jump physics rules out, or a reply time far over what we took | counted bad |
| clean and plausible                      | accepted: a ``CartReading``                          |
"""

from __future__ import annotations

from actor.driver.exchange import STOP_COMMAND, Exchange
from actor.driver.frames import CartReading
from actor.driver.in_step import answered_early, probe_step
from protocol.firmware import ERROR_NAMES, ERROR_TIMEOUT

REPLY_LATE_SLACK_MS = 25
"""How much longer than we took the firmware may report (its own delay reading the byte)."""


def read_trusted(exchange: Exchange, timeout_s: float) -> CartReading:
    """The next trusted status (module doc); the caller answers it within the 50 ms window."""
    exchange.require_link()
    if exchange.awaiting:
        exchange.let_window_pass()
    skipped, bad, pending_error = 0, 0, None
    while True:
        status = exchange.next_status(timeout_s)
        reason: str | None = None
        if status is None:
            reason = "garbled burst"
        elif status.error is not None and status.error not in ERROR_NAMES:
            reason = f"unknown error code {status.error:#04x}"
        elif status.error is not None:
            if status.error == pending_error or (exchange.expect_late and status.error == ERROR_TIMEOUT):
                exchange.raise_firmware_error(status.error)
            if pending_error is not None:
                reason = f"error {pending_error:#04x} then {status.error:#04x}"
            pending_error = status.error
            if reason is None:
                exchange.answer(STOP_COMMAND)  # safe while we find out whether it is real
                skipped += 1
                continue
        else:
            if pending_error is not None:
                bad, pending_error = bad + 1, None
                exchange.note_bad("lone error code not repeated", bad)
            if exchange.unsure and not probe_step(exchange, status):
                skipped += 1
                continue
            measured = exchange.previous_reply_ms
            if answered_early(exchange, status, measured):
                skipped += 1
                continue
            reason = exchange.tracker.judge(status, exchange.received_ns)
            if reason is None and measured is not None and status.reply_ms > measured + REPLY_LATE_SLACK_MS:
                reason = f"reply time {status.reply_ms} ms is far over the {measured:.1f} ms we took"
            if reason is None:
                exchange.drains_in_row = 0
                return exchange.tracker.accept(status, exchange.received_ns, skipped)
        skipped, bad = skipped + 1, bad + 1
        exchange.note_bad(reason, bad)
        exchange.answer(exchange.last_or_stop())
