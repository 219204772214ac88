"""When each command byte reached the virtual cart: read and stamped on a thread of its own.

A microcontroller's UART takes a byte the moment it comes, whatever the firmware is doing. The
device loop is not always waiting when a byte comes (it records the status it just sent, advances
the plant, or is itself woken late), and a stamp taken when the loop gets round to reading would
charge that to the PC. So a reader thread, blocked on the port at a real-time priority above the
loop's where it may have one, stamps each byte as its read returns (``time.perf_counter_ns``,
the records' clock) and queues it; the loop takes the bytes with their stamps. Neither a pty nor
a UNIX stream socket offers a kernel receive timestamp (SO_TIMESTAMPNS gives none on stream
sockets), so this is as close to the kernel as the cart can stamp.

Where nobody has the port open (a pty with no client: EIO; the socket transport between clients:
end of file or ECONNRESET) the reader looks again every millisecond, as the loop did.
"""

from __future__ import annotations

import errno
import os
import select
import threading
import time
from collections import deque


class ArrivalReader:
    """Reads ``fd`` on a thread, keeping (byte, arrival ns) in order; ``ready_fd`` is readable while any wait."""

    def __init__(self, fd: int, realtime_priority: int = 0):
        self.fd, self.realtime_priority = fd, realtime_priority
        self._queue: deque[tuple[int, int]] = deque()
        self._ready_read, self._ready_write = os.pipe()
        os.set_blocking(self._ready_read, False)
        self._stop_read, self._stop_write = os.pipe()
        self._thread = threading.Thread(target=self._run, name="virtual-cart arrivals", daemon=True)
        self.failure: BaseException | None = None

    @property
    def ready_fd(self) -> int:
        return self._ready_read

    @property
    def waiting(self) -> bool:
        return bool(self._queue)

    def start(self) -> "ArrivalReader":
        self._thread.start()
        return self

    def take(self) -> tuple[int, int] | None:
        """The oldest byte waiting and when it arrived, or None."""
        if not self._queue:
            return None
        try:
            os.read(self._ready_read, 1)
        except BlockingIOError:
            pass
        return self._queue.popleft()

    def _run(self) -> None:
        if self.realtime_priority > 0:
            try:  # above the loop: a byte is stamped even while the loop itself runs
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(min(self.realtime_priority + 1, 99)))
            except OSError:
                pass
        try:
            while True:
                ready, _, _ = select.select([self.fd, self._stop_read], [], [])
                if self._stop_read in ready:
                    return
                arrived = time.perf_counter_ns()
                try:
                    data = os.read(self.fd, 64)
                except BlockingIOError:
                    continue
                except OSError as error:
                    if error.errno in (errno.EIO, errno.ECONNRESET):  # nobody has the port open
                        time.sleep(0.001)
                        continue
                    raise
                if not data:  # a socket's client has gone, until the next connects
                    time.sleep(0.001)
                    continue
                self._queue.extend((byte, arrived) for byte in data)
                os.write(self._ready_write, b"x" * len(data))
        except BaseException as error:  # the loop sees it (``failure``) rather than a silent port
            self.failure = error

    def stop(self) -> None:
        """End the thread (before the port is closed) and close its pipes."""
        try:
            os.write(self._stop_write, b"x")
        except OSError:
            pass
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        for fd in (self._ready_read, self._ready_write, self._stop_read, self._stop_write):
            try:
                os.close(fd)
            except OSError:
                pass
