"""The C firmware against the Python reference: protocol.c and quadrature.c compiled for the host
and checked with shared vectors (deploy/arduino/test_vectors.json); the AVR build and its size; and
the real firmware image on simavr (protocol, clock, timeout, watchdog, real-time pty)."""

from __future__ import annotations

import importlib.util
import json
import os
import re
import select
import shutil
import subprocess
import time
from pathlib import Path

import pytest

ARDUINO_DIR = Path(__file__).resolve().parents[2] / "deploy" / "arduino"
VECTORS_PATH = ARDUINO_DIR / "test_vectors.json"
HOST_CC = shutil.which("gcc") or shutil.which("cc")
AVR_TOOLS = ("avr-gcc", "avr-objcopy", "avr-size", "avr-nm")
REQUIRED_SCENARIOS = {
    "power_up_error", "acknowledge", "reply_ms", "timeout", "timeout_keeps_first_error",
    "every_command", "quadrature", "quadrature_wrapping", "random_session",
}

needs_host_cc = pytest.mark.skipif(HOST_CC is None, reason="no host C compiler (gcc/cc) on PATH to build the test harness")
needs_avr = pytest.mark.skipif(
    not all(shutil.which(tool) for tool in AVR_TOOLS) or shutil.which("make") is None,
    reason="avr-gcc toolchain or make absent (apt-get install gcc-avr avr-libc binutils-avr make)",
)


