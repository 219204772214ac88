"""Named failures of the serial link to the cart's Arduino (see ``actor.serial_driver``).

Every way the link can go wrong on the hardware path ends in one of these, so that the
actor can decide per kind: reconnect, acknowledge and go on, or stop the run.
"""

from __future__ import annotations


class CartError(RuntimeError):
    """Base of every failure of the serial link to the cart."""


class CartNotConnectedError(CartError):
    """An operation that needs an open port was called before connect() or after disconnect()."""


class CartDisconnectedError(CartError):
    """The port went away (unplugged, closed by the device, or I/O error on it)."""


class CartTimeoutError(CartError):
    """No status arrived within the read timeout (the device stalled or stopped sending)."""


class CartFrameError(CartError):
    """Too many consecutive statuses were short, garbled or implausible to resynchronise."""


class CartFirmwareError(CartError):
    """The firmware reports an error code (bit 7 of byte 3) in consecutive statuses."""

    def __init__(self, message: str, code: int) -> None:
        super().__init__(message)
        self.code = code
        """The firmware's error byte, e.g. 0x81 or 0x82."""


class CartPowerUpError(CartFirmwareError):
    """The firmware reports 0x81 (just powered up) where it should not: it reset mid-run,
    or the handshake could not clear it."""


class CartLateReplyError(CartFirmwareError):
    """The firmware reports 0x82: no command came within 50 ms, so it stopped the motor.
    ``SerialCart.acknowledge()`` clears it."""
