"""Bad input to the system's commands: one line naming what is wrong, exit status 2, no traceback;
and ``dcmotor up``, the main job, end to end."""

from __future__ import annotations

import json
import os
import stat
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
    (("learner", "--set", "population=0"), "NFQSettings.population = 0: expected `int` >= 1"),
    (("learner", "--set", "fit_rows=0"), "NFQSettings.fit_rows = 0: expected `int` >= 256"),
    (("learner", "--set", "hidden=(16,40)"), "hidden widths must lie in 1..32"),
    (("learner", "--set", "population=3", "validate_every=0"), "population = 3 needs validate_every > 0"),
    (("learner", "--real-share", "0"), "--real-share: must be > 0"),
    (("learner", "--iteration-budget-s", "-1"), "--iteration-budget-s: must be >= 0"),
    (("learner", "--validate-every-iterations", "0"), "--validate-every-iterations: must be >= 1, got 0"),
    (("learner", "--model-params", "/nonexistent.json"), "/nonexistent.json"),
    (("actor", "--port", "/dev/nonexistent-cart"), "--port /dev/nonexistent-cart: no such serial device"),
    (("actor", "--port", "/dev/null", "--id", "sim-1"), "a hardware actor's id starts with 'cart-'"),
    (("actor", "--port", "/dev/null", "--run", "a b"), "run name 'a b'"),
    (("sim-actor", "--id", "robot"), "actor id 'robot'"),
    (("sim-actor", "--wheels", "0"), "must be >= 1"),
    (("sim-actor", "--nice", "25"), "--nice: must lie in 0..19, got 25"),
    (("sim-actor", "--params", "/nonexistent.json"), "--params"),
    (("sim-actor", "--sim", "knn", "--data", "/nonexistent"), "--sim knn"),
    (("router", "--listen", "nonsense"), "router"),
    (("learner", "--signing-key", "/nonexistent.key"), "/nonexistent.key: no such snapshot-signing key file"),
    (("learner", "--signing-key", "{bad}", "--state-dir", "{tmp}"), "not a PEM private key"),
    (("sim-actor", "--verify-key", "{bad}", "--state-dir", "{tmp}"), "not a PEM public key"),
    (("router", "--zenoh-config", "{bad}"), "not a valid Zenoh configuration"),
    (("keys", "--run", "r", "--actors", "robot", "--out", "{tmp}"), "actor id 'robot'"),
    (("keys", "--run", "r", "--actors", "cart-0", "--out", "/proc/nope"), "--out /proc/nope"),
    (("up", "--minutes", "0"), "--minutes must be > 0"),
    (("up", "--port", "/dev/nonexistent-cart"), "--port /dev/nonexistent-cart: no such serial device"),
    (("up", "--partition", "1-x"), "--partition: '1-x' is not a CPU list"),
    (("up", "--learner-set", "fit_rows=0"), "--learner-set: NFQSettings.fit_rows = 0: expected `int` >= 256"),
    (("up", "--learner-set", "return_bound=True"), "--learner-set: NFQSettings.return_bound needs whole episodes"),
    (("actor", "--port", "/dev/null", "--partition", "two"), "'two' is not a CPU list"),
])
def test_bad_input_is_named_in_one_line(args, words, bad_config, tmp_path):
    args = tuple(str(bad_config) if a == "{bad}" else str(tmp_path) if a == "{tmp}" else a for a in args)
    result = dcmotor(*args)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert words in result.stderr, result.stderr
    assert "Traceback" not in result.stderr


def test_up_refuses_a_learner_setting_that_cannot_work_before_it_starts_anything(tmp_path):
    """The learner would refuse it and exit; before, `dcmotor up` then ran its minutes without a learner."""
    runs = tmp_path / "runs"
    result = dcmotor("up", "--minutes", "1", "--learner-set", "weight_decay=2", "--out", str(runs))
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert "--learner-set: NFQSettings.weight_decay = 2: expected `float` <= 1.0" in result.stderr, result.stderr
    assert not runs.exists(), "a run folder was made: something started"


def test_an_endpoint_nobody_answers_is_tried_again_with_a_log_line_saying_why_until_stopped(tmp_path):
    """A client role (the learner through a router) whose router is not up: it does not exit at
    once (Zenoh's clients make one attempt) but tries again, 0.5 s then twice as long each time,
    saying why, and a SIGTERM stops it in order."""
    import signal
    import threading
    import time

    process = subprocess.Popen([sys.executable, "-m", "deploy.cli", "learner", "--zenoh-config",
                                "deploy/zenoh/insecure/client.json5", "--connect", "tcp/127.0.0.1:9", "--state-dir",
                                str(tmp_path)], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(iter(process.stdout.readline, "")), daemon=True)
    reader.start()

    def retries() -> list[str]:
        return [line for line in list(lines) if "learner session: cannot reach tcp/127.0.0.1:9 yet" in line]

    try:
        deadline = time.monotonic() + 60                 # start-up (torch, zenoh) takes seconds on a busy machine
        while len(retries()) < 3 and process.poll() is None and time.monotonic() < deadline:
            time.sleep(0.05)
        assert process.poll() is None, "it gave up: " + "".join(lines)
        process.send_signal(signal.SIGTERM)              # right after the third line: it is waiting 2 s
        process.wait(timeout=30)
    finally:
        if process.poll() is None:
            process.kill()
    reader.join(timeout=10)
    out = "".join(lines)
    retries = retries()
    assert len(retries) >= 3 and "Unable to connect to any of" in retries[0], out
    assert "trying again in 0.5 s" in retries[0] and "trying again in 1.0 s" in retries[1], out
    assert process.returncode == 2 and "stopped while waiting to reach" in out and "Traceback" not in out, out


