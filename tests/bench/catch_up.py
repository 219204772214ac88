"""A learner back after an absence: how long until it holds what the sim actors made meanwhile.

    nice -n 10 python tests/bench/catch_up.py [--away-minutes 10] [--sims 4] [--wheels 4] [--rows 200000]

Two measurements, as separate processes on loopback, each with fresh state:

1. ``--sims`` sim actors (their default pace, physics plant) run ``--away-minutes`` with no learner
   anywhere; they keep every row in their journals (each at most 200k unacknowledged: flow
   control then holds its loop). Then a learner starts. Caught up: it holds every row each sim
   had journalled when it came, acknowledged (stored durably: each sim's heartbeat, next_seq less
   unacked_rows), measured from the learner's start (its start-up included);
   ``current_s``: until no sim has anything unacknowledged. Target: within 60 s.
2. One sim actor, free-running with no learner, until its journal holds ``--rows`` rows; then a
   learner starts and the same is measured for those rows. Target: within 15 s.

Every actor sends its journal again when a learner appears, at most 64k rows in flight at a time
(``resend_window_rows``). The machine is shared: times are this machine's, under whatever else
runs (the load average is reported). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from tests.system import Processes, Watcher, free_endpoint, journalled_rows  # noqa: E402

TARGETS = {"catch_up_s": 60.0, "single_sim_catch_up_s": 15.0}


def start_sims(processes: Processes, run: str, endpoint: str, out: Path, sims: list[str], *flags: str) -> None:
    for index, actor in enumerate(sims):
        processes.start(actor, "sim-actor", "--run", run, "--connect", endpoint, "--id", actor, "--sim", "physics",
                        "--state-dir", str(out / actor), "--seed", str(index), *flags)


def acknowledged(watcher: Watcher, actor: str) -> float:
    """Rows of ``actor`` the learner has acknowledged (stored durably), as the actor's heartbeat says:
    the intake stores and acknowledges even while the learner's fit process is still starting."""
    return watcher.get(actor, "next_seq") - watcher.get(actor, "unacked_rows", float("inf"))


def learner_back(processes: Processes, watcher: Watcher, run: str, endpoint: str, out: Path,
                 waiting: dict[str, int], timeout_s: float) -> dict:
    """Start a learner and time it until it has acknowledged ``waiting`` rows of each actor, then
    everything they have sent by then."""
    began = time.monotonic()
    processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"))
    caught = current = heartbeat = None
    while time.monotonic() - began < timeout_s and current is None:
        watcher.poll()
        now = time.monotonic()
        if heartbeat is None and "learner" in watcher.heard:
            heartbeat = now
        if caught is None and all(acknowledged(watcher, a) >= rows for a, rows in waiting.items()):
            caught = now
        if caught is not None and all(watcher.get(a, "unacked_rows", 1) == 0 for a in waiting):
            current = now
        time.sleep(0.1)
    if caught is None:
        raise AssertionError(f"not caught up within {timeout_s} s: {[acknowledged(watcher, a) for a in waiting]} of {waiting}")

    def since(t: float | None) -> float | None:
        return None if t is None else round(t - began, 1)

    return {"from_learner_start_s": since(caught), "current_s": since(current),
            "learner_first_heartbeat_s": since(heartbeat),
            "acknowledged_rows": int(sum(acknowledged(watcher, a) for a in waiting))}


def away(args, out: Path) -> dict:
    """Measurement 1: the sims alone for the absence, then the learner back."""
    processes, endpoint, run = Processes(out / "logs"), free_endpoint(), f"catchup-{os.getpid()}-a"
    sims = [f"sim-away-{i}" for i in range(args.sims)]
    watcher = Watcher(run, endpoint)
    try:
        start_sims(processes, run, endpoint, out, sims, "--wheels", str(args.wheels))
        began = time.monotonic()
        while time.monotonic() - began < args.away_minutes * 60:
            time.sleep(10)
            rows = {a: journalled_rows(out / a / "journal") for a in sims}
            print(f"away {time.monotonic() - began:5.0f} s  journalled {sum(rows.values()):,}  load {os.getloadavg()[0]:.1f}",
                  file=sys.stderr, flush=True)
        waiting = {a: journalled_rows(out / a / "journal") for a in sims}
        figures = learner_back(processes, watcher, run, endpoint, out, waiting, args.timeout)
        return {"rows_waiting": sum(waiting.values()), "rows_waiting_by_sim": waiting, **figures}
    finally:
        watcher.close()
        processes.stop_all()


def single(args, out: Path) -> dict:
    """Measurement 2: one sim's journal of ``--rows`` rows, then the learner back."""
    processes, endpoint, run = Processes(out / "logs"), free_endpoint(), f"catchup-{os.getpid()}-s"
    watcher = Watcher(run, endpoint)
    try:
        start_sims(processes, run, endpoint, out, ["sim-one-0"], "--pace", "free", "--wheels", "8")
        deadline = time.monotonic() + 600
        while journalled_rows(out / "sim-one-0" / "journal") < args.rows and time.monotonic() < deadline:
            time.sleep(2)
        waiting = {"sim-one-0": journalled_rows(out / "sim-one-0" / "journal")}
        if waiting["sim-one-0"] < args.rows:
            return {"rows_waiting": waiting["sim-one-0"], "error": f"the journal did not reach {args.rows} rows"}
        figures = learner_back(processes, watcher, run, endpoint, out, {"sim-one-0": args.rows}, args.timeout)
        return {"rows_waiting": waiting["sim-one-0"], **figures}
    finally:
        watcher.close()
        processes.stop_all()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--away-minutes", type=float, default=10.0)
    parser.add_argument("--sims", type=int, default=4)
    parser.add_argument("--wheels", type=int, default=4)
    parser.add_argument("--rows", type=int, default=200_000)
    parser.add_argument("--timeout", type=float, default=600.0, help="give up waiting for a catch-up after this long")
    parser.add_argument("--only", choices=("away", "single"))
    parser.add_argument("--out", default="/tmp/dcmotor-catch-up")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    report: dict = {"away_minutes": args.away_minutes, "sims": args.sims, "wheels": args.wheels, "rows": args.rows}
    for name, measure in (("away", away), ("single", single)):
        if args.only in (None, name):
            try:
                report[name] = measure(args, out / name)
            except AssertionError as error:       # a catch-up that did not come within --timeout
                report[name] = {"error": str(error)[:300]}
    load = os.getloadavg()[0]
    a, s = report.get("away", {}), report.get("single", {})
    report.update(catch_up_s=a.get("from_learner_start_s"), single_sim_catch_up_s=s.get("from_learner_start_s"),
                  targets=TARGETS, load_average=round(load, 1))
    report["met"] = {k: (report[k] is not None and report[k] <= v) for k, v in TARGETS.items()}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
