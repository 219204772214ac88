"""pyserial's URL handler for ``unix:///path``: a serial port over a UNIX stream socket (the
virtual cart's ``--socket``). ``serial.serial_for_url`` finds it once ``actor.driver`` is in
``serial.protocol_handler_packages`` (``actor.driver.link`` puts it there).

It is pyserial's ``socket://`` handler with an AF_UNIX socket, an exact ``in_waiting`` (FIONREAD)
and no pause on closing."""

from __future__ import annotations

import fcntl
import socket
import struct
import termios
import urllib.parse

from serial.serialutil import SerialException
from serial.urlhandler import protocol_socket


class Serial(protocol_socket.Serial):
    """A serial port over a UNIX stream socket."""

    def open(self) -> None:
        self.logger = None
        if self._port is None:
            raise SerialException("Port must be configured before it can be used.")
        if self.is_open:
            raise SerialException("Port is already open.")
        path = self.from_url(self.portstr)
        self._socket = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            self._socket.connect(path)
        except OSError as error:
            self._socket.close()
            self._socket = None
            raise SerialException(f"Could not open port {self.portstr}: {error}") from None
        self._socket.setblocking(False)
        self.is_open = True
        self.reset_input_buffer()

    def from_url(self, url: str) -> str:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "unix" or not parts.path:
            raise SerialException(f"expected unix:///path/to/socket, got {url!r}")
        return parts.path

    @property
    def in_waiting(self) -> int:
        if not self.is_open:
            raise protocol_socket.PortNotOpenError()
        return struct.unpack("i", fcntl.ioctl(self._socket.fileno(), termios.FIONREAD, b"\0\0\0\0"))[0]

    def close(self) -> None:
        if self.is_open and self._socket is not None:
            try:
                self._socket.close()
            except OSError:
                pass
            self._socket = None
        self.is_open = False
