"""The virtual cart's socket transport (``--socket``, ``unix:///path``) with the same driver:
the exchange, a reconnect and an unplug as on the pty, and the command's bad input.

Timing is read from the device's record, as for the pty (``test_serial_driver``)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest

from actor.driver import CartDisconnectedError, SerialCart
from protocol.firmware import ERROR_POWER_UP, ERROR_TIMEOUT
from simulator.virtual_cart import FaultPlan, VirtualCart, reply_times_ms, status_periods_ms
from simulator.virtual_cart.record import of_kind
from tests.actor.test_serial_driver import params_file, run  # noqa: F401 - the fixture, shared

ROOT = Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.usefixtures("quiet_gc")


@pytest.fixture
def socket_cart(params_file, tmp_path):  # noqa: F811 - the shared fixture
    started = []

    def make(**options) -> VirtualCart:
        cart = VirtualCart(params_path=params_file, socket_path=tmp_path / f"cart{len(started)}.sock", **options).start()
        started.append(cart)
        return cart

    yield make
    for cart in started:
        cart.stop()


def test_the_driver_speaks_to_the_cart_over_a_unix_socket_at_50hz(socket_cart) -> None:
    device = socket_cart(seed=2)
    assert device.port.startswith("unix://")
    with SerialCart(device.port) as driver:
        assert driver.handshake_error == ERROR_POWER_UP
        readings = run(driver, 0.3, 100)
        records = device.records
    periods, replies = status_periods_ms(records)[5:], reply_times_ms(records)[5:]
    assert abs(float(sorted(periods)[len(periods) // 2]) - 20.0) < 0.5
    assert float(sorted(replies)[len(replies) // 2]) < 3.0
    assert [t["loop"] for t in of_kind(records, "timeout")] in ([], [0]) and driver.bad_frames == 0
    assert readings[-1].counts > readings[0].counts  # the command reached the motor


def test_a_client_that_goes_and_comes_back_is_served_again(socket_cart) -> None:
    device = socket_cart(seed=11)
    driver = SerialCart(device.port)
    driver.connect()
    run(driver, 0.0, 3)
    driver.disconnect()
    time.sleep(0.15)  # the device times out waiting and falls silent, as with a pty
    driver.connect()
    assert driver.handshake_error == ERROR_TIMEOUT and len(run(driver, 0.0, 5)) == 5
    other = SerialCart(device.port)  # a second client takes over, as a cable plugged in again
    other.connect()
    assert len(run(other, 0.0, 5)) == 5
    other.disconnect()
    driver.disconnect()


def test_an_unplugged_socket_cart_raises_disconnected(socket_cart) -> None:
    device = socket_cart(seed=9, faults=FaultPlan(unplug_at_s=0.3))
    driver = SerialCart(device.port)
    driver.connect()
    with pytest.raises(CartDisconnectedError):
        run(driver, 0.0, 50)
    assert not driver.is_connected


def test_the_command_serves_a_socket_and_refuses_a_path_that_is_not_one(tmp_path) -> None:
    path = tmp_path / "cart.sock"
    cart = subprocess.Popen([sys.executable, "-m", "deploy.cli", "virtual-cart", "--socket", str(path), "--duration", "1"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    first = cart.stdout.readline().strip()
    assert first == f"unix://{path}"
    with SerialCart(first) as driver:
        assert len(run(driver, 0.0, 3)) == 3
    assert cart.wait(timeout=30) == 0 and not path.exists()
    taken = tmp_path / "file"
    taken.write_text("x")
    bad = subprocess.run([sys.executable, "-m", "deploy.cli", "virtual-cart", "--socket", str(taken)],
                         capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert bad.returncode == 2 and "--socket" in bad.stderr and "not a socket" in bad.stderr
    assert "Traceback" not in bad.stderr
