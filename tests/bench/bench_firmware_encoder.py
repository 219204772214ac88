"""How fast an encoder the firmware image decodes without losing a count, on simavr's ATmega328P.

Sweeps the encoder forward at shrinking edge intervals while the firmware runs its 20 ms loop
(status frames, answers 2 ms later), and finds the shortest interval at which every edge is
counted and no quadrature error is reported. Compares with the fastest wheel in the real data.

    .venv/bin/python tests/bench/bench_firmware_encoder.py

Last line of stdout: one JSON object. Needs avr-gcc, libsimavr-dev and libelf-dev.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from protocol.firmware import COUNTS_PER_REV, PERIOD_MS, decode_status  # noqa: E402

ARDUINO_DIR = ROOT / "deploy" / "arduino"
CYCLES_PER_US = 16
INTERVALS_CYCLES = [800, 400, 240, 160, 128, 112, 96, 88, 80, 72, 64, 56, 48, 40]
SWEEP_MS = 60  # three loops' worth of edges at every interval


class Simulator:
    def __init__(self, driver: Path, elf: Path) -> None:
        self.process = subprocess.Popen([str(driver), str(elf)], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                        stderr=subprocess.DEVNULL, text=True)

    def ask(self, command: str) -> list[str]:
        self.process.stdin.write(command + "\n")
        self.process.stdin.flush()
        line = self.process.stdout.readline()
        if not line:
            raise RuntimeError(f"firmware_sim ended on {command!r}")
        return line.split()

    def now_us(self) -> int:
        return int(self.ask("until 0")[1])

    def latest_status(self):
        """Run 25 ms (past the next loop top) and return the last status frame sent."""
        self.ask(f"until {self.now_us() + 25_000}")
        latest = None
        while (answer := self.ask("status 0"))[0] == "status":
            latest = decode_status(bytes(int(b) for b in answer[3:7]))
        return latest

    def close(self) -> None:
        self.process.stdin.write("quit\n")
        self.process.stdin.close()
        self.process.wait(timeout=10)


def data_max_edge_rate_hz() -> float | None:
    """Fastest wheel in the real data, in encoder edges per second (None without the data)."""
    try:
        import numpy as np

        from protocol.golfcart import DEFAULT_DATA_DIR
    except ImportError:
        return None
    files = sorted(Path(DEFAULT_DATA_DIR).glob("*.npz"))
    if not files:
        return None
    fastest = max(float(np.abs(np.load(f)["vel"]).max()) for f in files)
    return fastest * COUNTS_PER_REV * (1000 / PERIOD_MS)


def main() -> int:
    missing = [tool for tool in ("make", "avr-gcc", "cc") if shutil.which(tool) is None]
    headers = [h for h in ("/usr/include/simavr/sim_avr.h", "/usr/include/libelf.h") if not Path(h).exists()]
    if missing or headers:
        print(json.dumps({"skipped": f"needs make, avr-gcc, cc, libsimavr-dev, libelf-dev; missing {missing + headers}"}))
        return 0
    with tempfile.TemporaryDirectory() as build:
        subprocess.run(["make", "-s", "-C", str(ARDUINO_DIR), f"BUILD={build}", "sim"], check=True, timeout=120,
                       stdout=subprocess.DEVNULL)
        simulator = Simulator(Path(build) / "sim" / "firmware_sim", Path(build) / "firmware.elf")
        try:
            simulator.ask("autoanswer 128 2000")  # acknowledge, then zero: the motor stays off
            results = []
            for interval in INTERVALS_CYCLES:
                before = simulator.latest_status()
                edges = SWEEP_MS * 1000 * CYCLES_PER_US // interval
                simulator.ask(f"sweep {edges} {interval}")
                after = simulator.latest_status()
                counted = (after.counts - before.counts) % 65536
                errors = (after.quadrature_errors - before.quadrature_errors) % 256
                results.append({"interval_us": interval / CYCLES_PER_US, "edges": edges, "counted": counted,
                                "errors": errors, "ok": counted == edges % 65536 and errors == 0})
                print(f"edge every {interval / CYCLES_PER_US:6.2f} µs: {counted:5d}/{edges:5d} counted, {errors:3d} errors")
        finally:
            simulator.close()
    passing = [r["interval_us"] for r in results if r["ok"]]
    shortest = min(passing) if passing and all(r["ok"] for r in results if r["interval_us"] >= min(passing)) else None
    data_rate = data_max_edge_rate_hz()
    summary = {
        "benchmark": "firmware_encoder_decode",
        "shortest_clean_edge_interval_us": shortest,
        "max_clean_edge_rate_hz": round(1e6 / shortest) if shortest else None,
        "data_max_edge_rate_hz": round(data_rate) if data_rate else None,
        "margin_over_data": round(1e6 / shortest / data_rate, 1) if shortest and data_rate else None,
        "intervals": results,
    }
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
