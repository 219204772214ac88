"""The actor's serial driver (actor.driver.SerialCart) against the real virtual cart over a real pty.

Timing is checked from the device's side, in its record: what the firmware would have seen.
"""

from __future__ import annotations

import bisect
import logging
import time

import pytest

from actor.driver import (
    CartAlreadyConnectedError,
    CartDisconnectedError,
    CartError,
    CartFirmwareError,
    CartFrameError,
    CartLateReplyError,
    CartNotConnectedError,
    CartPowerUpError,
    CartTimeoutError,
    FrameTracker,
    SerialCart,
)
from protocol.firmware import ACKNOWLEDGE, ERROR_POWER_UP, ERROR_TIMEOUT, ProtocolError, StatusFrame, voltage_to_command
from simulator.plant.effects import PlantParams
from simulator.virtual_cart import FaultPlan, VirtualCart, reply_times_ms, status_periods_ms
from simulator.virtual_cart.record import of_kind

pytestmark = pytest.mark.usefixtures("quiet_gc")


@pytest.fixture(scope="module")
def params_file(tmp_path_factory: pytest.TempPathFactory) -> str:
    path = tmp_path_factory.mktemp("plant") / "plain.json"
    PlantParams().with_effects(only=["dead_zone", "coulomb_friction"]).save(path)
    return str(path)


@pytest.fixture
def virtual_cart(params_file: str):
    """Starts virtual carts (in a thread, on a real pty) and stops them after the test."""
    started: list[VirtualCart] = []
    drivers: list[SerialCart] = []

    def make(**options) -> VirtualCart:
        cart = VirtualCart(params_path=params_file, **options).start()
        started.append(cart)
        return cart

    make.drivers = drivers
    yield make
    for driver in drivers:
        driver.disconnect()
    for cart in started:
        cart.stop()


def connected(make, **options) -> tuple[VirtualCart, SerialCart]:
    device = make(**options)
    driver = SerialCart(device.port)
    make.drivers.append(driver)
    driver.connect()
    return device, driver


def run(driver: SerialCart, voltage: float, loops: int, reply_delay_s: float = 0.0) -> list:
    readings = []
    for _ in range(loops):
        readings.append(driver.read_status())
        if reply_delay_s:
            time.sleep(reply_delay_s)
        driver.send_voltage(voltage)
    return readings


def consumed(device: VirtualCart) -> list[dict]:
    return [c for c in of_kind(device.records, "command") if not c["discarded"]]


def test_connect_does_the_power_up_handshake(virtual_cart) -> None:
    device = virtual_cart(seed=1)
    with SerialCart(device.port) as driver:
        assert driver.is_connected and driver.handshake_error == ERROR_POWER_UP
        run(driver, 0.0, 5)
        records = device.records
    statuses = {s["loop"]: s for s in of_kind(records, "status")}
    ack = next(c for c in of_kind(records, "command") if c["byte"] == ACKNOWLEDGE)
    assert statuses[ack["loop"]]["error"] == ERROR_POWER_UP
    assert all(s["error"] is None for loop, s in statuses.items() if loop > ack["loop"])
    assert not driver.is_connected


