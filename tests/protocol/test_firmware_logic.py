"""The Python reference of the firmware's protocol state machine (protocol.firmware_logic)."""

from __future__ import annotations

import itertools

import pytest

from protocol.firmware import (
    ACKNOWLEDGE,
    ERROR_POWER_UP,
    ERROR_TIMEOUT,
    PERIOD_MS,
    command_to_voltage,
    decode_status,
    voltage_to_command,
)
from protocol.firmware_logic import REPLY_MS_MAX, FirmwareLogic, QuadratureDecoder, loop_period_ms

FORWARD = [0b10, 0b11, 0b01, 0b00]


def acknowledged(reply_ms: int = 1) -> FirmwareLogic:
    """A firmware past its power-up error, waiting for the answer to a clean status."""
    logic = FirmwareLogic()
    logic.begin_loop(0, 0)
    logic.command_received(ACKNOWLEDGE, reply_ms)
    frame, _ = logic.begin_loop(0, 0)
    assert decode_status(frame).error is None
    return logic


def test_power_up_reports_0x81_and_locks_the_motor_out_until_acknowledged() -> None:
    logic = FirmwareLogic()
    assert logic.error == ERROR_POWER_UP
    for counts, command in [(5, 0x7F), (-7, 0xFF), (300, 0x01)]:
        frame, voltage = logic.begin_loop(counts, 2)
        status = decode_status(frame)
        assert (status.counts, status.quadrature_errors, status.error, status.reply_ms) == (counts, 2, ERROR_POWER_UP, None)
        assert voltage == 0.0 and logic.pwm == 0
        logic.command_received(command, 4)
    frame, voltage = logic.begin_loop(0, 0)
    assert decode_status(frame).error == ERROR_POWER_UP and voltage == 0.0


def test_acknowledge_clears_the_error_in_the_loop_that_applies_it() -> None:
    logic = FirmwareLogic()
    logic.begin_loop(0, 0)
    logic.command_received(ACKNOWLEDGE, 3)
    frame, voltage = logic.begin_loop(0, 0)
    status = decode_status(frame)
    assert status.error is None and status.reply_ms == 3
    assert logic.error is None
    assert voltage == 0.0 and str(voltage) == "0.0"  # the acknowledge drives zero, not -0.0


def test_a_command_is_applied_at_the_next_loop_top() -> None:
    logic = acknowledged()
    logic.command_received(voltage_to_command(0.7), 12)
    assert logic.voltage == 0.0  # not before the next loop top
    frame, voltage = logic.begin_loop(100, 0)
    assert voltage == pytest.approx(0.7, abs=1 / 127)
    assert voltage == command_to_voltage(voltage_to_command(0.7))
    assert decode_status(frame).reply_ms == 12
    logic.command_received(voltage_to_command(-0.3), 5)
    _, voltage = logic.begin_loop(100, 0)
    assert voltage == pytest.approx(-38 / 127) and logic.reverse and logic.pwm == 76


@pytest.mark.parametrize("command", [0x00, 0x01, 0x40, 0x7F, 0x80, 0x81, 0xC0, 0xFF])
def test_pwm_is_the_magnitude_doubled_and_bit_7_is_the_direction(command: int) -> None:
    logic = acknowledged()
    logic.command_received(command, 2)
    logic.begin_loop(0, 0)
    assert logic.pwm == (command & 0x7F) * 2
    assert logic.reverse == bool(command & 0x80)
    assert logic.voltage == command_to_voltage(command)


def test_direction_follows_the_command_even_while_an_error_is_latched() -> None:
    logic = FirmwareLogic()
    logic.begin_loop(0, 0)
    logic.command_received(0xFF, 1)
    logic.begin_loop(0, 0)
    assert logic.reverse and logic.pwm == 0 and logic.voltage == 0.0


@pytest.mark.parametrize("elapsed, reported", [(0, 0), (19, 19), (49, 49), (127, 127), (128, REPLY_MS_MAX), (1000, REPLY_MS_MAX)])
def test_reply_ms_is_reported_and_clamped_to_7_bits(elapsed: int, reported: int) -> None:
    logic = acknowledged()
    logic.command_received(0x10, elapsed)
    frame, _ = logic.begin_loop(0, 0)
    assert frame[3] == reported and decode_status(frame).reply_ms == reported


