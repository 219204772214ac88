"""The hardware actor's deadline under load, as the device sees it.

    python tests/bench/actor_timing.py [--minutes M] [--sims N] [--transport pty|socket] [--partition auto|off|CPUS]

A virtual cart (real-time priority: it stands in for a microcontroller, which is never
descheduled) on a pty (or a UNIX socket: ``--transport socket``), the hardware actor on it, a
learner refitting flat out and N free-running sim actors (default 4), all separate processes on
this machine, for M minutes (default 10). The CPUs are partitioned as ``dcmotor up`` does it
(``actor.partition``, by default): the virtual cart and the control loop on the last CPU, the
learner, its fit and the sims on the others, and as root the threads of the kernel's unbound
workqueue above normal work; put back at the end. Figures come from the virtual cart's own
record of every status it sent and every command it received: reply times (status sent ->
command received), replies that came after the firmware's 50 ms window (``late_replies``:
firmware timeouts), and the cart's own status period (its lateness, reported beside so that it
is not charged to the actor). The last line is one JSON object (``partition``: what was set and
what could not be).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402

from actor.partition import Partition, format_list  # noqa: E402
from simulator.virtual_cart import read_records  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint, remove_run_folder  # noqa: E402


def device_figures(records: list[dict]) -> dict:
    """Replies from the handshake (the first acknowledge) to the actor's last answer before it
    disconnected (the device then times out waiting, as it should), from the device's side."""
    start = next(i for i, r in enumerate(records) if r["event"] == "command" and r["byte"] == 0x80)
    end = max(i for i, r in enumerate(records) if r["event"] == "command" and not r["discarded"])
    after = records[start + 1:end + 1]
    commands = [r for r in after if r["event"] == "command"]
    answered = np.array([r["reply_ms"] for r in commands if not r["discarded"]])
    late = sum(1 for r in after if r["event"] == "timeout")
    sent = np.array([r["t_ns"] for r in after if r["event"] == "status"], dtype=np.int64)
    periods = np.diff(sent) / 1e6
    regular = periods[periods < 45]  # periods that include a timeout's wait are not the clock's doing
    return {
        # replies are commands taken in time; bytes taken after a timeout answer nothing: apart
        "replies": int(len(answered)), "discarded_commands": int(len(commands) - len(answered)), "late_replies": int(late),
        "reply_p50_ms": round(float(np.percentile(answered, 50)), 3), "reply_p99_ms": round(float(np.percentile(answered, 99)), 3),
        "reply_max_ms": round(float(answered.max()), 3),
        "replies_over_2ms": int((answered > 2).sum()), "replies_over_10ms": int((answered > 10).sum()),
        "status_period_p50_ms": round(float(np.percentile(regular, 50)), 3),
        "status_period_p99_ms": round(float(np.percentile(regular, 99)), 3),
        "status_period_max_ms": round(float(regular.max()), 3),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sims", type=int, default=4)
    parser.add_argument("--no-realtime-cart", action="store_true", help="the virtual cart at normal priority")
    parser.add_argument("--transport", choices=("pty", "socket"), default="pty",
                        help="the virtual cart on a pty (the real driver's path, default) or a UNIX socket")
    parser.add_argument("--partition", default="auto", help="auto (default), off, or the control loop's CPUs")
    parser.add_argument("--out", default="/tmp/dcmotor-actor-timing")
    parser.add_argument("--keep", action="store_true", help="keep the run folder (datasets, journals, logs) once its figures are read")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    partition = Partition(args.partition, who="actor_timing").__enter__()
    processes = Processes(out / "logs", partition)
    endpoint, run = free_endpoint(), f"timing-{os.getpid()}"
    watcher = None
    try:
        cart = ["virtual-cart", "--seed", "1", "--record", str(out / "cart.jsonl"),
                *(["--socket", str(out / "cart.sock")] if args.transport == "socket" else [])]
        processes.start("cart", *cart, *([] if args.no_realtime_cart else ["--realtime"]), side="control")
        port = processes.port_of("cart")
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"),
                        side="rest")
        for index in range(args.sims):
            processes.start(f"sim-{index}", "sim-actor", "--run", run, "--connect", endpoint, "--id", f"sim-t-{index}",
                            "--sim", "physics", "--pace", "free", "--state-dir", str(out / f"sim-{index}"),
                            "--seed", str(index), side="rest")
        watcher = Watcher(run, endpoint)
        placement = format_list(partition.control) if partition.split.split else "off"
        processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint,
                        "--state-dir", str(out / "cart-0"), "--partition", placement)
        partition.place_self("rest", "this benchmark")  # after the actor, which splits itself from all the CPUs
        began = time.monotonic()
        load = []
        while time.monotonic() - began < args.minutes * 60:
            time.sleep(5)
            watcher.poll()
            load.append(os.getloadavg()[0])
            print(f"{time.monotonic() - began:6.0f} s  learner iteration {watcher.get('learner', 'iteration'):.0f}  "
                  f"cart rows {watcher.get('cart-0', 'rows'):.0f}  load {load[-1]:.1f}", file=sys.stderr, flush=True)
        watcher.poll()
        figures = {"learner_iterations": int(watcher.get("learner", "iteration")),
                   "sim_transitions": int(sum(watcher.get(f"sim-t-{i}", "next_seq") for i in range(args.sims))),
                   "cart_transitions": int(watcher.get("cart-0", "rows")),
                   "cart_episodes": int(watcher.get("cart-0", "episodes")),
                   "actor_late_steps": int(watcher.get("cart-0", "late_steps")),
                   "actor_view_reply_p99_ms": round(watcher.get("cart-0", "reply_p99_ms", float("nan")), 3),
                   "actor_view_reply_max_ms": round(watcher.get("cart-0", "reply_max_ms", float("nan")), 3),
                   "load_average_mean": round(float(np.mean(load)), 2) if load else None}
        processes.stop("actor")
    finally:
        if watcher is not None:
            watcher.close()
        processes.stop_all()
        line = partition.line()
        partition.restore()
    actor_line = next((entry.split(" INFO ", 1)[1] for entry in processes.log("actor").splitlines()
                       if " INFO dcmotor actor: " in entry), None)
    report = {"transport": args.transport, "root": os.geteuid() == 0,
              "kworkers_raised": any("kworker/u*" in done for done in partition.done),
              **device_figures(read_records(out / "cart.jsonl")), **figures, "minutes": args.minutes, "sims": args.sims,
              "realtime_cart": not args.no_realtime_cart, "actor_log_warnings": processes.log("actor").count("WARNING"),
              "partition": line, "actor_partition": actor_line, "put_back": partition.restored}
    remove_run_folder(out, args.keep)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