def test_steady_50hz_exchange_as_the_device_sees_it(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=2)
    readings = run(driver, 0.0, 100)
    records = device.records
    periods = status_periods_ms(records)[5:]
    replies = reply_times_ms(records)[5:]
    assert abs(float(sorted(periods)[len(periods) // 2]) - 20.0) < 0.5
    assert float(sorted(replies)[len(replies) // 2]) < 3.0
    assert [t["loop"] for t in of_kind(records, "timeout")] in ([], [0]) and driver.bad_frames == 0
    sent_counts = [s["counts"] for s in of_kind(records, "status")]
    assert [r.counts for r in readings] == sent_counts[-len(readings) - 1:-1] or \
        [r.counts for r in readings] == sent_counts[-len(readings):]


def test_positive_voltage_moves_the_position_up_negative_down(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=3, start_position=0.1)
    start = driver.read_status().position
    driver.send_voltage(0.8)
    up = run(driver, 0.8, 20)[-1].position
    down = run(driver, -0.8, 40)[-1].position
    assert abs(start - 0.1) < 0.01
    assert up > start + 0.05 and down < up - 0.05


def test_late_pc_gets_the_timeout_error_and_acknowledge_clears_it(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=4)
    run(driver, 0.8, 15)
    driver.read_status()
    time.sleep(0.08)  # the PC stalls past the 50 ms window
    with pytest.raises(CartLateReplyError) as raised:
        driver.read_status()
    assert raised.value.code == ERROR_TIMEOUT
    timeout = [t for t in of_kind(device.records, "timeout") if t["loop"] > 0]  # (loop 0: before we connected)
    assert len(timeout) == 1
    time.sleep(0.15)  # the wheel coasts to a stop; the device keeps reporting 0x82
    stopped = [s for s in of_kind(device.records, "status") if s["t_ns"] > timeout[0]["t_ns"]]
    assert stopped and all(s["error"] == ERROR_TIMEOUT and s["voltage"] == 0.0 for s in stopped)
    reading = driver.acknowledge()  # answered like any reading
    driver.send_voltage(0.0)
    later = run(driver, 0.0, 5)
    assert abs(later[-1].counts - reading.counts) <= 3, "the motor was stopped: the wheel should not move"
    assert all(s["error"] is None for s in of_kind(device.records, "status")[-4:])


def test_an_answer_after_the_window_gets_the_timeout_error(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=4)
    run(driver, 0.0, 3)
    driver.read_status()
    time.sleep(0.07)
    driver.send_voltage(0.5)  # too late: the firmware stopped the motor and discards this byte
    with pytest.raises(CartLateReplyError):
        driver.read_status()
    assert consumed(device)[-1]["byte"] != voltage_to_command(0.5)
    driver.acknowledge()
    driver.send_voltage(0.0)
    assert len(run(driver, 0.0, 3)) == 3


def test_dropped_bytes_are_resynchronised_or_named(virtual_cart, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    device, driver = connected(virtual_cart, seed=5, faults=FaultPlan(drop_rate=0.02))
    readings, named = [], []
    for _ in range(80):
        try:
            readings.append(driver.read_status())
            driver.send_voltage(0.0)
        except CartFrameError as error:
            named.append(error)
    sent = {s["counts"] for s in of_kind(device.records, "status")}
    assert driver.bad_frames > 0 and len(readings) >= 50
    assert all(r.counts in sent for r in readings)
    handshake = next(c["loop"] for c in of_kind(device.records, "command") if c["byte"] == ACKNOWLEDGE)
    late = [t for t in of_kind(device.records, "timeout") if t["loop"] > handshake]
    assert not late, "bad frames must still be answered in time"
    dropped = {f["loop"] for f in of_kind(device.records, "fault") if f["kind"] == "drop" and f["loop"] > handshake}
    # each frame that lost a byte was either skipped and counted (resynchronised) or raised, by name
    assert dropped and driver.bad_frames + len(named) >= len(dropped)
    assert all(type(e) is CartFrameError and str(e).startswith(str(device.port)) for e in named)


def test_corrupted_bytes_are_caught_unless_they_look_like_motion(virtual_cart, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    device, driver = connected(virtual_cart, seed=6, start_position=0.2, faults=FaultPlan(corrupt_rate=0.03))
    readings, named = [], []
    for _ in range(100):
        try:
            readings.append(driver.read_status())
            driver.send_voltage(0.5 if len(readings) % 40 < 20 else -0.5)
        except (CartFrameError, CartLateReplyError, CartPowerUpError) as error:
            named.append(error)
            if isinstance(error, CartFirmwareError):  # a flipped bit 7 seen twice running
                driver.acknowledge()
                driver.send_voltage(0.0)
    statuses = of_kind(device.records, "status")
    sends = [s["t_ns"] for s in statuses]
    source = [statuses[bisect.bisect_right(sends, r.received_ns) - 1] for r in readings]
    errors = [abs(r.counts - s["counts"]) for r, s in zip(readings, source)]
    assert driver.bad_frames > 0 and len(readings) >= 60
    # A flip in the low position byte (or the lowest bit of the high one) looks like motion;
    # every larger flip, and every flip of the quadrature count, is caught.
    assert max(errors) <= 256
    assert all(r.quadrature_errors == 0 for r in readings)
    faults = of_kind(device.records, "fault")
    assert sum(e > 0 for e in errors) <= sum(f["index"] in (0, 1) for f in faults)
    # caught, and only what was corrupted: no clean frame is refused, and every error raised is a named one
    assert driver.bad_frames + len(named) <= len({f["loop"] for f in faults})
    assert all(str(e).startswith(str(device.port)) for e in named)


def test_stalled_device_raises_timeout_then_the_link_gets_back_in_step(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=7, faults=FaultPlan(stall_ms=300, stall_at_s=0.3))
    with pytest.raises(CartTimeoutError):
        run(driver, 0.3, 40)
    timeouts = 1
    while True:  # as an actor would: keep reading until the device is back
        try:
            driver.read_status()
            break
        except CartTimeoutError:
            timeouts += 1
            assert timeouts < 6
    assert timeouts >= 2, "a 300 ms stall outlasts two 100 ms read timeouts"
    driver.send_voltage(0.0)
    readings = run(driver, 0.0, 6, reply_delay_s=0.003)
    assert len(readings) == 6
    # In step: each answer is consumed in the loop of the status it answers, so the device
    # measures the 3 ms the PC waited (a byte queued from before would show ~0 ms).
    assert all(c["reply_ms"] >= 3.0 for c in consumed(device)[-5:])
    assert [f["kind"] for f in of_kind(device.records, "fault")] == ["stall"]


def test_an_extra_byte_is_found_and_drained(virtual_cart, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    device, driver = connected(virtual_cart, seed=8)
    run(driver, 0.0, 3)
    driver.send_command(0)  # no status waits for it: it would answer the next status early
    run(driver, 0.0, 6, reply_delay_s=0.003)
    assert driver.drained_bytes >= 1
    assert all(c["reply_ms"] >= 3.0 for c in consumed(device)[-4:])


def test_unplug_raises_disconnected(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=9, faults=FaultPlan(unplug_at_s=0.3))
    with pytest.raises(CartDisconnectedError):
        run(driver, 0.0, 50)
    assert not driver.is_connected
    with pytest.raises(CartNotConnectedError):
        driver.read_status()
    driver.disconnect()  # harmless once the port is gone


def test_disconnect_leaves_the_motor_commanded_to_zero(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=10)
    run(driver, 0.8, 10)
    driver.disconnect()
    time.sleep(0.08)
    last = consumed(device)[-1]
    assert last["byte"] == 0 and consumed(device)[-2]["byte"] == voltage_to_command(0.8)


def test_reconnect_acknowledges_the_timeout_the_disconnect_caused(virtual_cart) -> None:
    device, driver = connected(virtual_cart, seed=11)
    run(driver, 0.0, 3)
    driver.disconnect()
    time.sleep(0.15)  # the device times out waiting and falls silent
    driver.connect()
    assert driver.handshake_error == ERROR_TIMEOUT
    assert len(run(driver, 0.0, 5)) == 5


def test_connect_wakes_a_device_left_waiting(virtual_cart) -> None:
    device = virtual_cart(seed=12)
    time.sleep(0.3)  # its first status went unanswered: it timed out and waits in silence
    with SerialCart(device.port) as driver:
        assert driver.handshake_error == ERROR_POWER_UP  # the first error stays latched
        assert len(run(driver, 0.0, 5)) == 5


def test_hopeless_line_fails_the_handshake_with_a_named_error(virtual_cart, caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.ERROR)
    device = virtual_cart(seed=13, faults=FaultPlan(drop_rate=0.9))
    driver = SerialCart(device.port, connect_timeout_s=1.0)
    with pytest.raises(CartFrameError):
        driver.connect()
    assert not driver.is_connected


def test_misuse_fails_clearly(virtual_cart, tmp_path) -> None:
    with pytest.raises(CartNotConnectedError):
        SerialCart("/dev/null-cart").read_status()
    with pytest.raises(CartDisconnectedError, match="cannot open"):
        SerialCart(str(tmp_path / "no-such-port")).connect()
    with pytest.raises(ValueError, match="read_timeout_s"):
        SerialCart("/dev/x", read_timeout_s=0)
    device, driver = connected(virtual_cart, seed=14)
    with pytest.raises(CartAlreadyConnectedError):
        driver.connect()
    driver.read_status()
    with pytest.raises(ProtocolError):
        driver.send_voltage(1.5)
    with pytest.raises(ValueError):
        driver.send_command(256)
    assert issubclass(CartLateReplyError, CartError) and issubclass(CartTimeoutError, CartError)


def test_frame_tracker_unwraps_and_rejects_impossible_jumps() -> None:
    tracker = FrameTracker()
    period = 20_000_000
    first = tracker.accept(StatusFrame(32700, 0, 0, None), 0, 0)
    assert first.counts == 32700
    wrapped = StatusFrame(-32736, 0, 0, None)  # 100 counts on, across the int16 wrap
    assert tracker.judge(wrapped, period) is None
    assert tracker.accept(wrapped, period, 0).counts == 32800
    assert "jumped" in tracker.judge(StatusFrame(-32736 + 2000, 0, 0, None), 2 * period)
    assert "off the current speed" in tracker.judge(StatusFrame(-32736 + 100 + 400, 0, 0, None), 2 * period)
    assert tracker.judge(StatusFrame(-32736 + 110, 0, 0, None), 2 * period) is None
    assert "window" in tracker.judge(StatusFrame(-32736 + 100, 0, 60, None), 2 * period)
    assert "quadrature" in tracker.judge(StatusFrame(-32736 + 100, 1, 0, None), 2 * period)
    # Two statuses that agree with each other overrule one bad accepted baseline.
    tracker = FrameTracker()
    tracker.accept(StatusFrame(5000, 0, 0, None), 0, 0)  # (a corrupted one, accepted)
    assert tracker.judge(StatusFrame(1000, 0, 0, None), period) is not None
    assert tracker.judge(StatusFrame(1010, 0, 0, None), 2 * period) is None
    assert tracker.accept(StatusFrame(1010, 0, 0, None), 2 * period, 0).counts == 1010


def test_the_third_garbled_status_in_a_row_raises_as_the_readme_says(virtual_cart) -> None:
    """README: "after 3 bad frames in a row it raises a named error" (it raised on the 4th)."""
    device = virtual_cart(seed=1, faults=FaultPlan(drop_rate=0.75))   # statuses arrive as broken bursts
    driver = SerialCart(device.port, connect_timeout_s=2.0)
    with pytest.raises(CartFrameError, match="3 garbled statuses"):
        driver.connect()
    assert driver.bad_frames == 3
    with pytest.raises(ValueError, match="max_bad_frames must be >= 1"):
        SerialCart(device.port, max_bad_frames=0)
