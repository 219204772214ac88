"""A fault soak: the whole system under a schedule of faults, and whether it kept its promises.

    sudo python tests/bench/chaos.py [--minutes M] [--sims N] [--partition auto|off|CPUS]

On one machine, as separate processes: a virtual cart (real-time priority, dropping and
corrupting a byte now and then), the hardware actor on it (through a symlink, so that an
unplugged cart can be plugged in again), a learner in a network namespace of its own joined to
this one by a veth pair, N sim actors (default 4), a router that everything goes through, and a
stream of hostile messages on every key. Snapshots are signed and the actors verify them. The
CPUs are partitioned as ``dcmotor up`` does it (``actor.partition``): the cart and the control
loop on the last CPU with the kernel's unbound workqueue, everything else on the others.
Over M minutes (default 10) the schedule kills the learner with SIGKILL three times, kills the
router for 10 s, cuts the learner's link for 10 s, kills a sim actor, stalls the cart for 100 ms
and unplugs it for 3 s. At the end the actors are stopped and drained, and:

- ``lost``, ``duplicates``: every sequence number an actor sent must be in the learner's dataset, once;
- ``snapshot_version_regressions``: an actor's policy version must never go backwards;
- ``late_replies_outside_stalls``: device timeouts other than those the stall and unplug cause;
- ``crashes``: processes that ended without being killed by the schedule;
- ``motor_zero_after_device_faults``: after each device fault, the device's next command is 0;
- ``ring_overruns``: rows a loop overwrote in its ring before its courier numbered them (so
  counted nowhere in ``lost``), summed over every actor's lives: target 0;
- ``learning_after_faults``: after each fault, before the next, every actor took a newer snapshot
  (its ``snapshot_in_use`` grew) and the learner stored more of every actor's rows (its
  ``upto/<actor>`` grew): the actors' figures, not the learner's version (a clock, which grows anyway);
- ``hostile``: per kind of hostile message, how many were sent and what became of them at every
  receiver (refused, acted on, overwritten unread, unaccounted, not running: ``chaos_hostile``),
  sent from a session of their own so that no sender counts its own; ``hostile_acted_on``: the
  table's acted on plus rows stored beyond those sent (target 0).

Needs root (the network namespace); the last line is one JSON object.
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

import numpy as np  # noqa: E402

from actor.partition import Partition, format_list  # noqa: E402
from protocol import wire  # noqa: E402
from simulator.virtual_cart import read_records  # noqa: E402
from tests.bench.chaos_hostile import OLD_VERSION, HostileProbe  # noqa: E402
from tests.system import (Processes, Watcher, free_endpoint, loopback_session, lost_and_duplicates,  # noqa: E402
                          remove_run_folder, stored_sequences, veth_namespace)
from tests.protocol.test_wire import snapshot  # noqa: E402

_TAG = os.getpid() % 250 + 1   # a namespace and a subnet of this run's own: another soak may be running
NS, HOST_IF, NS_IF = f"dcmchaos{_TAG}", f"vhchaos{_TAG}", f"vgchaos{_TAG}"
HOST_IP, NS_IP = f"10.233.{_TAG}.1", f"10.233.{_TAG}.2"


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def make_namespace() -> None:
    subprocess.run(["ip", "netns", "del", NS], capture_output=True)  # one a killed run of this pid left
    veth_namespace(NS, HOST_IF, NS_IF, HOST_IP, NS_IP)


def learning_after(fault_at: list[tuple[str, float]], progress: list, actors: list[str]) -> list[tuple[str, bool, dict]]:
    """Per fault: whether, after it and before the next (or the end), every actor's snapshot in
    use and the learner's upto for it both grew past what they were when it began."""
    results = []
    for index, (kind, when) in enumerate(fault_at):
        until = fault_at[index + 1][1] if index + 1 < len(fault_at) else float("inf")
        before = next((figures for t, figures in reversed(progress) if t <= when), None)
        after = [figures for t, figures in progress if when < t < until]
        detail = {}
        for actor in actors:
            in_use0, upto0 = before[actor] if before else (0.0, 0.0)
            detail[actor] = {"snapshot": any(f[actor][0] > in_use0 for f in after),
                             "stored": any(f[actor][1] > upto0 for f in after)}
        results.append((kind, all(d["snapshot"] and d["stored"] for d in detail.values()), detail))
    return results


