"""``deploy/realtime/partition.sh``, the deployment's partition (what the dcmotor-partition unit
runs): the workqueue on the control CPU and back, and bad input refused with exit 2. Root only
for ``apply``; whatever happens, the workqueue's mask is put back."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[2] / "deploy" / "realtime" / "partition.sh"
WORKQUEUE = Path("/sys/devices/virtual/workqueue/cpumask")
CPUS = sorted(os.sched_getaffinity(0))


def script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", str(SCRIPT), *args], capture_output=True, text=True, timeout=30)


def test_bad_cpu_lists_are_refused_with_one_line_and_exit_2():
    for args in (("apply", "x"), ("apply", "9999"), ("frobnicate",)):
        result = script(*args)
        assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1, (args, result.stderr)


@pytest.mark.skipif(os.geteuid() != 0 or not os.access(WORKQUEUE, os.W_OK) or len(CPUS) < 2,
                    reason="needs root, the workqueue's cpumask and two CPUs")
def test_apply_puts_the_workqueue_on_the_control_cpu_and_restore_puts_it_back():
    before = WORKQUEUE.read_text()
    try:
        assert script("apply", str(CPUS[-1])).returncode == 0
        assert int(WORKQUEUE.read_text().replace(",", ""), 16) == 1 << CPUS[-1]
        assert script("restore").returncode == 0
        assert WORKQUEUE.read_text() == before
    finally:
        if WORKQUEUE.read_text() != before:
            WORKQUEUE.write_text(before)
        Path("/run/dcmotor-rl/workqueue-cpumask").unlink(missing_ok=True)
