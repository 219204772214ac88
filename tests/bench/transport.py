"""The wire under load: latencies both ways, ingest rate, and every sequence number accounted for.

    python tests/bench/transport.py [--seconds S] [--sims N] [--wheels W] [--partition auto|off|CPUS]

A learner, N free-running sim actors (default 8, W wheels each: they make the load), the
hardware actor on a virtual cart (``cart-0``: its latencies are the ones that matter) and one
sim actor paced at 50 Hz (``sim-rt-0``, reported beside), all separate processes over Zenoh on
loopback, for S seconds (default 90, the first 20 a warm-up; latencies are the learner's over
its last 30 s). The CPUs are partitioned as ``dcmotor up`` does it (``actor.partition``): the
cart and its control loop on the last CPU, everything else on the others. Then the actors stop,
and the learner must hold every sequence number each of them sent, once. Figures:

- transition latency: a row's step -> in the learner's dataset (appended; the fit reads it), ms;
- durable latency: a row's step -> the dataset made durable (fdatasync), when it is acknowledged, ms;
- snapshot latency: a snapshot published -> the first step acting on it, at an actor, ms (the
  cart's steps are 20 ms apart, so up to 20 ms of it is waiting for the next step);
- ingest: transitions stored per second over the measured part, all actors together;
- the fit: the wall-clock seconds per learner iteration over the measured part (the learning issue's
  bound: 1 s), and the last iteration's NFQ part (``iteration_s``). The load sims run at the
  niceness ``dcmotor up`` gives that many (``actor.commands.sim.sims_niceness``);
- ring_overruns: rows a loop overwrote in its ring before its courier numbered them (so counted
  nowhere in ``lost``), every actor together: target 0.

The last line is one JSON object.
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

from actor.commands.sim import sims_niceness  # noqa: E402
from actor.partition import Partition, format_list  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint, lost_and_duplicates, remove_run_folder, stored_sequences  # noqa: E402

WARM_UP_S = 20.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=90.0)
    parser.add_argument("--sims", type=int, default=8)
    parser.add_argument("--wheels", type=int, default=16)
    parser.add_argument("--out", default="/tmp/dcmotor-transport")
    parser.add_argument("--keep", action="store_true", help="keep the run folder (datasets, journals, logs) once its figures are read")
    parser.add_argument("--learner-set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings for the learner")
    parser.add_argument("--partition", default="auto", help="auto (default), off, or the control loop's CPUs")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    partition = Partition(args.partition, who="transport").__enter__()
    processes = Processes(out / "logs", partition)
    endpoint, run = free_endpoint(), f"transport-{os.getpid()}"
    actors = [f"sim-load-{i}" for i in range(args.sims)]
    watcher = Watcher(run, endpoint)
    try:
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"),
                        *(["--set", *args.learner_set] if args.learner_set else []), side="rest")
        watcher.wait(lambda w: "learner" in w.status, 60, "the learner up")
        processes.start("cart", "virtual-cart", "--seed", "1", "--realtime", side="control")
        port = processes.port_of("cart")
        processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint, "--state-dir", str(out / "cart-0"),
                        "--partition", format_list(partition.control) if partition.split.split else "off")
        for index, actor in enumerate(actors):
            processes.start(actor, "sim-actor", "--run", run, "--connect", endpoint, "--id", actor, "--sim", "physics",
                            "--wheels", str(args.wheels), "--pace", "free", "--state-dir", str(out / actor),
                            "--seed", str(index), "--nice", str(sims_niceness(args.sims)), side="rest")
        processes.start("sim-rt-0", "sim-actor", "--run", run, "--connect", endpoint, "--id", "sim-rt-0", "--sim", "physics",
                        "--pace", "realtime", "--nice", "0", "--state-dir", str(out / "sim-rt-0"), side="rest")
        partition.place_self("rest", "this benchmark")
        time.sleep(WARM_UP_S)
        watcher.poll()
        stored_before, began = watcher.get("learner", "stored_rows"), time.monotonic()
        iterations_before = watcher.get("learner", "iteration")
        while time.monotonic() - began < args.seconds - WARM_UP_S:
            time.sleep(5)
            watcher.poll()
            print(f"stored {watcher.get('learner', 'stored_rows'):,.0f}  iteration {watcher.get('learner', 'iteration'):.0f}"
                  f"  load {os.getloadavg()[0]:.1f}", file=sys.stderr, flush=True)
        watcher.poll()
        measured_s = time.monotonic() - began
        rate = (watcher.get("learner", "stored_rows") - stored_before) / measured_s
        iterations = watcher.get("learner", "iteration") - iterations_before
        learner = dict(watcher.status.get("learner", {}))
        rt = dict(watcher.status.get("sim-rt-0", {}))
        cart = dict(watcher.status.get("cart-0", {}))
        load = {a: dict(watcher.status.get(a, {})) for a in actors}
        everyone = actors + ["sim-rt-0", "cart-0"]
        for actor in everyone:
            processes.stop("actor" if actor == "cart-0" else actor)
        drained = watcher.wait_all_stored(everyone, 120)
        sent = {a: int(watcher.get(a, "next_seq")) for a in everyone}
        overruns = {a: int(watcher.get(a, "ring_overruns")) for a in everyone}
        processes.stop("learner")
    finally:
        watcher.close()
        processes.stop_all()
        partition_line = partition.line()
        partition.restore()
    stored = stored_sequences(out / "learner" / "dataset.log")
    lost, duplicates = lost_and_duplicates(sent, stored)
    report = {
        "transition_latency_p99_ms": _round(learner.get("transition_latency_p99_ms/cart-0")),
        "snapshot_latency_p99_ms": _round(cart.get("snapshot_latency_p99_ms")),
        "snapshot_latency_max_ms": _round(cart.get("snapshot_latency_max_ms")),
        "durable_latency_p99_ms": _round(learner.get("durable_latency_p99_ms/cart-0")),
        "transition_latency_p99_ms_paced_sim": _round(learner.get("transition_latency_p99_ms/sim-rt-0")),
        "snapshot_latency_p99_ms_paced_sim": _round(rt.get("snapshot_latency_p99_ms")),
        "transition_latency_p99_ms_all_actors": _round(learner.get("transition_latency_p99_ms")),
        "transition_latency_max_ms_all_actors": _round(learner.get("transition_latency_max_ms")),
        "snapshot_latency_p99_ms_load_actors": _round(max((load[a].get("snapshot_latency_p99_ms", 0) for a in actors),
                                                          default=None)),
        "commit_p99_ms": _round(learner.get("commit_p99_ms")), "commit_max_ms": _round(learner.get("commit_max_ms")),
        "ingest_per_s": round(rate), "sent": sum(sent.values()), "received": int(sum(len(np.unique(v)) for v in stored.values())),
        "lost": lost, "ring_overruns": sum(overruns.values()), "ring_overruns_by_actor": overruns,
        "duplicates_stored": duplicates, "drained": drained,
        "duplicates_dropped_by_learner": int(learner.get("duplicates", 0)), "learner_iterations": int(learner.get("iteration", 0)),
        "learner_seconds_per_iteration": round(measured_s / iterations, 3) if iterations > 0 else None,
        "learner_nfq_iteration_s": _round(learner.get("iteration_s")), "sims_niceness": sims_niceness(args.sims),
        "sims": args.sims, "wheels": args.wheels, "seconds": args.seconds, "partition": partition_line,
    }
    remove_run_folder(out, args.keep)
    print(json.dumps(report))
    return 0


def _round(value) -> float | None:
    return None if value is None else round(float(value), 2)


if __name__ == "__main__":
    sys.exit(main())
