"""The firmware's protocol state machine as a pure-Python reference: no I/O, no clock.

This is the executable spec the C firmware (deploy/arduino/protocol.c) and the virtual Arduino
both follow; deploy/arduino/test_vectors.json is generated from it and the C module is checked
against those vectors byte for byte. Byte encoding lives in ``protocol.firmware``.

How a caller (the firmware's main loop or a virtual Arduino) drives it, one 20 ms loop at a time:

    frame, voltage = logic.begin_loop(counts, quadrature_errors)   # loop top
    send(frame); apply(voltage)
    byte = receive(until 50 ms after the loop top)
    if byte arrived after t ms:
        logic.command_received(byte, t)
        wait until loop_period_ms(t) ms after this loop top          # the next loop top
    else:
        logic.timed_out(); apply(0.0)                                # motor stopped
        byte = receive(no deadline)                                  # resynchronise
        logic.command_received(byte, t)                              # discarded (stale)
        wait for the next 1 ms tick after the byte arrived            # the next loop top

The rules (those of the authors' published firmware, which generated the real data):

1. The firmware is the clock. A loop starts every 20 ms; it snapshots the encoder and sends one
   4-byte status (``protocol.firmware.encode_status``).
2. A command byte is applied at the top of the loop AFTER the one it answers, the same instant
   the position reported next is snapshotted: the delay from snapshot to actuation is constant.
   ``begin_loop`` applies the previous loop's command and returns the voltage it drives.
3. While an error is latched the motor gets zero (PWM 0), whatever the command says; the
   direction output still follows bit 7 of the command (it drives nothing at PWM 0).
4. Power-up latches error 0x81. The acknowledge 0x80 (direction bit, zero magnitude) clears a
   latched error at the top of the loop that applies it, so that loop's status already reports
   no error; the acknowledge itself drives zero.
5. A latched error is reported in byte 3 of every status (code with bit 7 set) until
   acknowledged. Otherwise byte 3 is the ms the PC took to answer the previous status, counted
   from the loop top and clamped to 7 bits.
6. A command must arrive within 50 ms of the loop top. If none has, the motor is stopped at
   once and timeout error 0x82 is latched, unless an error is latched already (the first error
   is kept). The firmware then sends nothing until a byte arrives, and discards that byte (it
   answers a status from long ago): the next loop applies zero.
7. Loop length: 20 ms when the answer came within 20 ms; otherwise the loop ends at the next
   1 ms tick after the answer (``loop_period_ms``). After a timeout the next loop starts at the
   next tick after the discarded byte.
8. Exactly one command byte is consumed per loop; further bytes wait for the following loops.
   (A loop begun with no byte recorded, e.g. after a stall, re-applies the last command.)
9. Byte 2 of the status is the decoder's quadrature-error counter (uint8, wrapping); bytes 0-1
   the int16 position counter, both snapshotted at the loop top.

The quadrature decoder (the firmware's pin-change interrupt) is modelled by
``QuadratureDecoder``: positive rotation is the Gray sequence BA = 00 -> 10 -> 11 -> 01 -> 00,
one count per edge (11,208 counts per revolution); a jump of both lines at once cannot be
resolved, so it adds one quadrature error and no count. Counts wrap at int16, errors at uint8.
"""

from __future__ import annotations

from protocol.firmware import (
    ACKNOWLEDGE,
    ERROR_FLAG,
    ERROR_POWER_UP,
    ERROR_TIMEOUT,
    PERIOD_MS,
    command_to_pwm,
    command_to_voltage,
    encode_status,
    wrap_counts,
)

REPLY_MS_MAX = 0x7F
"""Byte 3 carries the reply time in 7 bits; bit 7 is the error flag."""


def loop_period_ms(reply_ms: int) -> int:
    """Length of a loop whose command arrived ``reply_ms`` after its top (rule 7)."""
    if reply_ms < 0:
        raise ValueError(f"reply_ms must be >= 0, got {reply_ms}")
    return PERIOD_MS if reply_ms < PERIOD_MS else reply_ms + 1


def _check_byte(name: str, value: int) -> int:
    if not isinstance(value, int) or not 0 <= value <= 0xFF:
        raise ValueError(f"{name} must be an int in 0..255, got {value!r}")
    return value


