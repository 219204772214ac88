"""What ``dcmotor actor`` and ``dcmotor sim-actor`` share: their common flags and checks, and running
one actor (its loop here, its courier beside it) until it is told to stop.

| piece                | what                                                                        |
|----------------------|-----------------------------------------------------------------------------|
| ``common_options``   | --state-dir, --episodes, --seconds, --seed, --drain-seconds (``CourierSettings``), --verify-key, --log-level, the network and Rerun flags |
| ``check_common``     | the network options and the verify key, checked before any process starts   |
| ``courier_launch``   | the ``CourierLaunch`` the flags give for one actor                           |
| ``run_actor``        | the shared block, the courier (``CourierThread`` or ``CourierProcess``), the loop, in order, and the stop |
| ``log_off_the_loop`` | logging through a queue, so that a slow pipe never holds up the control loop |
"""

from __future__ import annotations

import argparse
import logging
import os
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import TYPE_CHECKING

from actor.courier import CourierIdentity, CourierLaunch, CourierSettings, preset
from actor.loop import ActorLoop, LoopSettings
from actor.partition import Partition
from actor.realtime import GRANT_FIFO, enter_realtime, freeze_gc
from actor.ring import LOOP_PID, STOPPED, SharedBlock
from protocol import telemetry, transport
from protocol.commandline import default_state_dir, fail, number, settings_from, settings_options, stop_event, whole
from protocol.task import TaskSettings
from simulator.choice import MODEL

if TYPE_CHECKING:
    from actor.environments import CartEnvironment, SimEnvironment

log = logging.getLogger("dcmotor.actor")

RING_ROWS = 1 << 16
"""About 22 minutes of the cart's transitions; seconds of a free-running simulator's."""


def common_options(parser: argparse.ArgumentParser) -> None:
    """The flags both actor commands take."""
    parser.add_argument("--state-dir", metavar="DIR", help="where the journal of unacknowledged transitions lives "
                                                           "(default ~/.local/state/dcmotor-rl/<run>/<actor>)")
    parser.add_argument("--episodes", type=whole(), metavar="N", help="stop after N episodes (default: run until stopped)")
    parser.add_argument("--seconds", type=number(), metavar="S", help="stop after S seconds")
    parser.add_argument("--seed", type=whole(), default=None, help="seed of starts and exploration")
    settings_options(parser, CourierSettings, ["drain_seconds"])
    parser.add_argument("--verify-key", metavar="FILE", help="the learner's public key (dcmotor keys: snapshot-verify.pub): "
                                                           "act only on snapshots it signed")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser)
    telemetry.add_options(parser)


def check_common(args: argparse.Namespace) -> None:
    """The network options and the verify key; ValueError or TransportError naming what is wrong."""
    transport.config_from_options(args)  # a bad config fails here, before any process starts
    if args.verify_key:
        from protocol.signing import SnapshotVerifier

        SnapshotVerifier(args.verify_key, args.run)  # a KeyFileError (a ValueError) names the file


def courier_launch(args: argparse.Namespace, actor: str, simulator: str, pace: str) -> CourierLaunch:
    """What the courier of ``actor`` is started with (``pace``: its loop's, ``LoopSettings.pace``)."""
    state_dir = Path(args.state_dir) if args.state_dir else default_state_dir(args.run, actor)
    network = transport.NetworkOptions.from_args(args)
    simulated = simulator != "cart"
    settings = preset(actor, gathers=simulated and pace != "realtime", free_running=simulated and pace == "free")
    return CourierLaunch(CourierIdentity(args.run, actor, simulator, state_dir, args.verify_key),
                         settings_from(args, CourierSettings, settings),
                         network.zenoh_config, network.connect, network.listen, args.rerun_save, args.rerun_connect)


def log_off_the_loop(level: str, fmt: str) -> None:
    """Log records are queued; a listener thread writes them, so that a slow file or pipe never
    holds up the control loop (it only appends to a queue, and logs only when something is wrong)."""
    import atexit
    import logging.handlers
    import queue

    records: queue.SimpleQueue = queue.SimpleQueue()
    handler = logging.StreamHandler()
    handler.setFormatter(logging.Formatter(fmt))
    listener = logging.handlers.QueueListener(records, handler)
    listener.start()
    root = logging.getLogger()
    root.handlers[:] = [logging.handlers.QueueHandler(records)]
    root.setLevel(level)
    atexit.register(listener.stop)


