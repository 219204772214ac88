"""``python -m actor.courier RING CAPACITY OPTIONS_JSON``: the hardware actor's courier process.

Started by the control loop's process (``CourierProcess``) on the shared block in ``RING``; it
leaves real-time scheduling, and ignores SIGINT and SIGTERM: the loop stops it in turn, once the
loop itself has stopped (it sets ``STOPPED``, or dies), so that what is left in the ring goes out.
"""

from __future__ import annotations

import json
import logging
import signal
import sys

from actor.courier.core import alive, run_courier
from actor.realtime import leave_realtime
from actor.ring import LOOP_PID, STOPPED, SharedBlock


def main(argv: list[str]) -> int:
    leave_realtime()  # a courier started again by a real-time loop must not compete with it
    path, capacity, options = argv[0], int(argv[1]), json.loads(argv[2])
    logging.basicConfig(level=logging.INFO, format=f"%(asctime)s courier {options['actor']} %(levelname)s %(message)s")
    block = SharedBlock(capacity, path, create=False)
    loop_pid = int(block.header[LOOP_PID])
    for signum in (signal.SIGINT, signal.SIGTERM):  # the loop stops us in turn, once it has stopped
        signal.signal(signum, signal.SIG_IGN)
    run_courier(block, options, lambda: bool(block.header[STOPPED]) or not alive(loop_pid))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