def load_generator():
    spec = importlib.util.spec_from_file_location("gen_test_vectors", ARDUINO_DIR / "gen_test_vectors.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if HOST_CC is None:
        pytest.skip("no host C compiler (gcc/cc) on PATH to build the test harness")
    binary = tmp_path_factory.mktemp("harness") / "protocol_harness"
    # The same strict flags as `make host`; -pedantic -std=c11 shows the logic is plain C.
    command = [HOST_CC, "-O2", "-std=c11", "-pedantic", "-Wall", "-Wextra", "-Werror", "-Wshadow",
               "-Wstrict-prototypes", "-o", str(binary), "host/protocol_harness.c", "protocol.c", "quadrature.c"]
    result = subprocess.run(command, cwd=ARDUINO_DIR, capture_output=True, text=True, timeout=60)
    assert result.returncode == 0, f"harness build failed:\n{result.stderr}"
    return binary


def run_harness(binary: Path, events: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([str(binary)], input="\n".join(events) + "\n", capture_output=True, text=True, timeout=20)


def test_vectors_are_up_to_date_with_the_python_reference() -> None:
    generator = load_generator()
    assert VECTORS_PATH.read_text() == generator.render(generator.build_vectors()), (
        "deploy/arduino/test_vectors.json is stale: run .venv/bin/python deploy/arduino/gen_test_vectors.py")


def test_vectors_cover_every_required_behaviour() -> None:
    vectors = json.loads(VECTORS_PATH.read_text())
    names = {scenario["name"] for scenario in vectors["scenarios"]}
    assert REQUIRED_SCENARIOS <= names
    expected = [line for scenario in vectors["scenarios"] for line in scenario["expected"]]
    assert any(line.endswith(" 81 pwm 0 reverse 0") for line in expected)  # power-up error
    assert any(line.startswith("status") and " 82 pwm 0" in line for line in expected)  # timeout error
    assert "cmd discarded" in expected and "timeout pwm 0" in expected
    assert any(line.startswith("quad -32768") for line in expected)  # int16 wrap
    assert {f"pwm {2 * m} reverse {r}" for m in range(128) for r in (0, 1)} <= {
        line.split(" ", 5)[5] for line in expected if line.startswith("status")}


@needs_host_cc
@pytest.mark.parametrize("name", sorted(REQUIRED_SCENARIOS))
def test_c_protocol_matches_the_python_reference(harness: Path, name: str) -> None:
    vectors = json.loads(VECTORS_PATH.read_text())
    scenario = next(s for s in vectors["scenarios"] if s["name"] == name)
    result = run_harness(harness, scenario["events"])
    assert result.returncode == 0, result.stderr
    got = result.stdout.splitlines()
    for index, (c_line, python_line) in enumerate(zip(got, scenario["expected"])):
        assert c_line == python_line, f"{name}: output {index} differs (C | Python): {c_line!r} | {python_line!r}"
    assert len(got) == len(scenario["expected"]), f"{name}: C printed {len(got)} lines, Python {len(scenario['expected'])}"


@needs_host_cc
def test_harness_rejects_bad_events_naming_the_line(harness: Path) -> None:
    result = run_harness(harness, ["loop", "cmd 300 5"])
    assert result.returncode == 2
    assert "line 2" in result.stderr and "BYTE must be an integer in 0..255" in result.stderr
    result = run_harness(harness, ["jump"])
    assert result.returncode == 2 and "unknown event" in result.stderr


def test_protocol_logic_is_plain_c_without_avr_headers() -> None:
    for name in ("protocol.c", "protocol.h", "quadrature.c", "quadrature.h"):
        includes = re.findall(r'#include\s*[<"]([^>"]+)', (ARDUINO_DIR / name).read_text())
        assert includes and not [header for header in includes if header.startswith(("avr/", "util/"))], name


@needs_avr
def test_avr_firmware_builds_and_fits_an_uno(tmp_path: Path) -> None:
    build = tmp_path / "build"
    result = subprocess.run(["make", "-C", str(ARDUINO_DIR), f"BUILD={build}", "all", "check-size"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    hex_lines = (build / "firmware.hex").read_text().splitlines()
    assert hex_lines[-1] == ":00000001FF" and all(line.startswith(":") for line in hex_lines)
    match = re.search(r"flash (\d+) / 32256 bytes, static RAM (\d+) / 2048 bytes", result.stdout)
    assert match, result.stdout
    flash, ram = map(int, match.groups())
    assert 0 < flash <= 32256 and 0 < ram <= 2048
    symbols = subprocess.run(["avr-nm", str(build / "firmware.elf")], capture_output=True, text=True, timeout=30).stdout
    # The encoder ISR, the 1 kHz tick and the watchdog-safe early stop are all linked in.
    for symbol in ("__vector_3", "__vector_7", "early_stop"):
        assert re.search(rf"\b{symbol}\b", symbols), symbol


@needs_avr
def test_check_size_fails_when_the_limit_is_exceeded(tmp_path: Path) -> None:
    result = subprocess.run(["make", "-C", str(ARDUINO_DIR), f"BUILD={tmp_path / 'build'}", "FLASH_MAX=100", "check-size"],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode != 0 and "too large" in result.stdout


# --- The real firmware image on simavr's ATmega328P: hardware layer, clock and watchdog. -----

needs_simavr = pytest.mark.skipif(
    not all(shutil.which(tool) for tool in AVR_TOOLS) or shutil.which("make") is None or HOST_CC is None
    or not Path("/usr/include/simavr/sim_avr.h").exists() or not Path("/usr/include/libelf.h").exists(),
    reason="libsimavr-dev or libelf-dev (apt-get install libsimavr-dev libelf-dev), avr-gcc or make absent",
)


class SimulatedUno:
    """deploy/arduino/sim/firmware_sim running a firmware image, in simulated time."""

    def __init__(self, driver: Path, elf: Path) -> None:
        self.process = subprocess.Popen([str(driver), str(elf)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=subprocess.DEVNULL)
        self.buffer = b""

    def ask(self, command: str) -> list[str]:
        self.process.stdin.write(command.encode() + b"\n")
        self.process.stdin.flush()
        deadline = time.monotonic() + 20
        while b"\n" not in self.buffer:
            remaining = deadline - time.monotonic()
            ready, _, _ = select.select([self.process.stdout], [], [], max(remaining, 0))
            chunk = os.read(self.process.stdout.fileno(), 4096) if ready else b""
            if not chunk:
                raise AssertionError(f"firmware_sim gave no answer to {command!r} (exit {self.process.poll()})")
            self.buffer += chunk
        line, self.buffer = self.buffer.split(b"\n", 1)
        return line.decode().split()

    def status(self, limit_us: int = 100_000) -> tuple[int, bytes] | None:
        """(simulated µs the frame started, the 4 bytes), or None when the firmware stays silent."""
        answer = self.ask(f"status {limit_us}")
        if answer[0] == "nostatus":
            return None
        assert answer[0] == "status", answer
        return int(answer[1]), bytes(int(b) for b in answer[3:7])

    def until(self, t_us: int) -> None:
        assert self.ask(f"until {t_us}")[0] == "at"

    def send(self, byte: int) -> int:
        return int(self.ask(f"send {byte}")[1])

    def encoder(self, pins: int) -> None:
        self.ask(f"encoder {pins}")

    def motor(self) -> tuple[int, str, int]:
        """(PWM driven on both channels, direction, enabled drivers bit mask)."""
        _, _, pwm_a, pwm_b, direction, enables = self.ask("motor")
        assert pwm_a == pwm_b, "the two driver channels must get the same PWM"
        return int(pwm_a), direction, int(enables)

    def close(self) -> None:
        if self.process.poll() is None:
            try:
                self.process.stdin.write(b"quit\n")
                self.process.stdin.close()
                self.process.wait(timeout=5)
            except (OSError, subprocess.TimeoutExpired):
                self.process.kill()
                self.process.wait(timeout=5)


@pytest.fixture(scope="module")
def simulator_build(tmp_path_factory: pytest.TempPathFactory) -> Path:
    build = tmp_path_factory.mktemp("sim_build")
    result = subprocess.run(["make", "-C", str(ARDUINO_DIR), f"BUILD={build}", "sim"], capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    return build


@pytest.fixture
def uno(simulator_build: Path):
    started: list[SimulatedUno] = []

    def start(image: str = "firmware.elf") -> SimulatedUno:
        started.append(SimulatedUno(simulator_build / "sim" / "firmware_sim", simulator_build / image))
        return started[-1]

    yield start
    for simulated in started:
        simulated.close()


FORWARD_PINS = [0b10, 0b11, 0b01, 0b00]
# (ms after the status to answer, or None to stay silent; command; encoder edges before answering)
SESSION = [
    (3, 0x40, []),             # power-up error: locked out
    (2, 0x80, []),             # acknowledge
    (5, 0x40, FORWARD_PINS),   # forward, half speed, applied next loop
    (19, 0xC0, FORWARD_PINS[:2]),
    (30, 0x7F, [0b00, 0b01]),  # late: the loop stretches to 31 ms; 0b00 is a double jump
    (0, 0x85, []),
    (None, 0x7F, []),          # timeout: motor stopped at 50 ms, late byte discarded
    (4, 0x10, []),             # locked out by 0x82
    (6, 0x80, []),
    (7, 0x90, [0b00, 0b10]),
    (1, 0x00, []),
]


def play(uno: SimulatedUno, session: list, logic, decoder) -> int:
    """Answer the firmware as `session` says, checking every status, PWM and loop start against
    the Python reference; returns the simulated time of the last status."""
    from protocol.firmware_logic import loop_period_ms

    previous_start, expected_gap_us, resync_sent = None, None, None
    for loop, (answer_ms, command, edges) in enumerate(session):
        status = uno.status()
        assert status is not None, f"loop {loop}: no status"
        start, frame = status
        expected_frame, _ = logic.begin_loop(decoder.counts, decoder.errors)
        assert frame == expected_frame, f"loop {loop}: status {frame.hex()} != reference {expected_frame.hex()}"
        if resync_sent is not None:
            assert 0 < start - resync_sent < 1_500, f"loop {loop}: not at the tick after the late byte"
        elif expected_gap_us is not None:
            # The 1 kHz tick is exact in simulation: loop tops fall on it (a few µs of code latency).
            assert abs(start - previous_start - expected_gap_us) <= 60, f"loop {loop}: {start - previous_start} µs"
        pwm, direction, enables = uno.motor()
        assert (pwm, direction, enables) == (logic.pwm, "reverse" if logic.reverse else "forward", 0b11), f"loop {loop}"
        for pins in edges:
            uno.encoder(pins)
            decoder.pins_changed(pins)
        if answer_ms is not None:
            uno.until(start + answer_ms * 1000 + 400)  # mid-millisecond: the firmware counts answer_ms
            uno.send(command)
            logic.command_received(command, answer_ms)
            expected_gap_us, resync_sent = loop_period_ms(answer_ms) * 1000, None
        else:
            uno.until(start + 49_500)
            assert uno.motor()[0] == logic.pwm, f"loop {loop}: the motor must run until the timeout"
            uno.until(start + 50_600)
            logic.timed_out()
            assert uno.motor()[0] == 0, f"loop {loop}: the motor must stop at the 50 ms timeout"
            assert uno.status(limit_us=200_000) is None, f"loop {loop}: after a timeout the firmware waits for a byte"
            resync_sent = uno.send(command)
            logic.command_received(command, 255)
        previous_start = start
    return previous_start


@needs_simavr
def test_firmware_image_speaks_the_reference_protocol_on_a_simulated_uno(uno) -> None:
    from protocol.firmware_logic import FirmwareLogic, QuadratureDecoder

    logic, decoder = FirmwareLogic(), QuadratureDecoder()
    play(uno(), list(SESSION), logic, decoder)
    assert decoder.counts == 6 + 1 and decoder.errors == 1  # the session did move the encoder


@needs_simavr
def test_watchdog_stops_the_motor_when_the_main_loop_hangs(uno) -> None:
    from protocol.firmware import ERROR_POWER_UP, decode_status
    from protocol.firmware_logic import FirmwareLogic, QuadratureDecoder

    hang_after = 10  # HANG_AFTER_LOOPS in deploy/arduino/Makefile
    simulated = uno("sim/firmware_hang.elf")
    logic = FirmwareLogic()
    session = [(2, 0x80, [])] + [(2, 0x7F, [])] * (hang_after - 1)
    last_start = play(simulated, session, logic, QuadratureDecoder())
    hang = last_start + 20_000
    simulated.until(hang + 1_000)
    assert simulated.motor()[0] == 254, "a hung loop leaves the motor running: what the watchdog is for"
    restart = simulated.status(limit_us=100_000)
    assert restart is not None, "the watchdog never reset the MCU"
    # WDTO_30MS is 32 ms nominal on the 128 kHz watchdog oscillator.
    assert 25_000 < restart[0] - hang < 45_000, restart[0] - hang
    assert decode_status(restart[1]).error == ERROR_POWER_UP
    assert simulated.motor()[0] == 0


@needs_simavr
def test_firmware_image_on_a_real_time_pseudo_terminal(simulator_build: Path) -> None:
    """--pty: the firmware image in real time behind a pseudo-terminal, driven through pyserial
    exactly as the Uno's USB serial port would be."""
    import serial

    from protocol.firmware import decode_status

    process = subprocess.Popen([str(simulator_build / "sim" / "firmware_sim"), "--pty", str(simulator_build / "firmware.elf")],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        ready, _, _ = select.select([process.stdout], [], [], 10)
        assert ready, "firmware_sim --pty printed no pty path"
        path = process.stdout.readline().split()[1]
        clean_starts: list[float] = []
        with serial.Serial(path, 115200, timeout=0.2) as port:
            deadline = time.monotonic() + 10
            while len(clean_starts) < 25 and time.monotonic() < deadline:
                frame = port.read(4)
                if len(frame) < 4:  # opened mid-frame, or the firmware timed out and waits for a byte
                    port.write(bytes([0x80]))
                    clean_starts.clear()
                    continue
                status = decode_status(frame)
                if status.error is not None:
                    port.write(bytes([0x80]))
                    clean_starts.clear()
                    continue
                clean_starts.append(time.monotonic())
                port.write(bytes([0x05]))
                assert status.reply_ms is not None and status.reply_ms < 50
        assert len(clean_starts) == 25, "no run of 25 clean statuses within 10 s"
        gaps = sorted(b - a for a, b in zip(clean_starts, clean_starts[1:]))
        assert 0.015 < gaps[len(gaps) // 2] < 0.030, f"median status interval {gaps[len(gaps) // 2]:.4f} s, want ~0.020"
    finally:
        process.terminate()
        try:
            process.wait(timeout=5)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait(timeout=5)
    assert process.returncode == 0, "firmware_sim --pty must stop cleanly on SIGTERM"
