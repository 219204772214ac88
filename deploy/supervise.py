"""``dcmotor up``'s children and their supervision: start them in order, follow their heartbeats with
a progress bar, stop when the time is up, the cart has run its episodes, a child exits or Ctrl-C.
"""

from __future__ import annotations

import signal
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from actor.partition import Partition
from actor.partition.core import Side
from actor.realtime import GRANT_FIFO, realtime_permitted
from protocol import transport, wire
from protocol.commandline import stop_event
from protocol.keys import RunKeys


@dataclass
class Child:
    name: str
    command: list[str]
    log: Path
    side: Side | None = "rest"
    """Where the partition puts it: the control core (the virtual cart), the rest, or where it
    places itself (None: the hardware actor, whose loop takes the control core, its courier the rest)."""
    label: str = ""
    process: subprocess.Popen | None = None

    def start(self, partition: Partition | None = None) -> "Child":
        self.log.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.log, "w")
        self.process = subprocess.Popen(self.command, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                        start_new_session=True)  # Ctrl-C reaches dcmotor up only; it stops us in order
        if partition is not None and self.side is not None:
            partition.place(self.process.pid, self.side, self.label or self.name)
        return self

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.process is None:
            return None
        if self.alive():
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


@dataclass
class Watch:
    """What the heartbeats say."""

    learner: dict[str, float] = field(default_factory=dict)
    actors: dict[str, dict[str, float]] = field(default_factory=dict)
    snapshot: wire.Snapshot | None = None
    learner_text: str = ""
    """The learner's heartbeat text (why it has no model of the cart yet, where it has none)."""


def supervise(args, run: str, endpoint: str, children: list[Child], partition: Partition) -> tuple[Watch, str]:
    """Start everything, follow the heartbeats with a progress bar, return why it stopped."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    watch = Watch()
    interrupted = stop_event()
    config = transport.local_config(["tcp/127.0.0.1:0"], [endpoint])
    keys = RunKeys(run)
    began = time.monotonic()
    with transport.open_session(config, "watcher of dcmotor up") as session:
        statuses = session.declare_subscriber(f"{keys.base}/**/status", zenoh.handlers.FifoChannel(1024))
        snapshots = session.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
        next(c for c in children if c.name == "learner").start(partition)
        cart = next((c for c in children if c.name == "cart"), None)
        if cart is not None:
            cart.start(partition)
            port = _read_port(cart)
            actor = next(c for c in children if c.name == "actor")
            actor.command = [port if part == "{port}" else part for part in actor.command]
        for child in children:
            if child.process is None:
                child.start(partition)
        announce_partition(partition)
        total = args.episodes if args.episodes else args.minutes * 60
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[figures]}"),
                      TimeElapsedColumn(), refresh_per_second=2) as progress:
            task = progress.add_task("episodes" if args.episodes else "time", total=total, figures="starting ...")
            reason = "time is up"
            while True:
                _drain(statuses, snapshots, watch)
                cart_figures = watch.actors.get("cart-0", {})
                done = cart_figures.get("episodes", 0) if args.episodes else time.monotonic() - began
                progress.update(task, completed=min(done, total), figures=_figures(watch))
                if done >= total:
                    break
                if interrupted.is_set():
                    reason = "interrupted"
                    break
                dead = [c.name for c in children if not c.alive()]
                if dead and (args.episodes is None or "actor" not in dead):
                    reason = f"{', '.join(dead)} exited (see its log)"
                    break
                if dead:  # the actor stops itself after --episodes
                    break
                time.sleep(0.5)
        _drain(statuses, snapshots, watch)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C cuts the summary short
    return watch, reason


def announce_partition(partition: Partition) -> None:
    """The one line: where each process runs, what was set, what could not be and how to grant it
    (this process, its Zenoh session and the Rerun merge at the end go to the rest too)."""
    partition.place_self("rest", "this process")
    if partition.split.split:
        partition.placed["control"].insert(0, "the control loop")
        partition.placed["rest"].append("the courier")
    if not realtime_permitted():
        partition.refused.append(GRANT_FIFO)
    print(partition.line(), flush=True)


def _read_port(cart: Child, timeout_s: float = 20.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = cart.log.read_text() if cart.log.exists() else ""
        line = text.splitlines()[0] if text else ""
        if line.startswith("/dev/"):
            return line.strip()
        if not cart.alive():
            raise RuntimeError(f"the virtual cart exited: {text[-500:]}")
        time.sleep(0.05)
    raise RuntimeError("the virtual cart did not print its port")


def _drain(statuses, snapshots, watch: Watch) -> None:
    while (sample := statuses.try_recv()) is not None:
        try:
            status = wire.decode(sample.payload.to_bytes(), expect="status")
        except wire.WireError:
            continue
        if status.role == "learner":
            watch.learner, watch.learner_text = status.values, status.text
        elif status.role == "actor":
            watch.actors[status.id] = status.values
    sample = snapshots.try_recv()
    if sample is not None:
        try:
            watch.snapshot = wire.decode(sample.payload.to_bytes(), expect="snapshot")
        except wire.WireError:
            pass


def _figures(watch: Watch) -> str:
    """The progress bar's text: what a person can read (counts and ages, not version stamps)."""
    cart = watch.actors.get("cart-0", {})
    sims = [v for k, v in watch.actors.items() if k.startswith("sim-")]
    loss = watch.learner.get("loss")
    loss_text = f"{loss:.4f}" if loss is not None else "-"
    taken = int(cart.get("snapshots_taken", 0))
    age = cart.get("snapshot_age_s")
    age_text = f", newest {age:.1f} s old" if taken and age is not None else ""
    return (f"cart episodes {int(cart.get('episodes', 0))}, successes {int(cart.get('successes', 0))} | "
            f"sim episodes {int(sum(s.get('episodes', 0) for s in sims))} | learner iteration "
            f"{int(watch.learner.get('iteration', 0))}, loss {loss_text} | cart took {taken} snapshots{age_text}")