class FirmwareLogic:
    """The protocol state machine of one firmware run, from power-up."""

    def __init__(self) -> None:
        self.error: int | None = ERROR_POWER_UP
        """Latched error code (0x81 at power-up), None when clear."""
        self.last_command: int = 0
        """The command applied at the next loop top (0 at power-up and after a discard)."""
        self.reply_ms: int = 0
        """ms the PC took to answer the last status (reported when no error is latched)."""
        self.discard_next: bool = False
        """True after a timeout: the next byte that arrives is stale and is discarded."""
        self.pwm: int = 0
        """The 8-bit PWM compare value applied now (magnitude << 1, 0 while an error is latched)."""
        self.reverse: bool = False
        """The direction output applied now: bit 7 of the command applied at the loop top."""
        self.voltage: float = 0.0
        """The normalised voltage applied now, in [-1, 1]."""
        self._awaiting_command = False

    def begin_loop(self, counts: int, quadrature_errors: int) -> tuple[bytes, float]:
        """Top of a 20 ms loop: apply the last command (0 while an error is latched), clear a latched
        error if the last command was the acknowledge 0x80, and return (the 4-byte status to send,
        the normalised voltage to apply now)."""
        if self.discard_next:
            raise RuntimeError("begin_loop after timed_out: the firmware waits for (and discards) a byte first")
        command = self.last_command
        self.reverse = bool(command & ERROR_FLAG)
        if self.error is None:
            self.pwm = command_to_pwm(command)
            self.voltage = command_to_voltage(command) + 0.0  # + 0.0 turns -0.0 into 0.0
        else:
            self.pwm = 0
            self.voltage = 0.0
        if command == ACKNOWLEDGE:
            self.error = None
        frame = encode_status(wrap_counts(counts), quadrature_errors & 0xFF, min(self.reply_ms, REPLY_MS_MAX), self.error)
        self._awaiting_command = True
        return frame, self.voltage

    def command_received(self, command: int, elapsed_ms: int) -> None:
        """A command byte arrived elapsed_ms after the loop top (the next status reports it)."""
        _check_byte("command", command)
        if not isinstance(elapsed_ms, int) or elapsed_ms < 0:
            raise ValueError(f"elapsed_ms must be an int >= 0, got {elapsed_ms!r}")
        if self.discard_next:
            # Rule 6: the late answer is stale; the next loop applies zero.
            self.discard_next = False
            self.last_command = 0
            return
        if not self._awaiting_command:
            raise RuntimeError("command_received twice in one loop: the firmware reads one byte per loop")
        self._awaiting_command = False
        self.last_command = command
        self.reply_ms = elapsed_ms

    def timed_out(self) -> None:
        """No command within 50 ms: latch the timeout error 0x82 (unless one is latched), stop the
        motor; the next byte that arrives is discarded as stale (see discard_next)."""
        if not self._awaiting_command:
            raise RuntimeError("timed_out outside a loop's wait for a command")
        self._awaiting_command = False
        if self.error is None:
            self.error = ERROR_TIMEOUT
        self.reply_ms = 0xFF  # never reported: an error is always latched until the next answer
        self.pwm = 0
        self.voltage = 0.0
        self.discard_next = True


class QuadratureDecoder:
    """The firmware's quadrature decode: one pin-change interrupt per edge of line A or B."""

    # Position of each BA state (B = bit 1, A = bit 0) along the positive Gray sequence 00 10 11 01.
    _GRAY_INDEX = {0b00: 0, 0b10: 1, 0b11: 2, 0b01: 3}

    def __init__(self, state: int = 0, counts: int = 0, errors: int = 0) -> None:
        """``state`` is the BA pin state read at start-up (B = bit 1, A = bit 0)."""
        if state not in self._GRAY_INDEX:
            raise ValueError(f"quadrature state must be 0..3 (B<<1 | A), got {state!r}")
        self.state = state
        self.counts = wrap_counts(counts)
        self.errors = errors & 0xFF

    @classmethod
    def step_for(cls, previous: int, current: int) -> int | None:
        """Count change for a BA transition: +1, -1, 0, or None when both lines changed (an error)."""
        delta = (cls._GRAY_INDEX[current] - cls._GRAY_INDEX[previous]) % 4
        return {0: 0, 1: 1, 2: None, 3: -1}[delta]

    def pins_changed(self, state: int) -> None:
        """The interrupt read BA pin state ``state``."""
        if state not in self._GRAY_INDEX:
            raise ValueError(f"quadrature state must be 0..3 (B<<1 | A), got {state!r}")
        step = self.step_for(self.state, state)
        self.state = state
        if step is None:
            self.errors = (self.errors + 1) & 0xFF
        else:
            self.counts = wrap_counts(self.counts + step)


__all__ = ["FirmwareLogic", "QuadratureDecoder", "loop_period_ms", "REPLY_MS_MAX"]
