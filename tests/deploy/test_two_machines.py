"""Actor and learner as on two machines: each in a network namespace of its own, joined to the
router's namespace (this one) by a veth pair, with no route between them: everything they
exchange goes through ``dcmotor router``, secured as ``dcmotor keys`` sets it up (mutual TLS,
passwords, access control, signed snapshots).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid

import numpy as np
import pytest

from tests.system import Processes, Watcher, cannot_run_here, stored_sequences, veth_namespace

pytestmark = pytest.mark.slow


@pytest.fixture
def namespaces():
    """Two namespaces, 10.231.1.0/24 (actor) and 10.231.2.0/24 (learner), each on a veth to here."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        cannot_run_here("network namespaces need root and iproute2's 'ip' (CI runs as root)")
    tag = uuid.uuid4().hex[:6]
    made: list[str] = []
    try:
        for index, role in ((1, "a"), (2, "l")):
            ns = f"dcm{role}{tag}"
            made.append(ns)  # deleted below even if only half made
            veth_namespace(ns, f"vh{role}{tag}", f"vg{role}{tag}", f"10.231.{index}.1", f"10.231.{index}.2")
    except (subprocess.CalledProcessError, OSError) as error:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        cannot_run_here(f"cannot make network namespaces here: {getattr(error, 'stderr', error)}")
    yield made
    for ns in made:  # deleting a namespace deletes its end of the veth, and so the pair
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)


def test_actor_and_learner_reach_each_other_only_through_the_router(namespaces, tmp_path):
    actor_ns, learner_ns = namespaces
    unreachable = subprocess.run(["ip", "netns", "exec", actor_ns, "python3", "-c",
                                  "import socket; socket.create_connection(('10.231.2.2', 7447), timeout=2)"],
                                 capture_output=True, text=True, timeout=20)
    assert unreachable.returncode != 0 and "unreachable" in unreachable.stderr.lower()
    processes = Processes(tmp_path / "logs")
    run = "two-machines"
    keys = tmp_path / "keys"
    made = subprocess.run([sys.executable, "-m", "deploy.cli", "keys", "--out", str(keys), "--run", run, "--actors",
                           "sim-ns-0", "--hosts", "10.231.1.1", "10.231.2.1"], capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    zenoh_configs = keys / "zenoh"
    watcher = None
    try:
        processes.start("router", "router", "--zenoh-config", str(zenoh_configs / "router.json5"),
                        "--listen", "tls/10.231.1.1:7447", "tls/10.231.2.1:7447")
        time.sleep(1.0)
        processes.start("learner", "learner", "--run", run, "--zenoh-config", str(zenoh_configs / "learner.json5"),
                        "--connect", "tls/10.231.2.1:7447", "--state-dir", str(tmp_path / "learner"),
                        "--signing-key", str(keys / "snapshot-signing.key"), prefix=("ip", "netns", "exec", learner_ns))
        processes.start("sim-ns-0", "sim-actor", "--run", run, "--zenoh-config", str(zenoh_configs / "sim-ns-0.json5"),
                        "--connect", "tls/10.231.1.1:7447", "--id", "sim-ns-0", "--sim", "physics", "--pace", "free",
                        "--state-dir", str(tmp_path / "sim"), "--verify-key", str(keys / "snapshot-verify.pub"),
                        prefix=("ip", "netns", "exec", actor_ns))
        watcher = Watcher(run, "tls/10.231.1.1:7447", zenoh_configs / "watcher.json5")
        watcher.wait(lambda w: w.get("sim-ns-0", "snapshots_taken") >= 3 and w.get("learner", "iteration") > 3, 90,
                     "snapshots crossing the router")
        assert processes.stop("sim-ns-0") == 0
        watcher.wait(lambda w: w.get("learner", "upto/sim-ns-0") == w.get("sim-ns-0", "next_seq") > 0, 30,
                     "every transition stored")
        sent = int(watcher.get("sim-ns-0", "next_seq"))
        assert processes.stop("learner") == 0
        np.testing.assert_array_equal(np.sort(stored_sequences(tmp_path / "learner" / "dataset.log")["sim-ns-0"]),
                                      np.arange(sent))
    finally:
        if watcher is not None:
            watcher.close()
        processes.stop_all()


BRIDGED = "10.231.9"
"""The README's walk-through: the router .1, the learner .2 and the cart's PC .3 on one bridge
(this namespace .254, for the watcher)."""


@pytest.fixture
def bridged():
    """Three namespaces, router, learner and the cart's PC, on one bridge; deleted afterwards."""
    if os.geteuid() != 0 or shutil.which("ip") is None:
        cannot_run_here("network namespaces need root and iproute2's 'ip' (CI runs as root)")
    tag = uuid.uuid4().hex[:6]
    bridge, made = f"br{tag}", []

    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)

    try:
        ip("link", "add", bridge, "type", "bridge")
        ip("addr", "add", f"{BRIDGED}.254/24", "dev", bridge)
        ip("link", "set", bridge, "up")
        for index, role in ((1, "r"), (2, "l"), (3, "c")):
            ns = f"dcm{role}{tag}"
            ip("netns", "add", ns)
            made.append(ns)
            ip("link", "add", f"vh{role}{tag}", "type", "veth", "peer", "name", f"vg{role}{tag}")
            ip("link", "set", f"vg{role}{tag}", "netns", ns)
            ip("link", "set", f"vh{role}{tag}", "master", bridge)
            ip("link", "set", f"vh{role}{tag}", "up")
            ip("-n", ns, "addr", "add", f"{BRIDGED}.{index}/24", "dev", f"vg{role}{tag}")
            ip("-n", ns, "link", "set", f"vg{role}{tag}", "up")
            ip("-n", ns, "link", "set", "lo", "up")
    except (subprocess.CalledProcessError, OSError) as error:
        for ns in made:
            subprocess.run(["ip", "netns", "del", ns], capture_output=True)
        subprocess.run(["ip", "link", "del", bridge], capture_output=True)
        cannot_run_here(f"cannot make network namespaces here: {getattr(error, 'stderr', error)}")
    yield dict(zip(("router", "learner", "cart_pc"), made))
    for ns in made:
        subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
    subprocess.run(["ip", "link", "del", bridge], capture_output=True, timeout=10)


