"""CI shows its skips, and a test CI must run cannot be skipped there (``.ci/run`` sets DCMOTOR_CI=1)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEST = "tests/deploy/test_two_machines.py::test_actor_and_learner_reach_each_other_only_through_the_router"


def pytest_without_ip(ci: bool) -> subprocess.CompletedProcess:
    """The two-namespace test where iproute2's ``ip`` cannot be found (PATH names nothing)."""
    env = {k: v for k, v in os.environ.items() if k != "DCMOTOR_CI"} | {"PATH": "/nonexistent"}
    if ci:
        env["DCMOTOR_CI"] = "1"
    return subprocess.run([sys.executable, "-m", "pytest", TEST, "-p", "no:cacheprovider"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=120)


def test_a_skip_says_why_and_under_ci_the_namespace_test_fails_instead_of_skipping():
    quiet = pytest_without_ip(ci=False)
    assert quiet.returncode == 0 and "SKIPPED" in quiet.stdout and "network namespaces need root" in quiet.stdout, \
        quiet.stdout[-2000:]
    ci = pytest_without_ip(ci=True)
    assert ci.returncode == 1 and "CI must run this test" in ci.stdout, ci.stdout[-2000:]
    assert "DCMOTOR_CI=1" in (ROOT / ".ci" / "run").read_text()