def remove_stale_rings(folder: Path) -> list[Path]:
    """Remove the rings (``dcmotor-<run>-<actor>-<pid>.ring``) of hardware actors that are gone: an
    actor unlinks its own at exit, but one that was killed (SIGKILL, a crash) cannot, and each
    left 9 MB of shared memory behind. A ring whose loop's pid lives is kept; the removed ones are
    returned. (A courier still draining a dead loop's ring keeps its mapping: unlinking a file
    does not unmap it.)"""
    removed = []
    for path in folder.glob("dcmotor-*.ring"):
        pid = path.stem.rsplit("-", 1)[-1]
        if not pid.isdigit() or _alive(int(pid)):
            continue
        try:
            path.unlink()
            removed.append(path)
        except OSError:
            pass  # another user's, or removed meanwhile
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def run_actor(args: argparse.Namespace, actor: str, simulator: str, env: SimEnvironment | CartEnvironment,
              settings: LoopSettings, seed: int | None, courier_in_thread: bool, priority: int = 0,
              partition: Partition | None = None) -> int:
    """Run one actor until ``--episodes``, ``--seconds`` or a signal; its exit status.

    A sim actor's courier is a thread (``courier_in_thread``); the hardware actor's a process of its
    own, placed on the ``partition``'s other CPUs, and its loop then moves to the control core,
    enters real-time scheduling (``priority`` > 0), freezes the collector and connects to the
    device last: from there on every 20 ms status must be answered."""
    launch = courier_launch(args, actor, simulator, settings.pace)
    stop = stop_event(args.seconds)
    if courier_in_thread:
        block = SharedBlock(RING_ROWS)
    else:
        shm = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
        for path in remove_stale_rings(shm):
            log.info("removed the ring of an actor that is gone: %s", path)
        block = SharedBlock(RING_ROWS, shm / f"dcmotor-{args.run}-{actor}-{os.getpid()}.ring")
    block.header[LOOP_PID] = os.getpid()
    model_sink = env.use_model if simulator == MODEL else None  # a sim actor that runs the learner's model
    courier = CourierThread(block, launch, stop, model_sink) if courier_in_thread else CourierProcess(block, launch, partition)
    loop = ActorLoop(env, block, TaskSettings(), settings, seed=seed)
    if not courier_in_thread:
        from actor.driver import CartError

        loop.on_episode_boundary = courier.revive
        env.between_steps = loop.poll_snapshot  # a snapshot that comes while the wheel is repositioned
        sys.setswitchinterval(0.0005)  # should the log listener hold the GIL, the loop gets it back fast
        if partition is not None:
            partition.place_self("control", "control loop")
        if priority > 0:
            done = enter_realtime(priority)
            log.info("control loop: %s", done)
            if partition is not None and done.startswith("SCHED_FIFO"):
                partition.done.append(f"{done.split(',')[0]} for the loop")
            elif partition is not None:
                partition.refused.append(GRANT_FIFO)
        if partition is not None:
            log.info("%s", partition.line())
        freeze_gc()
        try:  # last: from here on every 20 ms status must be answered
            env.connect()
        except CartError as error:
            stop.set()
            block.header[STOPPED] = 1
            courier.join()
            block.unlink()
            fail("dcmotor actor", f"--port {args.port}: {error}")
    try:
        loop.run(stop.is_set, args.episodes)
    finally:
        block.header[STOPPED] = 1
        stop.set()
        courier.join()
        block.unlink()
    log.info("%s: %d episodes, %d refused snapshots", actor, loop.episodes_done, loop.refused)
    return 1 if courier.failed else 0


class CourierThread:
    """A sim actor's courier, a thread of the actor's process; if it fails, the actor stops
    (with status 1, so that whoever started it can start it again: the journal keeps its data)."""

    def __init__(self, block: SharedBlock, launch: CourierLaunch, stop: threading.Event, model_sink=None):
        from actor.courier import run_courier

        self.failed = False

        def run() -> None:
            try:
                run_courier(block, launch, stop.is_set, model_sink)
            except Exception:  # noqa: BLE001 - anything that ends the courier ends the actor, loudly
                log.exception("the courier failed; stopping this actor")
                self.failed = True
                stop.set()

        self.thread = threading.Thread(target=run, name="courier", daemon=True)
        self.thread.start()

    def revive(self) -> None:
        pass

    def join(self) -> None:
        self.thread.join(timeout=15)


class CourierProcess:
    """The hardware actor's courier, a process of its own (``python -m actor.courier``)."""

    failed = False
    """A courier process that exits is started again (``revive``), never a reason to stop the loop."""

    def __init__(self, block: SharedBlock, launch: CourierLaunch, partition: Partition | None = None):
        self.command = [sys.executable, "-m", "actor.courier", str(block.path), str(block.capacity), launch.encode()]
        self.partition = partition
        self.process = self._start()

    def _start(self) -> subprocess.Popen:
        """The courier, on the partition's other CPUs (off the control loop's)."""
        process = subprocess.Popen(self.command)
        if self.partition is not None:
            self.partition.place(process.pid, "rest", "courier")
        return process

    def revive(self) -> None:
        """Between episodes: a courier that died is started again (the ring kept its rows)."""
        if self.process.poll() is not None:
            log.error("the courier exited with status %s; starting it again", self.process.returncode)
            self.process = self._start()

    def join(self) -> None:
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
