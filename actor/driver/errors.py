"""Named failures of the serial link to the cart's Arduino (see ``actor.driver.serial_cart``).

Every way the link can go wrong on the hardware path ends in one of these, so that the
actor can decide per kind: reconnect, acknowledge and go on, or stop the run.
"""

from __future__ import annotations

from protocol.firmware import ERROR_NAMES, ERROR_TIMEOUT


class CartError(RuntimeError):
    """Base of every failure of the serial link to the cart."""


class CartNotConnectedError(CartError):
    """An operation that needs an open port was called before connect() or after disconnect()."""


class CartAlreadyConnectedError(CartError):
    """connect() was called on a cart that is connected."""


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


def firmware_error(port: str, code: int, detail: str = "") -> CartFirmwareError:
    """The named error for a firmware error code confirmed on ``port``."""
    message = f"{port}: firmware error {code:#04x} ({ERROR_NAMES.get(code, 'unknown')})" + (f"; {detail}" if detail else "")
    if code == ERROR_TIMEOUT:
        return CartLateReplyError(message + "; the motor is stopped, call acknowledge()", code)
    return CartPowerUpError(message + "; the device reset", code)
