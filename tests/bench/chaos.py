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
- ``learning_after_faults``: after each fault the learner published a snapshot newer than any before it;
- ``hostile_messages`` sent, ``hostile_rejected`` refused (counted by the receivers, summed over
  their restarts: a message on the snapshot key reaches every actor; one on a key nobody
  subscribes to, or that a latest-wins receiver overwrote unread, is counted by none);
  ``hostile_acted_on``: hostile snapshots an actor used plus rows stored beyond those sent (0).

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

import msgpack  # noqa: E402
import numpy as np  # noqa: E402

from actor.partition import Partition, format_list  # noqa: E402
from protocol import wire  # noqa: E402
from protocol.keys import RunKeys  # noqa: E402
from simulator.virtual_cart import read_records  # noqa: E402
from tests.protocol.test_wire import pack_snapshot, raw, snapshot, transitions  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint, stored_sequences, veth_namespace  # noqa: E402

NS, HOST_IF, NS_IF, HOST_IP, NS_IP = "dcmchaos", "vhchaos", "vgchaos", "10.233.1.1", "10.233.1.2"


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


def make_namespace() -> None:
    subprocess.run(["ip", "netns", "del", NS], capture_output=True)
    veth_namespace(NS, HOST_IF, NS_IF, HOST_IP, NS_IP)


