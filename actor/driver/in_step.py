"""Keeping answers in step with statuses: the probe, and draining a byte found queued.

The firmware consumes exactly one byte per status. A byte sent with no status waiting (a wake-up
at connect, the 0 after a read timeout) may be consumed as the answer to a later status and put
every answer one loop late. Until the driver is sure that has not happened (``Exchange.unsure``)
it probes: it answers one status ``PROBE_DELAY_S`` late and checks that the next status reports
at least ``PROBE_MIN_REPORTED_MS``; a report of ~0 means a byte was queued, and one answer is
then left out to drain it (tentatively: ``Exchange.next_status`` answers after all when no
status follows within ``LAG_CHECK_S``). A reply time shorter than the driver itself took is the
same sign, found later on.
"""

from __future__ import annotations

import time

from actor.driver.errors import CartFrameError
from actor.driver.exchange import Exchange, log
from actor.driver.frames import REPLY_SLACK_MS
from protocol.firmware import StatusFrame

PROBE_DELAY_S = 0.009
PROBE_MIN_REPORTED_MS = 7
"""A probe answered 9 ms after receipt is reported as >= 9 ms; a queued byte as ~0 ms, or a few
ms when the device is slow to read it (a virtual cart sharing the GIL)."""


def probe_step(exchange: Exchange, status: StatusFrame) -> bool:
    """One step of getting in step on a clean status that waits for an answer. True when the link
    is now known to be in step and ``status`` is the caller's to answer."""
    if exchange.probe_sent:
        exchange.probe_sent = False
        if status.reply_ms is not None and status.reply_ms >= PROBE_MIN_REPORTED_MS:
            exchange.unsure = False
            log.info("%s: link in step (probe reported %d ms)", exchange.port, status.reply_ms)
            return True
        drain_one(exchange)
        return False
    time.sleep(PROBE_DELAY_S)
    exchange.answer(exchange.last_or_stop())
    exchange.probe_sent = True
    return False


def answered_early(exchange: Exchange, status: StatusFrame, measured: float | None) -> bool:
    """True (and one answer drained, probing again) when the firmware saw our answer sooner than we
    sent it: it used a byte queued earlier, and every answer now lags a loop."""
    if measured is None or status.reply_ms >= measured - REPLY_SLACK_MS:
        return False
    log.warning("%s: reply time %d ms < the %.1f ms we took: an earlier byte answered it",
                exchange.port, status.reply_ms, measured)
    exchange.unsure, exchange.probe_sent = True, False
    drain_one(exchange)
    return True


def drain_one(exchange: Exchange) -> None:
    """A queued byte answered the status now waiting: leave it unanswered (tentatively)."""
    exchange.drained_bytes += 1
    exchange.drains_in_row += 1
    if exchange.drains_in_row > 2 * (exchange.max_bad_frames + 1):
        exchange.fail(CartFrameError(f"{exchange.port}: cannot get the link in step (answers keep lagging)"))
    exchange.awaiting, exchange.tentative_drain = False, True
