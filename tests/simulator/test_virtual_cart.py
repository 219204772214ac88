"""The virtual Arduino over a real pseudo-terminal, spoken to byte by byte with pyserial.

These tests play the PC by hand (no driver) so they check the device alone: the power-up
error and its acknowledge, the reply-time byte, one command per loop, the stretched loop, the
timeout that stops the motor and silences the device, the faults, the record and the CLI.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import serial

from protocol.firmware import ACKNOWLEDGE, ERROR_POWER_UP, ERROR_TIMEOUT, decode_status, voltage_to_command
from simulator.plant.effects import PlantParams
from simulator.virtual_cart import FaultPlan, VirtualCart, read_records, status_periods_ms
from simulator.virtual_cart.record import of_kind

pytestmark = pytest.mark.usefixtures("quiet_gc")

REPO = Path(__file__).resolve().parents[2]
PYTHON = sys.executable


@pytest.fixture(scope="module")
def params_file(tmp_path_factory: pytest.TempPathFactory) -> str:
    """A plain plant (dead zone and Coulomb friction) so motion tests do not hang on the fitted values."""
    path = tmp_path_factory.mktemp("plant") / "plain.json"
    PlantParams().with_effects(only=["dead_zone", "coulomb_friction"]).save(path)
    return str(path)


@pytest.fixture
def device(params_file: str):
    """Opens a virtual cart's port and a raw client on it *before* the device starts, so the client
    sees the very first status; yields (cart, client); stops both."""
    made: list[tuple[VirtualCart, serial.Serial]] = []

    def make(**options) -> tuple[VirtualCart, serial.Serial]:
        cart = VirtualCart(params_path=options.pop("params_path", params_file), **options)
        client = serial.Serial(cart.open(), 115200, timeout=0.2)
        made.append((cart, client))
        cart.start()
        return cart, client

    yield make
    for cart, client in made:
        client.close()
        cart.stop()


def read_frame(client: serial.Serial, timeout_s: float = 0.2):
    client.timeout = timeout_s
    frame = client.read(4)
    if len(frame) != 4:
        raise TimeoutError(f"got {len(frame)} bytes of a status within {timeout_s} s")
    return decode_status(frame)


def acknowledge(client: serial.Serial) -> None:
    status = read_frame(client)
    assert status.error == ERROR_POWER_UP
    client.write(bytes([ACKNOWLEDGE]))


def exchange(client: serial.Serial, command: int, loops: int, delay_s: float = 0.0) -> list:
    statuses = []
    for _ in range(loops):
        statuses.append(read_frame(client))
        if delay_s:
            time.sleep(delay_s)
        client.write(bytes([command]))
    return statuses


def test_power_up_error_until_acknowledged(device) -> None:
    cart, client = device(seed=1)
    first = read_frame(client)
    assert first.error == ERROR_POWER_UP
    client.write(b"\x00")  # a plain command does not clear the error
    assert read_frame(client).error == ERROR_POWER_UP
    client.write(bytes([ACKNOWLEDGE]))
    cleared = read_frame(client)
    assert cleared.error is None and cleared.reply_ms is not None


def test_reply_byte_reports_how_long_the_pc_took(device) -> None:
    cart, client = device(seed=1)
    acknowledge(client)
    exchange(client, 0, 1, delay_s=0.008)
    status = read_frame(client)
    assert 8 <= status.reply_ms <= 30  # (a busy machine may add to the 8 ms we waited)
    answered = [r for r in of_kind(cart.records, "command") if not r["discarded"]]
    assert answered[-1]["elapsed_ms"] == status.reply_ms


def test_steady_exchange_keeps_the_20ms_period(device) -> None:
    cart, client = device(seed=2)
    acknowledge(client)
    exchange(client, 0, 50)
    periods = status_periods_ms(cart.records)[2:]
    assert abs(float(sorted(periods)[len(periods) // 2]) - 20.0) < 0.5
    replies = [r["reply_ms"] for r in of_kind(cart.records, "command")]
    assert sorted(replies)[len(replies) // 2] < 5.0


def test_late_answer_stretches_the_loop_to_the_next_tick(device) -> None:
    cart, client = device(seed=2)
    acknowledge(client)
    exchange(client, 0, 3)
    exchange(client, 0, 1, delay_s=0.026)
    exchange(client, 0, 2)
    statuses = of_kind(cart.records, "status")
    late = [r for r in of_kind(cart.records, "command") if r["elapsed_ms"] >= 20]
    assert len(late) == 1
    loop = late[0]["loop"]
    stretched = (statuses[loop + 1]["t_ns"] - statuses[loop]["t_ns"]) / 1e6
    assert late[0]["elapsed_ms"] + 0.5 < stretched < late[0]["elapsed_ms"] + 5.0
    assert statuses[loop + 1]["reply_ms"] == late[0]["elapsed_ms"]


def test_one_command_byte_per_loop(device) -> None:
    cart, client = device(seed=3)
    acknowledge(client)
    exchange(client, 0, 2)
    read_frame(client)
    client.write(bytes([0x11, 0x22]))
    read_frame(client)  # 0x22 waits in the port and answers this status at once
    time.sleep(0.03)
    commands = of_kind(cart.records, "command")
    assert [c["byte"] for c in commands[-2:]] == [0x11, 0x22]
    # Consumed in the next loop as soon as the device looked (0 ms unless this machine is busy).
    assert commands[-1]["elapsed_ms"] < 10 and commands[-1]["loop"] == commands[-2]["loop"] + 1


def test_positive_command_turns_the_wheel_up_and_negative_down(device) -> None:
    cart, client = device(seed=4)
    acknowledge(client)
    start = read_frame(client).counts
    client.write(bytes([voltage_to_command(0.8)]))
    up = exchange(client, voltage_to_command(0.8), 15)[-1].counts
    down = exchange(client, voltage_to_command(-0.8), 30)[-1].counts
    assert up > start + 200
    assert down < up - 200


def test_timeout_stops_the_motor_then_waits_for_a_byte(device) -> None:
    cart, client = device(seed=5)
    acknowledge(client)
    exchange(client, voltage_to_command(0.8), 15)
    read_frame(client)  # ... and do not answer it
    with pytest.raises(TimeoutError):
        read_frame(client, timeout_s=0.25)  # after the timeout the firmware sends nothing
    records = cart.records
    assert len(of_kind(records, "timeout")) == 1
    client.write(b"\x00")  # discarded: it answers a status from long ago
    stopped = exchange(client, 0, 7) + [read_frame(client)]
    assert all(s.error == ERROR_TIMEOUT for s in stopped)
    assert abs(stopped[-1].counts - stopped[2].counts) <= 2, "the motor should be stopped"
    commands = of_kind(cart.records, "command")
    discarded = [c for c in commands if c["discarded"]]
    assert len(discarded) == 1 and discarded[0]["byte"] == 0
    after = [s for s in of_kind(cart.records, "status") if s["t_ns"] > of_kind(records, "timeout")[0]["t_ns"]]
    assert after and all(s["voltage"] == 0.0 for s in after)
    client.write(bytes([ACKNOWLEDGE]))
    assert read_frame(client).error is None


def test_record_matches_the_bytes_on_the_wire_under_byte_faults(device) -> None:
    cart, client = device(seed=6, faults=FaultPlan(drop_rate=0.05, corrupt_rate=0.05))
    received = bytearray()
    client.timeout = 0.005
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        burst = client.read(8)
        if burst:
            received.extend(burst)
            client.write(b"\x00")  # answer each burst, whole or not, to keep the loop going
    time.sleep(0.03)
    records = cart.records
    sent = bytes.fromhex("".join(r["bytes"] for r in of_kind(records, "status")))
    assert bytes(received) == sent[:len(received)] and len(sent) - len(received) <= 4
    faults = of_kind(records, "fault")
    kinds = {f["kind"] for f in faults}
    assert kinds == {"drop", "corrupt"}
    frames = 4 * len(of_kind(records, "status"))
    assert len(sent) == frames - sum(f["kind"] == "drop" for f in faults)


def test_stall_freezes_the_device(device) -> None:
    cart, client = device(seed=7, faults=FaultPlan(stall_ms=300, stall_at_s=0.2))
    acknowledge(client)
    arrivals = []
    deadline = time.monotonic() + 0.8
    while time.monotonic() < deadline:
        read_frame(client, timeout_s=0.5)
        arrivals.append(time.monotonic())
        client.write(b"\x00")
    gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
    assert 0.28 < max(gaps) < 0.45
    assert sorted(gaps)[len(gaps) // 2] < 0.025
    assert [f["kind"] for f in of_kind(cart.records, "fault")] == ["stall"]


def test_unplug_closes_the_port(device) -> None:
    cart, client = device(seed=8, faults=FaultPlan(unplug_at_s=0.2))
    acknowledge(client)
    with pytest.raises((serial.SerialException, OSError, TimeoutError)):
        for _ in range(50):
            read_frame(client)
            client.write(b"\x00")
    assert cart.wait(1.0) and cart.end_reason == "unplugged"
    with pytest.raises((serial.SerialException, OSError)):
        client.write(b"\x00")
        client.read(1) or client.read(1)


def test_unplug_fires_while_the_device_waits_silently_for_a_pc(params_file: str) -> None:
    # No PC: the first status times out and the firmware waits, sending nothing, for a byte that never comes.
    cart = VirtualCart(params_path=params_file, seed=8, faults=FaultPlan(unplug_at_s=0.3))
    try:
        cart.start()
        assert cart.wait(2.0), "the unplug must end the silent wait"
    finally:
        cart.stop()
    records = cart.records
    start, timeout = records[0]["t_ns"], of_kind(records, "timeout")
    unplug = [f for f in of_kind(records, "fault") if f["kind"] == "unplug"]
    assert cart.end_reason == "unplugged" and records[-1]["reason"] == "unplugged"
    assert len(timeout) == 1 and len(of_kind(records, "status")) == 1, "one status, then silence"
    assert len(unplug) == 1 and unplug[0]["waiting"] is True and unplug[0]["loop"] == 0
    assert 0.3 <= (unplug[0]["t_ns"] - start) / 1e9 < 0.4, "at its time, not at a loop top that never comes"


def test_cli_unplug_ends_the_process_with_no_pc(params_file: str) -> None:
    process = run_cli("--params", params_file, "--unplug-at", "0.5")
    try:
        out, err = process.communicate(timeout=20)
    finally:
        process.kill()
    assert process.returncode == 0, err
    assert out.startswith("/dev/pts/") and "ended (unplugged)" in err


def test_duration_ends_the_loop_and_the_record_file_is_json_lines(params_file: str, tmp_path: Path) -> None:
    record = tmp_path / "device.jsonl"
    cart = VirtualCart(params_path=params_file, seed=9, duration_s=0.3, record_path=record, keep_records=False)
    try:
        cart.start()
        assert cart.wait(2.0)
    finally:
        cart.stop()
    records = read_records(record)
    assert cart.end_reason == "duration" and records[-1] == {**records[-1], "event": "end", "reason": "duration"}
    assert records[0]["event"] == "start" and of_kind(records, "status")[0]["error"] == ERROR_POWER_UP
    assert cart.records == []


def run_cli(*args: str, **kwargs) -> subprocess.Popen:
    return subprocess.Popen([PYTHON, "-m", "deploy.cli", "virtual-cart", *args], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, **kwargs)


def test_cli_prints_the_port_first_and_serves_it(params_file: str, tmp_path: Path) -> None:
    record = tmp_path / "cli.jsonl"
    process = run_cli("--duration", "3", "--record", str(record), "--seed", "3", "--params", params_file,
                      "--effects-off", "coulomb_friction")
    try:
        port = process.stdout.readline().strip()
        assert port.startswith("/dev/pts/"), port
        with serial.Serial(port, 115200, timeout=0.3) as client:
            time.sleep(0.2)  # by now the device has timed out waiting for a PC and fallen silent
            client.reset_input_buffer()
            client.write(b"\x00")  # wakes it; the byte is discarded as stale
            status = read_frame(client, timeout_s=0.5)
            client.write(bytes([ACKNOWLEDGE]))
            assert status.error == ERROR_POWER_UP
            assert read_frame(client).error is None
        process.send_signal(signal.SIGTERM)
        assert process.wait(5) == 0
    finally:
        process.kill()
        process.wait()
    records = read_records(record)
    assert records[-1]["event"] == "end" and records[-1]["reason"] == "stopped"
    assert ACKNOWLEDGE in [c["byte"] for c in of_kind(records, "command")]


@pytest.mark.parametrize("args, names", [
    (["--drop-rate", "1.5"], "--drop-rate"),
    (["--stall-ms", "100"], "--stall-at"),
    (["--effects-off", "no_such_effect"], "no_such_effect"),
    (["--params", "/nonexistent/plant.json"], "/nonexistent/plant.json"),
    (["--duration", "0"], "--duration"),
    (["--seed", "-1"], "--seed"),
    (["--stall-ms", "nan", "--stall-at", "1"], "--stall-ms"),
    (["--realtime", "100"], "--realtime"),
    (["--record", "/proc/nope/cart.jsonl"], "--record /proc/nope/cart.jsonl"),
    (["--params", "{binary}"], "not UTF-8"),
])
def test_cli_rejects_bad_options_naming_them(params_file: str, args: list[str], names: str, tmp_path: Path) -> None:
    binary = tmp_path / "plant.json"
    binary.write_bytes(bytes(range(256)))
    args = [str(binary) if a == "{binary}" else a for a in args]
    process = run_cli(*args, *([] if "--params" in args else ["--params", params_file]))
    try:
        out, err = process.communicate(timeout=20)
    finally:
        process.kill()
    assert process.returncode == 2 and names in err and out == ""
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err


def test_serves_the_package_default_plant(device) -> None:
    cart, client = device(params_path=None, seed=10)
    acknowledge(client)
    statuses = exchange(client, voltage_to_command(0.6), 10)
    assert all(s.error is None for s in statuses[1:])
    assert cart.params_path is None and not of_kind(cart.records, "timeout")


class BusyAfterSending(VirtualCart):
    """The device busy 8 ms after each status it sends (its own work, or this process descheduled):
    a command that comes meanwhile arrived then, as at a microcontroller's UART."""

    def _send(self, data: bytes, loop: int) -> int:
        sent_ns = super()._send(data, loop)
        time.sleep(0.008)
        return sent_ns


