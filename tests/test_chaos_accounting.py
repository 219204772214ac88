"""The fault soak's accounting (``tests/bench/chaos.py``), checked on its own: what became of each
hostile message at every receiver, from a sender that is no receiver, and learning judged by the
actors' figures, not by the learner's version (a clock, which grows whatever happens)."""

from __future__ import annotations

import importlib.util
import sys
import time
from pathlib import Path

import pytest

from tests.bench.chaos_hostile import KINDS, HostileProbe
from tests.system import Processes, Watcher, free_endpoint, loopback_session

ROOT = Path(__file__).resolve().parents[1]


def chaos_module():
    spec = importlib.util.spec_from_file_location("chaos_bench", ROOT / "tests" / "bench" / "chaos.py")
    module = importlib.util.module_from_spec(spec)
    saved = sys.argv
    try:
        spec.loader.exec_module(module)
    finally:
        sys.argv = saved
    return module


def test_learning_after_a_fault_needs_every_actor_to_take_a_newer_snapshot_and_have_more_rows_stored():
    learning_after = chaos_module().learning_after
    faults = [("learner_kill", 10.0), ("router_kill", 20.0)]
    progress = [(9.0, {"cart-0": (100.0, 50.0), "sim-a": (100.0, 70.0)}),
                (15.0, {"cart-0": (101.0, 60.0), "sim-a": (101.0, 80.0)}),     # both grew after the first fault
                (25.0, {"cart-0": (101.0, 60.0), "sim-a": (102.0, 90.0)})]     # the cart did not after the second
    (first, ok1, _), (second, ok2, detail) = learning_after(faults, progress, ["cart-0", "sim-a"])
    assert (first, ok1, second, ok2) == ("learner_kill", True, "router_kill", False)
    assert detail["cart-0"] == {"snapshot": False, "stored": False} and detail["sim-a"] == {"snapshot": True, "stored": True}


@pytest.mark.slow
def test_each_hostile_message_is_accounted_for_at_every_receiver_and_none_by_its_sender(tmp_path):
    processes = Processes(tmp_path / "logs")
    endpoint, run = free_endpoint(), f"probe{time.time_ns() % 10**8}"
    watcher = Watcher(run, endpoint)
    intruder = None
    try:
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(tmp_path / "learner"))
        processes.start("sim-h-0", "sim-actor", "--run", run, "--connect", endpoint, "--id", "sim-h-0", "--sim", "physics",
                        "--wheels", "1", "--pace", "free", "--state-dir", str(tmp_path / "sim"))
        watcher.wait(lambda w: w.get("sim-h-0", "snapshots_taken") >= 1, 90, "the actor acting on a snapshot")
        intruder = loopback_session(connect=[endpoint])
        probe = HostileProbe(intruder, run, ["sim-h-0"], old_signed=b"\x92\x01\x02")
        deadline = time.monotonic() + 120
        while probe.rounds < 1 and time.monotonic() < deadline:
            probe.step(watcher)
            time.sleep(0.1)
        assert probe.rounds == 1, "one round of every kind judged"
        totals = probe.totals()
        odd = {(kind, r): t for kind, entry in probe.table.items() for r, t in entry["receivers"].items()
               if t["acted_on"] or t["unaccounted"] or t["not_running"]}
        assert totals["acted_on"] == 0 and totals["unaccounted"] == 0 and totals["not_running"] == 0, odd
        for kind in KINDS:
            at_learner = probe.table[kind]["receivers"].get("learner")
            if at_learner is not None:                    # the learner reads every message: each one refused
                assert at_learner["refused"] == at_learner["delivered"] > 0, (kind, at_learner)
            at_actor = probe.table[kind]["receivers"]["sim-h-0"]
            assert at_actor["refused"] + at_actor["overwritten_unread"] == at_actor["delivered"], (kind, at_actor)
        # the sender subscribes to nothing, and the watcher, which does, sent nothing: no refusal is anyone's own
        assert "watcher" not in {r for entry in probe.table.values() for r in entry["receivers"]}
    finally:
        if intruder is not None:
            intruder.close()
        watcher.close()
        processes.stop_all()


@pytest.mark.parametrize("keep", [False, True])
def test_a_benchmarks_run_folder_goes_once_read_unless_kept(tmp_path, keep, capsys):
    from tests.system import remove_run_folder

    out = tmp_path / "20261224-101500"
    (out / "learner").mkdir(parents=True)
    (out / "learner" / "dataset.log").write_bytes(b"x" * 1000)
    remove_run_folder(out, keep)
    assert out.exists() == keep
    assert ("removed" in capsys.readouterr().err) != keep
