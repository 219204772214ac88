"""Generate deploy/arduino/test_vectors.json from the Python reference (protocol.firmware_logic).

Each scenario is a list of harness events (the input language of host/protocol_harness.c) and
the lines the reference says the firmware must print for them. tests/deploy/test_firmware_host.py runs
the C harness on the events and compares its output line by line.

    .venv/bin/python deploy/arduino/gen_test_vectors.py           # rewrite the file
    .venv/bin/python deploy/arduino/gen_test_vectors.py --check   # exit 1 if it is stale
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE.parents[1]) not in sys.path:  # run as a script from anywhere in the checkout
    sys.path.insert(0, str(HERE.parents[1]))

from protocol.firmware import ACKNOWLEDGE, TIMEOUT_MS  # noqa: E402
from protocol.firmware_logic import FirmwareLogic, QuadratureDecoder, loop_period_ms  # noqa: E402

VECTORS_PATH = HERE / "test_vectors.json"
RANDOM_SEED = 20261214

# Positive rotation, one count per step: BA = 00 -> 10 -> 11 -> 01.
FORWARD = [0b10, 0b11, 0b01, 0b00]


class Recorder:
    """Runs events through the Python reference and records them with the expected output."""

    def __init__(self) -> None:
        self.events: list[str] = []
        self.expected: list[str] = []
        self.logic = FirmwareLogic()
        self.encoder = QuadratureDecoder()

    def _record(self, event: str, output: str | None) -> None:
        self.events.append(event)
        if output is not None:
            self.expected.append(output)

    def reset(self) -> None:
        self.logic = FirmwareLogic()
        self.encoder = QuadratureDecoder()
        self._record("reset", None)

    def quadinit(self, pins: int, counts: int, errors: int) -> None:
        self.encoder = QuadratureDecoder(pins, counts, errors)
        self._record(f"quadinit {pins} {counts} {errors}", None)

    def quad(self, pins: int) -> None:
        self.encoder.pins_changed(pins)
        self._record(f"quad {pins}", f"quad {self.encoder.counts} {self.encoder.errors}")

    def loop(self) -> None:
        frame, _voltage = self.logic.begin_loop(self.encoder.counts, self.encoder.errors)
        status = " ".join(f"{byte:02x}" for byte in frame)
        self._record("loop", f"status {status} pwm {self.logic.pwm} reverse {int(self.logic.reverse)}")

    def cmd(self, command: int, elapsed_ms: int) -> None:
        discarded = self.logic.discard_next
        self.logic.command_received(command, elapsed_ms)
        output = "cmd discarded" if discarded else f"cmd period {loop_period_ms(elapsed_ms)}"
        self._record(f"cmd {command} {elapsed_ms}", output)

    def timeout(self) -> None:
        self.logic.timed_out()
        self._record("timeout", f"timeout pwm {self.logic.pwm}")

    def period(self, reply_ms: int) -> None:
        self._record(f"period {reply_ms}", f"period {loop_period_ms(reply_ms)}")

    def scenario(self, name: str, description: str) -> dict:
        return {"name": name, "description": description, "events": self.events, "expected": self.expected}


def power_up() -> dict:
    r = Recorder()
    for command in (0x7F, 0xFF, 0x01):  # commands are locked out until acknowledged
        r.loop()
        r.cmd(command, 4)
    r.loop()
    return r.scenario("power_up_error", "0x81 repeats and the motor stays off until the PC acknowledges")


def acknowledge() -> dict:
    r = Recorder()
    r.loop()
    r.cmd(ACKNOWLEDGE, 3)
    r.loop()  # the acknowledge clears the error at this loop top: the status reports 3 ms
    r.cmd(0x40, 12)
    r.loop()
    r.cmd(0xC0, 9)
    r.loop()
    r.cmd(ACKNOWLEDGE, 5)  # with no error latched it simply drives zero
    r.loop()
    r.loop()  # no answer in between: the last command is applied again
    return r.scenario("acknowledge", "0x80 clears the power-up error; commands apply one loop later")


def reply_ms() -> dict:
    r = Recorder()
    r.loop()
    r.cmd(ACKNOWLEDGE, 1)
    for elapsed in (0, 1, 7, 19, 20, 21, 35, 49, 50, 126, 127, 128, 200, 255):
        r.loop()
        r.cmd(0x10, elapsed)
    r.loop()
    for reply in (0, 19, 20, 21, 49, 100, 254):
        r.period(reply)
    return r.scenario("reply_ms", "byte 3 is the reply time clamped to 7 bits; late answers lengthen the loop")


def timeout() -> dict:
    r = Recorder()
    r.loop()
    r.cmd(ACKNOWLEDGE, 2)
    r.loop()
    r.cmd(0x7F, 6)
    r.loop()  # full speed
    r.timeout()  # motor stopped at once
    r.cmd(0x7F, 255)  # the late answer: discarded
    r.loop()  # 0x82, zero
    r.cmd(0x20, 5)  # locked out
    r.loop()
    r.timeout()  # a second timeout keeps 0x82 and discards again
    r.cmd(ACKNOWLEDGE, 255)  # even an acknowledge is discarded when stale
    r.loop()
    r.cmd(ACKNOWLEDGE, 8)
    r.loop()  # cleared
    r.cmd(0x90, 11)
    r.loop()  # reverse, PWM 32
    r.loop()
    return r.scenario("timeout", "no answer within 50 ms latches 0x82, stops the motor, discards the next byte")


def timeout_keeps_first_error() -> dict:
    r = Recorder()
    r.loop()
    r.timeout()
    r.cmd(0x30, 255)
    r.loop()  # still 0x81: the first error is the one reported
    r.cmd(ACKNOWLEDGE, 4)
    r.loop()
    return r.scenario("timeout_keeps_first_error", "a timeout while 0x81 is latched keeps 0x81")


def every_command() -> dict:
    r = Recorder()
    r.loop()
    r.cmd(ACKNOWLEDGE, 1)
    for command in range(256):
        r.loop()
        r.cmd(command, command % TIMEOUT_MS)
    r.loop()
    return r.scenario("every_command", "each of the 256 command bytes -> PWM (magnitude << 1) and direction (bit 7)")


def quadrature() -> dict:
    r = Recorder()
    for previous in range(4):  # all 16 transitions, each from a fresh state
        for current in range(4):
            r.quadinit(previous, 0, 0)
            r.quad(current)
    r.quadinit(0, 0, 0)
    for _ in range(3):  # three forward cycles, then back past zero
        for pins in FORWARD:
            r.quad(pins)
    for _ in range(4):
        for pins in reversed([0b00] + FORWARD[:3]):
            r.quad(pins)
    r.quad(0b11)  # both lines jump from 00: error, no count
    r.quad(0b00)  # and back: another error
    return r.scenario("quadrature", "Gray-code steps count +/-1; a jump of both lines counts an error")


def quadrature_wrapping() -> dict:
    r = Recorder()
    r.loop()
    r.cmd(ACKNOWLEDGE, 1)
    r.quadinit(0, 32766, 254)
    for pins in FORWARD:  # 32766 -> 32767 -> -32768 -> -32767 -> -32766
        r.quad(pins)
        r.loop()
        r.cmd(0, 2)
    for pins in (0b11, 0b00, 0b11):  # errors 254 -> 255 -> 0 -> 1
        r.quad(pins)
        r.loop()
        r.cmd(0, 2)
    for pins in (0b01, 0b11, 0b10, 0b00) * 2:  # backwards over the wrap again
        r.quad(pins)
    r.loop()
    return r.scenario("quadrature_wrapping", "counts wrap at int16 and errors at uint8, in the status frames too")


def random_session() -> dict:
    """A long mixed run: encoder motion, answers on time and late, timeouts, acknowledges."""
    rng = random.Random(RANDOM_SEED)
    r = Recorder()
    pins = 0
    for _ in range(600):
        for _ in range(rng.randrange(0, 6)):
            if rng.random() < 0.03:
                pins ^= 0b11  # an unresolvable jump
            else:
                index = FORWARD.index(pins)
                pins = FORWARD[(index + rng.choice((1, -1))) % 4]
            r.quad(pins)
        r.loop()
        if rng.random() < 0.05:
            r.timeout()
            r.cmd(rng.randrange(256), 255)
            continue
        command = ACKNOWLEDGE if (r.logic.error is not None and rng.random() < 0.5) else rng.randrange(256)
        r.cmd(command, rng.choice((rng.randrange(0, 20), rng.randrange(0, TIMEOUT_MS))))
    r.loop()
    return r.scenario("random_session", f"600 loops of mixed events, random.Random({RANDOM_SEED})")


SCENARIOS = (power_up, acknowledge, reply_ms, timeout, timeout_keeps_first_error, every_command,
             quadrature, quadrature_wrapping, random_session)


def build_vectors() -> dict:
    """All scenarios, as written to test_vectors.json."""
    return {
        "generated_by": "deploy/arduino/gen_test_vectors.py from protocol/firmware_logic.py",
        "harness": "deploy/arduino/host/protocol_harness.c (events on stdin, outputs on stdout)",
        "scenarios": [make() for make in SCENARIOS],
    }


def render(vectors: dict) -> str:
    """The file's exact text (one event or output per line keeps diffs readable)."""
    return json.dumps(vectors, indent=1) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if the file differs from a fresh generation")
    parser.add_argument("--output", type=Path, default=VECTORS_PATH, help="where to write (default: %(default)s)")
    args = parser.parse_args(argv)
    text = render(build_vectors())
    if args.check:
        current = args.output.read_text() if args.output.exists() else ""
        if current != text:
            print(f"{args.output} is stale: run {Path(__file__).name} to regenerate it", file=sys.stderr)
            return 1
        return 0
    args.output.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
