"""Timing of the virtual cart and the serial driver, as the device sees it.

Runs ``dcmotor virtual-cart`` as a subprocess (on a real pty) and a 50 Hz driver loop
(``actor.driver.SerialCart``, a proportional controller following a slow sine), then reads the
device's --record file and prints, as one JSON object on the last line of stdout:

- status period p50/p99/max (ms): the interval between the device's status sends;
- reply time p50/p99/max (ms): command arrival minus its status's send, device side;
- the same period seen by the driver (arrival of statuses), and counts of timeouts/bad frames.

    .venv/bin/python tests/bench/virtual_cart_timing.py --seconds 60
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from actor.driver import CartError, SerialCart  # noqa: E402
from simulator.virtual_cart.record import of_kind, read_records, summary_ms  # noqa: E402

SETTLE_LOOPS = 10
"""Loops after the handshake left out (the driver's in-step probe answers 9 ms late on purpose)."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="length of the 50 Hz exchange")
    parser.add_argument("--params", help="plant parameter file for the virtual cart (default: the package's)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    if not args.seconds > 0:
        parser.error("--seconds must be > 0")

    with tempfile.TemporaryDirectory() as folder:
        record = Path(folder) / "device.jsonl"
        command = [sys.executable, "-m", "deploy.cli", "virtual-cart", "--record", str(record),
                   "--seed", str(args.seed), "--duration", str(args.seconds + 30)]
        if args.params:
            command += ["--params", args.params]
        device = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, text=True)
        try:
            port = device.stdout.readline().strip()
            if not port:
                print("virtual cart did not start (see its stderr above)", file=sys.stderr)
                return 1
            driver_side = run_driver(port, args.seconds)
        finally:
            device.send_signal(signal.SIGTERM)
            try:
                device.wait(10)
            except subprocess.TimeoutExpired:
                device.kill()
                device.wait()
        records = read_records(record)

    result = timing_summary(records, driver_side)
    result["seconds"] = args.seconds
    result["command"] = " ".join(["tests/bench/virtual_cart_timing.py", *(sys.argv[1:] if argv is None else argv)])
    print(json.dumps(result))
    return 0


def run_driver(port: str, seconds: float) -> dict:
    received, errors = [], []
    with SerialCart(port) as cart:
        start = time.monotonic()
        while time.monotonic() - start < seconds:
            try:
                reading = cart.read_status()
            except CartError as error:
                errors.append(type(error).__name__)
                continue
            received.append(reading.received_ns)
            target = 0.3 * math.sin(2 * math.pi * (time.monotonic() - start) / 4.0)
            voltage = max(-1.0, min(1.0, 4.0 * (target - reading.position)))
            cart.send_voltage(round(voltage, 3))
        bad_frames, drained = cart.bad_frames, cart.drained_bytes
        end_ns = time.perf_counter_ns()
    return {"received_ns": received, "errors": errors, "bad_frames": bad_frames, "drained": drained, "end_ns": end_ns}


def timing_summary(records: list[dict], driver_side: dict) -> dict:
    statuses = of_kind(records, "status")
    acks = [c["loop"] for c in of_kind(records, "command") if c["byte"] == 0x80 and not c["discarded"]]
    first = (acks[0] if acks else 0) + SETTLE_LOOPS
    steady = [s for s in statuses if s["loop"] >= first and s["t_ns"] <= driver_side["end_ns"]]
    loops = {s["loop"] for s in steady}
    commands = [c for c in of_kind(records, "command") if c["loop"] in loops and not c["discarded"]]
    periods = np.diff([s["t_ns"] for s in steady]) / 1e6
    replies = np.array([c["reply_ms"] for c in commands])
    seen = np.diff(driver_side["received_ns"][SETTLE_LOOPS:]) / 1e6
    return {
        "status_period_ms": summary_ms(periods),
        "reply_time_ms": summary_ms(replies),
        "driver_status_interval_ms": summary_ms(seen),
        "loops": len(steady),
        "device_timeouts": sum(1 for t in of_kind(records, "timeout") if t["loop"] >= first),
        "driver_errors": driver_side["errors"],
        "bad_frames": driver_side["bad_frames"],
        "drained_bytes": driver_side["drained"],
        "cpus": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


if __name__ == "__main__":
    sys.exit(main())
