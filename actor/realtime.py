"""Keeping the control loop on time: real-time scheduling, locked memory, a quiet collector."""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import os
import threading

log = logging.getLogger(__name__)

DEFAULT_PRIORITY = 50
GRANT_FIFO = ("SCHED_FIFO (needs root or CAP_SYS_NICE: the dcmotor-actor unit grants it; or an rtprio limit, e.g. "
              "'USER - rtprio 99' and 'USER - memlock unlimited' in /etc/security/limits.d/dcmotor.conf)")
"""What to say where real-time scheduling is refused: what it is and how to grant it."""
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def enter_realtime(priority: int = DEFAULT_PRIORITY) -> str:
    """SCHED_FIFO for the calling thread (threads it creates later inherit it), memory locked.

    Returns what was done, in words. Where the OS does not permit it (no CAP_SYS_NICE and no
    rtprio limit), the thread keeps normal scheduling: the loop still answers every status, but
    under load its replies can come several milliseconds late (measured: p99 2.5-3.7 ms, max
    15 ms under a 2-core torch load), which the firmware's 50 ms window still tolerates.
    """
    done = []
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        done.append(f"SCHED_FIFO priority {priority}")
    except (PermissionError, OSError, AttributeError) as error:
        log.warning("real-time scheduling not permitted (%s): running at normal priority; replies may be a few "
                    "ms late under load (grant CAP_SYS_NICE or an rtprio limit to fix)", error)
        done.append("normal scheduling (SCHED_FIFO not permitted)")
    libc_name = ctypes.util.find_library("c")
    if libc_name:
        libc = ctypes.CDLL(libc_name, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            done.append("memory locked")
        else:
            done.append("memory not locked")
    return ", ".join(done)


def realtime_permitted() -> bool:
    """Whether this process may use SCHED_FIFO: tried on a throwaway thread (a thread's policy is
    its own), which then ends."""
    result = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            result.append(True)
        except (PermissionError, OSError, AttributeError):
            result.append(False)

    thread = threading.Thread(target=probe, name="realtime-probe")
    thread.start()
    thread.join()
    return result[0]


def leave_realtime() -> None:
    """Back to normal scheduling (a helper process started from a real-time one)."""
    try:
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (PermissionError, OSError, AttributeError):
        pass


def freeze_gc() -> None:
    """Collect once, then move everything alive into the permanent generation: later
    collections only look at what the loop allocates, which is little (measured: a full
    collection with 300k objects alive takes 75 ms; after the freeze a few microseconds)."""
    gc.collect()
    gc.freeze()