def test_a_port_that_does_not_speak_the_protocol_is_named(tmp_path):
    result = dcmotor("actor", "--port", "/dev/null", "--run", "x", "--state-dir", str(tmp_path), timeout=60)
    assert result.returncode == 2 and "--port /dev/null:" in result.stderr and "Traceback" not in result.stderr


@pytest.mark.slow
def test_dcmotor_up_runs_the_whole_system_and_says_what_it_learned(short_up_run):
    from rerun.chunk import RrdReader

    result, tmp_path = short_up_run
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
    summary = json.loads((run / "summary.json").read_text())
    assert 0.0 <= summary["greedy_success"] <= 1.0 and summary["device_greedy_success"] is None
    assert summary["device_greedy_starts"] is None and summary["sims_model"] == "model" and summary["minutes"] == 0.6
    assert summary["cart_episodes"] >= 1 and summary["iterations"] >= 1
    assert f"{round(summary['greedy_success'] * 100)} of them" in out
    entities = {str(c.entity_path) for c in RrdReader(run / "recording.rrd").stream()}
    assert {"/learner/loss", "/actor/cart-0/position", "/actor/cart-0/reply_ms", "/actor/sim-up-0/success"} <= entities
    assert any(e.startswith("/learner/q_function") for e in entities)
    from simulator.virtual_cart import read_records

    commands = [r for r in read_records(run / "virtual_cart.jsonl") if r["event"] == "command"]
    assert commands[-1]["byte"] in (0x00, 0x80)  # every child stopped, the motor at 0
    # secure by default: the learner signed with the run's key, and the cart acted on what verified
    assert stat.S_IMODE((run / "keys" / "snapshot-signing.key").stat().st_mode) == 0o600
    assert json.loads((run / "cart-0" / "snapshot_version.json").read_text())["version"] > 0


def test_dcmotor_up_signs_its_snapshots_and_its_actors_verify_them(tmp_path):
    from deploy.up import build_parser, make_run_keys, plan_children
    from protocol.signing import SnapshotSigner, SnapshotVerifier
    from tests.protocol.test_wire import snapshot

    args = build_parser().parse_args(["--sims", "2"])
    signing, verify = make_run_keys(tmp_path)
    from actor.partition import Partition

    planned = plan_children(args, "up-x", tmp_path, "tcp/127.0.0.1:1", "physics", Partition("off", who="test"))
    children = {c.name: c.command for c in planned}
    assert children["learner"][children["learner"].index("--signing-key") + 1] == str(signing)
    for name in ("actor", "sims:0", "sims:1"):
        assert children[name][children[name].index("--verify-key") + 1] == str(verify), name
    assert stat.S_IMODE(signing.stat().st_mode) == 0o600
    SnapshotVerifier(verify, "up-x").check(SnapshotSigner(signing, "up-x").sign(snapshot()))   # one key pair


def test_the_progress_bar_says_iterations_and_snapshot_counts_not_version_stamps():
    from deploy.supervise import Watch, _figures

    watch = Watch(learner={"iteration": 12, "loss": 0.01, "version": 1797472516229},
                  actors={"cart-0": {"episodes": 3, "successes": 1, "snapshots_taken": 7, "snapshot_age_s": 0.42}})
    text = _figures(watch)
    assert "learner iteration 12" in text and "cart took 7 snapshots, newest 0.4 s old" in text, text
    assert "1797472516229" not in text and " v1" not in text


@pytest.mark.slow
def test_evaluate_runs_a_policy_on_the_device_from_the_fixed_starts(tmp_path):
    """``dcmotor evaluate POLICY --port``: the wheel driven to each start, the policy greedy, the same figures."""
    from protocol.policy_file import save_policy
    from tests.learner.test_cli import some_policy
    from tests.system import Processes

    policy = tmp_path / "policy.json"
    save_policy(policy, some_policy(), (1.0, 1.0, 1.0))
    processes = Processes(tmp_path / "logs")
    try:
        processes.start("cart", "virtual-cart", "--seed", "3")
        result = dcmotor("evaluate", str(policy), "--port", processes.port_of("cart"), "--starts", "2", "--priority", "0",
                         timeout=120)
    finally:
        processes.stop_all()
    assert result.returncode == 0, result.stderr[-2000:]
    figures = json.loads(result.stdout.strip().splitlines()[-1])
    assert figures["starts"] == 2 and figures["lost"] is None and 0.0 <= figures["success_rate"] <= 1.0
    assert figures["start_error"] < 0.05  # the wheel was driven to each start first
    refused = dcmotor("evaluate", str(policy), "--port", "/nonexistent/tty", timeout=60)
    assert refused.returncode == 2 and "--port /nonexistent/tty: no such serial device" in refused.stderr
