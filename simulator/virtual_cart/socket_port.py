"""The virtual cart's socket transport: a UNIX stream socket in place of the pseudo-terminal.

A pty hands every byte, both ways, to a kernel worker thread before its reader sees it (the
tty layer's flip buffer, pushed from the unbound workqueue); an AF_UNIX socket wakes its reader
in the writer's own context, with no such hop, as a microcontroller's UART, which is never
descheduled, would. The actor opens it as ``unix:///path`` (``actor.driver``'s pyserial URL
handler), so the same driver serves both.

The device loop keeps one file descriptor (``fd``) whatever happens to clients: an acceptor
thread puts each new connection in its place with ``dup2`` (the newest client wins, as a cable
plugged in again does). Before the first client, and after one hangs up, the descriptor holds a
connection whose far end is closed: reading it gives end of file at once, writing it EPIPE, so
the device, which takes either as "nobody there" (it sleeps a millisecond and looks again, and
its bytes go nowhere, as a UART's do), looks at the descriptor anew every millisecond and so
sees the next client at once. (A descriptor swapped under a waiting ``select`` is not watched by
it: the kernel registers a select's wait only on the files it first found.)
"""

from __future__ import annotations

import os
import select
import socket
import stat
import threading
import time
from pathlib import Path

HAND_OVER_S = 0.02
"""Between ending one client's connection and giving the device the next: time for a device
waiting on the old one to wake and let go of it."""


class SocketPort:
    """A listening UNIX socket at ``path`` and the one descriptor the device loop talks on."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        if self.path.exists() or self.path.is_symlink():
            if not stat.S_ISSOCK(self.path.lstat().st_mode):
                raise ValueError(f"--socket {self.path}: exists and is not a socket")
            self.path.unlink()  # a stale socket of an earlier cart
        self._listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._listener.bind(str(self.path))
        except OSError as error:
            self._listener.close()
            raise ValueError(f"--socket {self.path}: {error.strerror}") from None
        self._listener.listen(1)
        held, far = socket.socketpair()
        far.close()  # a connection whose client has gone: what the device holds while nobody is there
        self.fd = os.dup(held.fileno())
        """What the device reads and writes: the newest client's connection."""
        held.close()
        os.set_blocking(self.fd, False)
        self._wake_read, self._wake_write = os.pipe()
        self._thread = threading.Thread(target=self._serve, name=f"virtual-cart socket {self.path}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"unix://{self.path}"

    def _serve(self) -> None:
        """Accept each client and put its connection where the device looks."""
        while True:
            ready, _, _ = select.select([self._listener, self._wake_read], [], [])
            if self._wake_read in ready:
                return
            try:
                client, _ = self._listener.accept()
            except OSError:
                continue
            client.setblocking(False)
            self._hang_up_current()
            os.dup2(client.fileno(), self.fd)
            client.close()  # the device's descriptor holds the connection now

    def _hang_up_current(self) -> None:
        """End the connection the device holds, so that a device waiting on it wakes (end of file)
        and looks at the descriptor anew, and give it the time to: it then finds the new client."""
        current = socket.socket(fileno=os.dup(self.fd))
        try:
            current.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass  # its far end is gone already
        finally:
            current.close()
        time.sleep(HAND_OVER_S)

    def close(self) -> None:
        """Stop accepting, close every descriptor (a connected client reads EOF), remove the socket."""
        try:
            os.write(self._wake_write, b"x")
        except OSError:
            pass
        self._thread.join(timeout=2)
        self._listener.close()
        for fd in (self.fd, self._wake_read, self._wake_write):
            try:
                os.close(fd)
            except OSError:
                pass
        try:
            self.path.unlink()
        except OSError:
            pass