def test_a_command_is_stamped_when_it_arrives_not_when_the_busy_device_reads_it(params_file: str) -> None:
    cart = BusyAfterSending(params_path=params_file, seed=7)
    client = serial.Serial(cart.open(), 115200, timeout=0.2)
    try:
        cart.start()
        acknowledge(client)
        exchange(client, 0, 20)                  # each answered at once, while the device is busy
        time.sleep(0.05)
        answered = [r for r in of_kind(cart.records, "command") if not r["discarded"]][1:]
        replies = sorted(r["reply_ms"] for r in answered)
        assert len(replies) >= 15 and replies[len(replies) // 2] < 4.0, replies   # the device's 8 ms not charged
        assert sorted(r["taken_ms"] for r in answered)[len(answered) // 2] > 4.0    # but recorded, as its own
    finally:
        client.close()
        cart.stop()


def test_replies_are_counted_apart_from_discarded_commands_and_timeouts(device) -> None:
    from simulator.virtual_cart.record import reply_counts

    cart, client = device(seed=8)
    acknowledge(client)
    exchange(client, 0, 5)
    read_frame(client)                                   # not answered: the device times out
    with pytest.raises(TimeoutError):
        read_frame(client, timeout_s=0.15)
    client.write(b"\x00")                                # discarded: it answers that old status
    exchange(client, 0, 3)
    time.sleep(0.05)
    counts = reply_counts(cart.records)
    assert counts["discarded"] == 1 and counts["late"] == 1
    assert counts["replies"] == sum(1 for r in of_kind(cart.records, "command") if not r["discarded"]) >= 8
