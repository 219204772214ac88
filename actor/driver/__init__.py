"""The PC's side of the cart's serial link: ``SerialCart`` and its named errors."""

from actor.driver.errors import (
    CartAlreadyConnectedError,
    CartDisconnectedError,
    CartError,
    CartFirmwareError,
    CartFrameError,
    CartLateReplyError,
    CartNotConnectedError,
    CartPowerUpError,
    CartTimeoutError,
)
from actor.driver.frames import CartReading, FrameTracker
from actor.driver.serial_cart import SerialCart

__all__ = [
    "CartAlreadyConnectedError", "CartDisconnectedError", "CartError", "CartFirmwareError", "CartFrameError",
    "CartLateReplyError", "CartNotConnectedError", "CartPowerUpError", "CartReading", "CartTimeoutError",
    "FrameTracker", "SerialCart",
]