def device_figures(paths: list[Path]) -> dict:
    """Timeouts outside the injected faults (the device's records say when it stalled or was
    unplugged), and whether the motor got 0 after each such device fault: the next command the
    device took, or after an unplug the first the re-plugged device took."""
    late, zero_after, faults = 0, 0, 0
    devices = []
    for path in paths:
        records = read_records(path)
        try:
            start = next(i for i, r in enumerate(records) if r["event"] == "command" and r["byte"] == 0x80)
        except StopIteration:
            continue
        last = max((i for i, r in enumerate(records) if r["event"] == "command" and not r["discarded"]), default=start)
        devices.append((records[start + 1:], records[start + 1:last + 1]))  # all of it; while an actor drove it
    for index, (window, driven) in enumerate(devices):
        fault_times = [r["t_ns"] / 1e9 for r in window if r["event"] == "fault" and r.get("kind") in ("stall", "unplug")]
        for when in fault_times:
            faults += 1
            after = next((r for r in window if r["event"] == "command" and r["t_ns"] / 1e9 > when and not r["discarded"]),
                         None)
            if after is None and index + 1 < len(devices):  # unplugged: the next device's first command
                after = next((r for r in devices[index + 1][0] if r["event"] == "command" and not r["discarded"]), None)
            zero_after += after is not None and after["byte"] in (0x00, 0x80)
        for r in driven:  # the device times out once the actor has stopped: not a late reply
            if r["event"] != "timeout":
                continue
            t = r["t_ns"] / 1e9
            if not any(f <= t <= f + 0.5 for f in fault_times):
                late += 1
    return {"late_replies_outside_stalls": late, "device_faults": faults, "motor_zero_after_device_faults": zero_after}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sims", type=int, default=4)
    parser.add_argument("--out", default="/tmp/dcmotor-chaos")
    parser.add_argument("--keep", action="store_true", help="keep the run folder (datasets, journals, logs) once its figures are read")
    parser.add_argument("--partition", default="auto", help="auto (default), off, or the control loop's CPUs")
    args = parser.parse_args()
    if os.geteuid() != 0:
        print(json.dumps({"skipped": "needs root for the learner's network namespace"}))
        return 0
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    out.mkdir(parents=True)
    total = args.minutes * 60
    run = "chaos"
    keys = out / "keys"
    subprocess.run([sys.executable, "-m", "deploy.cli", "keys", "--out", str(keys), "--run", run, "--actors", "cart-0"],
                   check=True, capture_output=True, timeout=60)
    make_namespace()
    partition = Partition(args.partition, who="chaos").__enter__()  # as dcmotor up does; put back in the finally
    processes = Processes(out / "logs", partition)
    router_port = free_endpoint().rsplit(":", 1)[1]
    local, for_learner = f"tcp/127.0.0.1:{router_port}", f"tcp/{HOST_IP}:{router_port}"
    client = str(Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "insecure" / "client.json5")
    actors = ["cart-0"] + [f"sim-chaos-{i}" for i in range(args.sims)]
    expected_exits: dict[str, int] = {}
    unplugs_due: dict[str, float] = {}   # a cart closes its port on its own clock (from its start), then exits 0
    faults: dict[str, int] = {}
    crashes: list[str] = []
    carts: list[Path] = []
    link = out / "cart-port"

    def start(name: str, *command: str, **kw):
        expected_exits.pop(name, None)
        side = "control" if name.startswith("cart") else None if name == "actor" else "rest"  # the actor places itself
        return processes.start(name, *command, side=side, **kw)

    def start_router():
        start("router", "router", "--zenoh-config", str(Path(client).with_name("router.json5")), "--listen", local, for_learner)

    def start_learner():
        start("learner", "learner", "--run", run, "--zenoh-config", client, "--connect", for_learner,
              "--state-dir", str(out / "learner"), "--signing-key", str(keys / "snapshot-signing.key"),
              prefix=("ip", "netns", "exec", NS))

    def start_cart(index: int, stall_at: float | None, unplug_at: float | None):
        record = out / f"cart-{index}.jsonl"
        carts.append(record)
        extra = (["--stall-at", str(stall_at), "--stall-ms", "100"] if stall_at else []) + \
                (["--unplug-at", str(unplug_at)] if unplug_at else [])
        start(f"cart{index}", "virtual-cart", "--seed", str(index), "--realtime", "--record", str(record),
              "--drop-rate", "0.001", "--corrupt-rate", "0.001", *extra)
        if unplug_at:
            unplugs_due[f"cart{index}"] = time.monotonic() + unplug_at
        port = processes.port_of(f"cart{index}")
        tmp = link.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(port)
        os.replace(tmp, link)
        return time.monotonic()

    def start_sim(index: int):
        name = f"sim-chaos-{index}"
        start(name, "sim-actor", "--run", run, "--zenoh-config", client, "--connect", local, "--id", name,
              "--sim", "physics", "--wheels", "2", "--state-dir", str(out / name), "--seed", str(index),
              "--verify-key", str(keys / "snapshot-verify.pub"), "--drain-seconds", "180")

    def kill(name: str):
        expected_exits[name] = 1
        processes.kill(name)

    watcher = intruder = probe = None
    overruns_total: dict[str, float] = {}   # summed over each actor's lives (a restarted loop counts from 0)
    overruns_last: dict[str, float] = {}
    progress: list[tuple[float, dict[str, tuple[float, float]]]] = []  # (when, actor: (in use, learner's upto))

    def observe() -> None:
        watcher.poll()
        for name in actors:
            value = watcher.get(name, "ring_overruns")
            last = overruns_last.get(name, 0.0)
            overruns_total[name] = overruns_total.get(name, 0.0) + (value - last if value >= last else value)
            overruns_last[name] = value
        progress.append((time.monotonic(), {a: (watcher.get(a, "snapshot_in_use"), watcher.get("learner", f"upto/{a}"))
                                            for a in actors}))
    try:
        start_router()
        time.sleep(1)
        start_learner()
        start_cart(0, stall_at=0.6 * total, unplug_at=0.7 * total)
        start("actor", "actor", "--port", str(link), "--run", run, "--zenoh-config", client, "--connect", local,
              "--state-dir", str(out / "cart-0"), "--verify-key", str(keys / "snapshot-verify.pub"),
              "--drain-seconds", "180", "--partition", format_list(partition.control) if partition.split.split else "off")
        for index in range(args.sims):
            start_sim(index)
        partition.place_self("rest", "this benchmark")
        watcher = Watcher(run, local)
        from protocol.signing import SnapshotSigner

        old_signed = wire.encode(SnapshotSigner(keys / "snapshot-signing.key", run).sign(snapshot(version=OLD_VERSION)))
        intruder = loopback_session(connect=[local])   # subscribes to nothing: no sender counts its own
        probe = HostileProbe(intruder, run, actors, old_signed)
        fault_at: list[tuple[str, float]] = []
        schedule = [(0.10, "learner_kill"), (0.20, "router_kill"), (0.30, "network_cut"), (0.40, "sim_actor_kill"),
                    (0.50, "learner_kill"), (0.60, "cart_stall"), (0.70, "cart_unplug"), (0.80, "learner_kill")]
        began = time.monotonic()
        while time.monotonic() - began < total:
            now = time.monotonic() - began
            while schedule and now >= schedule[0][0] * total:
                _, kind = schedule.pop(0)
                faults[kind] = faults.get(kind, 0) + 1
                observe()
                probe.interrupt()
                fault_at.append((kind, time.monotonic()))
                if kind == "learner_kill":
                    kill("learner")
                    time.sleep(2)
                    start_learner()
                elif kind == "router_kill":
                    kill("router")
                    time.sleep(10)
                    start_router()
                elif kind == "network_cut":
                    ip("link", "set", HOST_IF, "down")
                    time.sleep(10)
                    ip("link", "set", HOST_IF, "up")
                elif kind == "sim_actor_kill":
                    kill("sim-chaos-0")
                    time.sleep(2)
                    start_sim(0)
                elif kind == "cart_stall":
                    pass  # scheduled inside the virtual cart (--stall-at)
                elif kind == "cart_unplug":
                    time.sleep(3)                                   # the cart closed its port; plug in another
                    expected_exits["cart0"] = 0
                    start_cart(1, None, None)
            if time.monotonic() - began > 5:
                probe.step(watcher)
            for name, process in list(processes.running.items()):
                if process.poll() is not None and name not in expected_exits:
                    if process.returncode == 0 and time.monotonic() >= unplugs_due.get(name, float("inf")):
                        expected_exits[name] = 0   # its scheduled unplug, a moment before the schedule's own mark
                        continue
                    crashes.append(f"{name} (status {process.returncode})")
                    expected_exits[name] = process.returncode
            observe()
            time.sleep(0.5)
        observe()
        learning = learning_after(fault_at, progress, actors)
        forged = sum(watcher.get(a, "forged_snapshots") for a in actors)
        names = {actor: "actor" if actor == "cart-0" else actor for actor in actors}
        for actor in actors:                      # stop acting; each courier stays until what it sent is stored
            processes.running[names[actor]].send_signal(15)
        drained = watcher.wait_all_stored(actors, 200)
        sent = {a: int(watcher.get(a, "next_seq")) for a in actors}
        for actor in actors:  # an orderly stop exits 0: anything else is a crash too
            try:  # they were told to stop already: let them finish (a second SIGTERM during exit kills)
                processes.running[names[actor]].wait(timeout=60)
            except subprocess.TimeoutExpired:
                pass
            if (status := processes.stop(names[actor], timeout_s=200)) != 0:
                crashes.append(f"{names[actor]} (status {status} at the stop)")
        regressions = 0
        for actor, seen in watcher.in_use.items():
            regressions += sum(1 for a, b in zip(seen, seen[1:]) if b < a and b != 0)  # 0: a restarted actor, not yet given one
        if (status := processes.stop("learner", timeout_s=60)) != 0:
            crashes.append(f"learner (status {status} at the stop)")
    finally:
        for session in (watcher, intruder):
            if session is not None:
                session.close()
        processes.stop_all()
        subprocess.run(["ip", "netns", "del", NS], capture_output=True)
        partition_line = partition.line()
        partition.restore()
    stored = stored_sequences(out / "learner" / "dataset.log")
    lost, duplicates = lost_and_duplicates(sent, stored)
    unsent_stored = sum(int((np.unique(seqs) >= sent.get(actor, 0)).sum()) for actor, seqs in stored.items())
    totals = probe.totals()
    report = {
        "faults": faults, "sent": sum(sent.values()), "stored": int(sum(len(np.unique(s)) for s in stored.values())),
        "lost": lost, "duplicates": duplicates, "drained": drained,
        **device_figures(carts),
        "ring_overruns": int(sum(overruns_total.values())), "ring_overruns_by_actor": overruns_total,
        "crashes": len(crashes), "crashed": crashes, "snapshot_version_regressions": regressions,
        "learning_after_faults": {f"{kind}@{i}": ok for i, (kind, ok, _) in enumerate(learning)},
        "learning_after_faults_detail": {f"{kind}@{i}": detail for i, (kind, _, detail) in enumerate(learning)},
        "hostile_messages": probe.sent, "hostile_rounds": probe.rounds, "hostile_refused": totals["refused"],
        "hostile_overwritten_unread": totals["overwritten_unread"], "hostile_unaccounted": totals["unaccounted"],
        "hostile_acted_on": totals["acted_on"] + unsent_stored, "hostile": probe.table,
        "forged_snapshots_refused": int(forged),
        "minutes": args.minutes, "sims": args.sims, "sent_by_actor": sent, "partition": partition_line,
    }
    remove_run_folder(out, args.keep)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
