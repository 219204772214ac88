"""The learner's intake alone: how many transitions per second it stores when nothing else limits it.

    python tests/bench/intake.py [--seconds S] [--flooders N] [--rows R]

A real learner (its fit process too) and N flooder processes (default 4), each publishing
ready-made R-row batches (default 1024, a free-running simulator's size) for an actor of its own
over Zenoh on loopback, as fast as the learner acknowledges them (at most 200k rows
unacknowledged, as a simulator's courier; congestion control BLOCK, so that nothing is dropped). Sim actors make rows far slower than this (they step a simulator, in Python): this
is the intake's ceiling, ``transport.py`` what a flood of simulators reaches. At the end every
sequence number each flooder sent must be in the dataset once. The last line is one JSON object:
``ingest_per_s`` (rows stored per second, measured by the learner's heartbeat), ``sent``,
``lost``, ``duplicates``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))


from actor.courier.settings import SIMULATOR_FLOW  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint, lost_and_duplicates, stored_sequences  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
FLOODER = """
import sys, time
sys.path.insert(0, {root!r})
import zenoh
from protocol import wire
from protocol.keys import RunKeys
from tests.protocol.test_wire import transitions
from tests.system import loopback_session
actor, rows, seconds = {actor!r}, {rows}, {seconds}
template = transitions(n=rows, actor=actor)
session = loopback_session(connect=[{endpoint!r}])
keys = RunKeys({run!r})
publisher = session.declare_publisher(keys.transitions(actor), congestion_control=zenoh.CongestionControl.BLOCK,
                                      priority=zenoh.Priority.DATA_LOW)
acks = session.declare_subscriber(keys.ack(actor), zenoh.handlers.RingChannel(1))
time.sleep(1.0)
began, sent, acked = time.monotonic(), 0, 0
while time.monotonic() - began < seconds:
    sample = acks.try_recv()
    if sample is not None:
        acked = max(acked, wire.decode(sample.payload.to_bytes(), expect="ack").upto)
    if sent - acked >= {window}:  # flow control, as a simulator's courier does it
        time.sleep(0.001)
        continue
    arrays = dict(template.arrays, t_monotonic=template["t_monotonic"] * 0 + time.monotonic())
    publisher.put(wire.encode(wire.Transitions(actor, template.source, template.simulator, sent, arrays)))
    sent += rows
print(sent, flush=True)
session.close()
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=30.0)
    parser.add_argument("--flooders", type=int, default=4)
    parser.add_argument("--rows", type=int, default=1024)
    parser.add_argument("--out", default="/tmp/dcmotor-intake")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    processes = Processes(out / "logs")
    endpoint, run = free_endpoint(), f"intake-{os.getpid()}"
    actors = [f"sim-flood-{i}" for i in range(args.flooders)]
    watcher = Watcher(run, endpoint)
    flooders = []
    try:
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"))
        watcher.wait(lambda w: "learner" in w.status, 60, "the learner up")
        for actor in actors:
            code = FLOODER.format(root=str(ROOT), actor=actor, rows=args.rows, seconds=args.seconds, endpoint=endpoint, run=run,
                                  window=SIMULATOR_FLOW["max_unacked_rows"])
            flooders.append(subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True, cwd=ROOT))
        time.sleep(1.0 + min(5.0, args.seconds / 4))  # connected and flowing
        watcher.poll()
        stored_before, began = watcher.get("learner", "stored_rows"), time.monotonic()
        while time.monotonic() - began < args.seconds * 0.6:
            time.sleep(2)
            watcher.poll()
            print(f"stored {watcher.get('learner', 'stored_rows'):,.0f}  load {os.getloadavg()[0]:.1f}", file=sys.stderr)
        rate = (watcher.get("learner", "stored_rows") - stored_before) / (time.monotonic() - began)
        sent = {actor: int(flooder.communicate(timeout=args.seconds + 60)[0].strip() or 0)
                for actor, flooder in zip(actors, flooders)}
        drained = True
        try:
            watcher.wait(lambda w: all(w.get("learner", f"upto/{a}") >= n for a, n in sent.items()), 120, "all stored")
        except AssertionError:
            drained = False
        learner = dict(watcher.status.get("learner", {}))
        processes.stop("learner")
    finally:
        watcher.close()
        for flooder in flooders:
            if flooder.poll() is None:
                flooder.kill()
                flooder.wait()
        processes.stop_all()
    stored = stored_sequences(out / "learner" / "dataset.log")
    lost, duplicates = lost_and_duplicates(sent, stored)
    print(json.dumps({"ingest_per_s": round(rate), "sent": sum(sent.values()), "lost": lost, "duplicates": duplicates,
                      "drained": drained, "commit_p99_ms": learner.get("commit_p99_ms"),
                      "overflowed": learner.get("overflowed"), "flooders": args.flooders, "rows": args.rows,
                      "seconds": args.seconds, "load_average": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