def test_the_carts_pc_joins_the_secured_router_with_actor_and_sim_started_together_on_a_busy_machine(bridged, tmp_path):
    """The README's two-machine walk-through in three namespaces, configs from ``dcmotor keys
    --hosts`` the three addresses; two CPU-bound processes keep the machine busy, and the hardware
    actor (on a virtual cart) and a sim actor start on the cart's PC at the same moment. Both
    connect (a handshake that fails is tried again, saying why) and the learner stores both's rows."""
    processes = Processes(tmp_path / "logs")
    keys, run = tmp_path / "keys", "cart"
    made = subprocess.run([sys.executable, "-m", "deploy.cli", "keys", "--out", str(keys), "--run", run, "--actors",
                           "cart-0", "sim-lab-0", "--hosts", *(f"{BRIDGED}.{i}" for i in (1, 2, 3)),
                           "--router", f"tcp/{BRIDGED}.1:7448"], capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    configs, verify = keys / "zenoh", ("--verify-key", str(keys / "snapshot-verify.pub"))
    cart_pc = ("ip", "netns", "exec", bridged["cart_pc"])
    busy: list[subprocess.Popen] = []
    watcher = None
    try:
        processes.start("router", "router", "--zenoh-config", str(configs / "router.json5"),
                        prefix=("ip", "netns", "exec", bridged["router"]))
        processes.start("learner", "learner", "--run", run, "--zenoh-config", str(configs / "learner.json5"),
                        "--state-dir", str(tmp_path / "learner"), "--signing-key", str(keys / "snapshot-signing.key"),
                        prefix=("ip", "netns", "exec", bridged["learner"]))
        processes.start("cart", "virtual-cart", "--seed", "4", "--realtime", prefix=cart_pc)
        port = processes.port_of("cart")
        busy = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(2)]
        processes.start("cart-0", "actor", "--run", run, "--zenoh-config", str(configs / "cart-0.json5"), *verify,
                        "--port", port, "--state-dir", str(tmp_path / "cart"), prefix=cart_pc)
        processes.start("sim-lab-0", "sim-actor", "--run", run, "--zenoh-config", str(configs / "sim-lab-0.json5"),
                        *verify, "--id", "sim-lab-0", "--sim", "physics", "--state-dir", str(tmp_path / "sim"),
                        prefix=cart_pc)
        watcher = Watcher(run, f"tls/{BRIDGED}.1:7448", configs / "watcher.json5")
        actors = ("cart-0", "sim-lab-0")
        watcher.wait(lambda w: all(w.get("learner", f"upto/{a}") > 0 and w.get(a, "snapshots_taken") >= 1 for a in actors),
                     180, "both actors' rows stored and a snapshot taken by each, through the router")
        for name in actors:
            assert processes.running[name].poll() is None, processes.log(name)[-2000:]
    finally:
        for process in busy:
            process.kill()
            process.wait()
        if watcher is not None:
            watcher.close()
        processes.stop_all()