def hostile_payloads(run: str, rng: np.random.Generator, old_signed: bytes, huge: bool) -> list[bytes]:
    """One of each kind of bad message the issue lists, made fresh each round (the huge one on
    one key per round: it is there to be refused unparsed, not to load the machine)."""
    good = raw(snapshot(version=2**62))
    nan_layer = dict(good["layers"][0], weight=np.full(32, np.nan, "<f4").tobytes())
    batch = msgpack.unpackb(wire.encode(transitions(n=4, actor="sim-chaos-0")))
    return [
        rng.bytes(int(rng.integers(1, 400))),                                        # random bytes
        wire.encode(snapshot(version=2**62))[: int(rng.integers(5, 200))],            # truncated msgpack
        pack_snapshot(good, schema=99),                                               # unknown version
        pack_snapshot(dict(good, version="latest")),                                  # wrong type
        pack_snapshot(dict(good, layers=[nan_layer] + good["layers"][1:])),           # NaN weights
        pack_snapshot(dict(good, input_scale=[float("inf")] * 3)),                    # infinite values
        pack_snapshot(dict(good, layers=good["layers"][:1])),                         # wrong shape
        msgpack.packb(dict(batch, count=60_000)),                                     # arrays shorter than claimed
        *([b"\x81" + b"\x00" * (wire.MAX_MESSAGE_BYTES + 1)] if huge else []),     # a huge message
        wire.encode(snapshot(version=2**62)),                                         # valid but unsigned
        old_signed,                                                                   # a replayed old snapshot
    ]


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
    parser.add_argument("--tune-kworkers", action="store_true",
                        help="raise the kernel's kworker/u* threads to SCHED_FIFO 70 for the run (serial bytes pass "
                             "through them: deploy/realtime/kworker-priority.sh; restored afterwards)")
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
    script = Path(__file__).resolve().parents[2] / "deploy" / "realtime" / "kworker-priority.sh"
    tuner = subprocess.Popen([str(script), "--watch", "70"]) if args.tune_kworkers else None
    partition = Partition(args.partition, who="chaos").__enter__()  # as dcmotor up does; put back in the finally
    processes = Processes(out / "logs", partition)
    router_port = free_endpoint().rsplit(":", 1)[1]
    local, for_learner = f"tcp/127.0.0.1:{router_port}", f"tcp/{HOST_IP}:{router_port}"
    client = str(Path(__file__).resolve().parents[2] / "deploy" / "zenoh" / "insecure" / "client.json5")
    actors = ["cart-0"] + [f"sim-chaos-{i}" for i in range(args.sims)]
    expected_exits: dict[str, int] = {}
    faults: dict[str, int] = {}
    crashes: list[str] = []
    iterations_at: list[tuple[str, float, float]] = []   # (fault, time, newest snapshot version then)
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

    watcher = None
    hostile_sent = hostile_round = 0
    refused_total: dict[str, float] = {}   # summed over each process's lives (a restart starts from 0)
    refused_last: dict[str, float] = {}
    versions: list[tuple[float, float]] = []  # (when, the learner's snapshot version then)

    def observe() -> None:
        watcher.poll()
        for name in ["learner", *actors]:
            value = watcher.get(name, "refused_messages")
            last = refused_last.get(name, 0.0)
            refused_total[name] = refused_total.get(name, 0.0) + (value - last if value >= last else value)
            refused_last[name] = value
        version = watcher.get("learner", "version")
        if version and (not versions or version != versions[-1][1]):
            versions.append((time.monotonic(), version))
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
        keys_of = RunKeys(run)
        rng = np.random.default_rng(0)
        from protocol.signing import SnapshotSigner

        old_signed = wire.encode(SnapshotSigner(keys / "snapshot-signing.key", run).sign(snapshot(version=5)))
        hostile_keys = [keys_of.snapshot, keys_of.learner_status] + [k for a in actors for k in (
            keys_of.transitions(a), keys_of.episodes(a), keys_of.actor_status(a), keys_of.ack(a))]
        schedule = [(0.10, "learner_kill"), (0.20, "router_kill"), (0.30, "network_cut"), (0.40, "sim_actor_kill"),
                    (0.50, "learner_kill"), (0.60, "cart_stall"), (0.70, "cart_unplug"), (0.80, "learner_kill")]
        began = time.monotonic()
        next_hostile = began + 5
        while time.monotonic() - began < total:
            now = time.monotonic() - began
            while schedule and now >= schedule[0][0] * total:
                _, kind = schedule.pop(0)
                faults[kind] = faults.get(kind, 0) + 1
                observe()
                iterations_at.append((kind, time.monotonic(), max((v for _, v in versions), default=0.0)))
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
            if time.monotonic() >= next_hostile:
                huge_key = hostile_keys[hostile_round % len(hostile_keys)]
                rounds = {key: hostile_payloads(run, rng, old_signed, huge=key == huge_key) for key in hostile_keys}
                for kind in range(max(len(p) for p in rounds.values())):
                    for key, payloads in rounds.items():
                        if kind < len(payloads):
                            watcher.session.put(key, payloads[kind])
                            hostile_sent += 1
                    time.sleep(0.03)  # receivers keep the latest message per key: give them time to see each
                hostile_round += 1
                next_hostile = time.monotonic() + 10
            for name, process in list(processes.running.items()):
                if process.poll() is not None and name not in expected_exits:
                    crashes.append(f"{name} (status {process.returncode})")
                    expected_exits[name] = process.returncode
            observe()
            time.sleep(0.5)
        observe()
        # learning went on after a fault: a snapshot newer than every one before it was published
        learning = [(kind, any(t > when and v > then for t, v in versions)) for kind, when, then in iterations_at]
        refused = dict(refused_total, watcher=float(watcher.refused))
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
        hostile_in_use = sum(v == 2**62 for seen in watcher.in_use.values() for v in seen)  # a hostile snapshot acted on
        regressions = 0
        for actor, seen in watcher.in_use.items():
            regressions += sum(1 for a, b in zip(seen, seen[1:]) if b < a and b != 0)  # 0: a restarted actor, not yet given one
        if (status := processes.stop("learner", timeout_s=60)) != 0:
            crashes.append(f"learner (status {status} at the stop)")
    finally:
        if watcher is not None:
            watcher.close()
        processes.stop_all()
        subprocess.run(["ip", "netns", "del", NS], capture_output=True)
        if tuner is not None:
            tuner.terminate()
            tuner.wait()
            subprocess.run([str(script), "--restore"], check=False)
        partition_line = partition.line()
        partition.restore()
    stored = stored_sequences(out / "learner" / "dataset.log")
    lost = duplicates = 0
    for actor, count in sent.items():
        seqs = stored.get(actor, np.array([], np.int64))
        duplicates += len(seqs) - len(np.unique(seqs))
        lost += count - int(np.isin(np.arange(count), seqs).sum())
    report = {
        "faults": faults, "sent": sum(sent.values()), "stored": int(sum(len(np.unique(s)) for s in stored.values())),
        "lost": lost, "duplicates": duplicates, "drained": drained,
        **device_figures(carts),
        "crashes": len(crashes), "crashed": crashes, "snapshot_version_regressions": regressions,
        "learning_after_faults": {f"{kind}@{i}": grew for i, (kind, grew) in enumerate(learning)},
        "hostile_messages": hostile_sent, "hostile_rejected": int(sum(refused.values())),
        "hostile_acted_on": int(hostile_in_use) + max(int(sum(len(np.unique(s)) for s in stored.values())) - sum(sent.values()), 0),
        "hostile_rejected_by": refused, "forged_snapshots_refused": int(forged),
        "minutes": args.minutes, "sims": args.sims, "sent_by_actor": sent, "partition": partition_line,
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
