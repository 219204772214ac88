"""Bad input to the system's commands: one line naming what is wrong, exit status 2, no traceback;
and ``dcmotor up``, the main job, end to end."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def dcmotor(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


@pytest.fixture
def bad_config(tmp_path) -> Path:
    path = tmp_path / "broken.json5"
    path.write_text("{ mode: 'peer', listen: { endpoints: [ }")
    return path


@pytest.mark.parametrize("args, words", [
    (("learner", "--zenoh-config", "/nonexistent/z.json5"), "--zenoh-config /nonexistent/z.json5: no such file"),
    (("learner", "--zenoh-config", "{bad}"), "not a valid Zenoh configuration"),
    (("learner", "--run", "my/run"), "run name 'my/run'"),
    (("learner", "--set", "gamma=2"), "gamma must lie in (0, 1]"),
    (("learner", "--data", "/nonexistent.npz"), "/nonexistent.npz: no such golf-cart session"),
    (("learner", "--threads", "0"), "--threads: must be >= 1"),
    (("actor", "--port", "/dev/nonexistent-cart"), "--port /dev/nonexistent-cart: no such serial device"),
    (("actor", "--port", "/dev/null", "--id", "sim-1"), "a hardware actor's id starts with 'cart-'"),
    (("actor", "--port", "/dev/null", "--run", "a b"), "run name 'a b'"),
    (("sim-actor", "--id", "robot"), "actor id 'robot'"),
    (("sim-actor", "--wheels", "0"), "must be >= 1"),
    (("sim-actor", "--params", "/nonexistent.json"), "--params"),
    (("sim-actor", "--sim", "knn", "--data", "/nonexistent"), "--sim knn"),
    (("router", "--listen", "nonsense"), "router"),
    (("learner", "--zenoh-config", "deploy/zenoh/insecure/client.json5", "--connect", "tcp/127.0.0.1:9", "--state-dir", "{tmp}"),
     "Unable to connect to any of [Single(tcp/127.0.0.1:9)]"),
    (("learner", "--signing-key", "/nonexistent.key"), "/nonexistent.key: no such snapshot-signing key file"),
    (("learner", "--signing-key", "{bad}", "--state-dir", "{tmp}"), "not a PEM private key"),
    (("sim-actor", "--verify-key", "{bad}", "--state-dir", "{tmp}"), "not a PEM public key"),
    (("router", "--zenoh-config", "{bad}"), "not a valid Zenoh configuration"),
    (("keys", "--run", "r", "--actors", "robot", "--out", "{tmp}"), "actor id 'robot'"),
    (("keys", "--run", "r", "--actors", "cart-0", "--out", "/proc/nope"), "--out /proc/nope"),
    (("up", "--minutes", "0"), "--minutes must be > 0"),
    (("up", "--port", "/dev/nonexistent-cart"), "--port /dev/nonexistent-cart: no such serial device"),
    (("up", "--partition", "1-x"), "--partition: '1-x' is not a CPU list"),
    (("actor", "--port", "/dev/null", "--partition", "two"), "'two' is not a CPU list"),
])
def test_bad_input_is_named_in_one_line(args, words, bad_config, tmp_path):
    args = tuple(str(bad_config) if a == "{bad}" else str(tmp_path) if a == "{tmp}" else a for a in args)
    result = dcmotor(*args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert words in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_a_port_that_does_not_speak_the_protocol_is_named(tmp_path):
    result = dcmotor("actor", "--port", "/dev/null", "--run", "x", "--state-dir", str(tmp_path), timeout=60)
    assert result.returncode == 2 and "--port /dev/null:" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_dcmotor_up_runs_the_whole_system_and_says_what_it_learned(tmp_path):
    from rerun.chunk import RrdReader

    result = dcmotor("up", "--minutes", "0.6", "--sims", "1", "--out", str(tmp_path), timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    out = result.stdout
    # one line says where each process ran and what could not be set (on a machine that refuses
    # the split it says why, and the run goes on); the workqueue is as it was afterwards
    line = next(line for line in out.splitlines() if line.startswith("dcmotor up: ") and
                ("the control loop" in line or "CPUs not partitioned" in line))
    if "CPUs not partitioned" not in line:
        assert "the control loop, virtual cart on CPU" in line and "learner (and its fit), sim actors" in line, line
    if os.geteuid() != 0:
        assert "could not: " in line and "SCHED_FIFO" in line, line
    if "set: the unbound workqueue" in line:  # what it set it put back (a run beside it may set it too)
        assert "workqueue/cpumask back to" in out, out
    for words in ("The virtual cart ran", "Greedy test:", "100 fixed starts", "the paper's hardware run",
                  "Simulator:", "dcmotor evaluate", "rerun --serve-web"):
        assert words in out, out
    run = next(p for p in tmp_path.iterdir() if p.name.startswith("up-"))
    assert (tmp_path / "latest").resolve() == run.resolve()
    assert (run / "policy.json").exists()
    entities = {str(c.entity_path) for c in RrdReader(run / "recording.rrd").stream()}
    assert {"/learner/loss", "/actor/cart-0/position", "/actor/cart-0/reply_ms", "/actor/sim-up-0/success"} <= entities
    assert any(e.startswith("/learner/q_function") for e in entities)
    from simulator.virtual_cart import read_records

    commands = [r for r in read_records(run / "virtual_cart.jsonl") if r["event"] == "command"]
    assert commands[-1]["byte"] in (0x00, 0x80)  # every child stopped, the motor at 0