def test_timeout_stops_the_motor_latches_0x82_and_discards_the_late_byte() -> None:
    logic = acknowledged()
    logic.command_received(0x7F, 6)
    _, voltage = logic.begin_loop(0, 0)
    assert voltage == 1.0
    logic.timed_out()
    assert logic.voltage == 0.0 and logic.pwm == 0 and logic.error == ERROR_TIMEOUT and logic.discard_next
    logic.command_received(0x7F, 70)  # the late answer
    assert not logic.discard_next and logic.last_command == 0
    frame, voltage = logic.begin_loop(0, 0)
    assert decode_status(frame).error == ERROR_TIMEOUT and voltage == 0.0
    logic.command_received(0x20, 5)  # locked out until acknowledged
    frame, voltage = logic.begin_loop(0, 0)
    assert decode_status(frame).error == ERROR_TIMEOUT and voltage == 0.0
    logic.command_received(ACKNOWLEDGE, 8)
    frame, _ = logic.begin_loop(0, 0)
    assert decode_status(frame).reply_ms == 8
    logic.command_received(0x90, 3)
    _, voltage = logic.begin_loop(0, 0)
    assert voltage == pytest.approx(-16 / 127)


def test_a_stale_acknowledge_is_discarded_too() -> None:
    logic = acknowledged()
    logic.timed_out()
    logic.command_received(ACKNOWLEDGE, 60)
    frame, _ = logic.begin_loop(0, 0)
    assert decode_status(frame).error == ERROR_TIMEOUT


def test_a_timeout_keeps_an_error_already_latched() -> None:
    logic = FirmwareLogic()
    logic.begin_loop(0, 0)
    logic.timed_out()
    assert logic.error == ERROR_POWER_UP
    logic.command_received(0x30, 60)
    frame, _ = logic.begin_loop(0, 0)
    assert decode_status(frame).error == ERROR_POWER_UP


def test_the_last_command_is_reapplied_when_no_answer_is_recorded() -> None:
    logic = acknowledged()
    logic.command_received(0x40, 2)
    assert logic.begin_loop(0, 0)[1] == logic.begin_loop(0, 0)[1] == 64 / 127


def test_misuse_is_refused_with_a_clear_error() -> None:
    logic = acknowledged()
    logic.command_received(0x10, 2)
    with pytest.raises(RuntimeError, match="twice in one loop"):
        logic.command_received(0x10, 3)
    with pytest.raises(RuntimeError, match="outside a loop"):
        logic.timed_out()
    logic.begin_loop(0, 0)
    logic.timed_out()
    with pytest.raises(RuntimeError, match="discards"):
        logic.begin_loop(0, 0)
    with pytest.raises(ValueError, match="command"):
        logic.command_received(256, 3)
    with pytest.raises(ValueError, match="elapsed_ms"):
        logic.command_received(0, -1)


def test_loop_period_is_20_ms_or_the_next_tick_after_a_late_answer() -> None:
    assert [loop_period_ms(t) for t in (0, 19, 20, 21, 49)] == [PERIOD_MS, PERIOD_MS, 21, 22, 50]
    with pytest.raises(ValueError, match="reply_ms"):
        loop_period_ms(-1)


def test_status_counts_wrap_at_int16() -> None:
    logic = FirmwareLogic()
    assert decode_status(logic.begin_loop(32768, 257)[0]).counts == -32768
    assert logic.begin_loop(-1, 0)[0][:3] == b"\xff\xff\x00"


def test_quadrature_steps_follow_the_gray_sequence() -> None:
    decoder = QuadratureDecoder()
    for pins in FORWARD * 3:
        decoder.pins_changed(pins)
    assert (decoder.counts, decoder.errors) == (12, 0)
    for pins in [0b01, 0b11, 0b10, 0b00] * 5:
        decoder.pins_changed(pins)
    assert (decoder.counts, decoder.errors) == (-8, 0)


def test_quadrature_table_is_antisymmetric_and_flags_double_jumps() -> None:
    for previous, current in itertools.product(range(4), repeat=2):
        step = QuadratureDecoder.step_for(previous, current)
        both_changed = (previous ^ current) == 0b11
        assert (step is None) == both_changed
        if step is not None:
            assert QuadratureDecoder.step_for(current, previous) == -step
            assert abs(step) == (previous != current)


def test_quadrature_errors_count_and_wrap() -> None:
    decoder = QuadratureDecoder(state=0b00, counts=32767, errors=255)
    decoder.pins_changed(0b10)
    assert decoder.counts == -32768 and decoder.errors == 255
    decoder.pins_changed(0b01)  # both lines jumped
    assert decoder.counts == -32768 and decoder.errors == 0
    with pytest.raises(ValueError, match="quadrature state"):
        decoder.pins_changed(4)
    with pytest.raises(ValueError, match="quadrature state"):
        QuadratureDecoder(state=7)
