"""``python -m actor.courier RING CAPACITY LAUNCH``: the hardware actor's courier process.

Started by the control loop's process (``actor.commands.running.CourierProcess``) on the shared
block in the file ``RING`` of ``CAPACITY`` rows, with ``LAUNCH`` the JSON of a ``CourierLaunch``.
It leaves real-time scheduling, and ignores SIGINT and SIGTERM (``protocol.commandline.
ignore_stop_signals``): the loop stops it in turn, once the loop itself has stopped (it sets
``STOPPED``, or dies), so that what is left in the ring goes out.
"""

from __future__ import annotations

import logging
import sys

from actor.courier.core import alive, run_courier
from actor.courier.launch import CourierLaunch, LaunchError
from actor.realtime import leave_realtime
from actor.ring import LOOP_PID, STOPPED, SharedBlock
from protocol.commandline import fail, ignore_stop_signals

PROG = "python -m actor.courier"


def main(argv: list[str]) -> int:
    leave_realtime()  # a courier started again by a real-time loop must not compete with it
    if len(argv) != 3:
        fail(PROG, f"expected RING CAPACITY LAUNCH, got {len(argv)} arguments")
    try:
        path, capacity, launch = argv[0], int(argv[1]), CourierLaunch.decode(argv[2])
        block = SharedBlock(capacity, path, create=False)
    except (LaunchError, ValueError, OSError) as error:
        fail(PROG, error)
    logging.basicConfig(level=logging.INFO,
                        format=f"%(asctime)s courier {launch.identity.actor} %(levelname)s %(message)s")
    loop_pid = int(block.header[LOOP_PID])
    ignore_stop_signals()  # the loop stops us in turn, once it has stopped
    run_courier(block, launch, lambda: bool(block.header[STOPPED]) or not alive(loop_pid))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
