"""``dcmotor actor`` (the hardware actor) and ``dcmotor sim-actor`` (simulator actors).

The hardware actor is two processes: the control loop (this one: real-time priority, the
serial port, the policy in numpy) and its courier (``python -m actor.courier``: Zenoh, the
journal, Rerun), joined by a shared block in /dev/shm, so that no Python work of the network
side ever competes with the loop for the GIL. A sim actor is one process per actor, its
courier a thread. Neither imports the learner: they meet it only on the wire.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from actor.loop import PACES, ActorLoop, LoopSettings
from actor.realtime import DEFAULT_PRIORITY, enter_realtime, freeze_gc
from actor.ring import LOOP_PID, STOPPED, SharedBlock
from protocol import telemetry, transport
from protocol.keys import check_actor
from protocol.task import TaskSettings

log = logging.getLogger("dcmotor.actor")

RING_ROWS = 1 << 16
"""About 22 minutes of the cart's transitions; seconds of a free-running simulator's."""


def default_state_dir(run: str, actor: str) -> Path:
    base = Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state"))
    return base / "dcmotor-rl" / run / actor


def _common_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--state-dir", metavar="DIR", help="where the journal of unacknowledged transitions lives "
                                                           "(default ~/.local/state/dcmotor-rl/<run>/<actor>)")
    parser.add_argument("--episodes", type=int, metavar="N", help="stop after N episodes (default: run until stopped)")
    parser.add_argument("--seconds", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--seed", type=int, default=None, help="seed of starts and exploration")
    parser.add_argument("--drain-seconds", type=float, default=3.0, metavar="S",
                        help="at a stop, wait this long for the learner to acknowledge what is left (the rest stays "
                             "in the journal and goes out at the next start)")
    parser.add_argument("--verify-key", metavar="FILE", help="the learner's public key (dcmotor keys: snapshot-verify.pub): "
                                                           "act only on snapshots it signed")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser)
    telemetry.add_options(parser)


def _stop_flag(seconds: float | None) -> threading.Event:
    """An event set by SIGINT/SIGTERM or when ``seconds`` have passed."""
    stop = threading.Event()

    def handler(signum: int, frame: object) -> None:
        stop.set()

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, handler)
    if seconds is not None:
        timer = threading.Timer(seconds, stop.set)
        timer.daemon = True
        timer.start()
    return stop


def _log_off_the_loop(level: str, fmt: str) -> None:
    """Log records are queued; a listener thread writes them, so that a slow file or pipe never
    holds up the control loop (it only appends to a queue, and logs only when something is wrong)."""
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
    import atexit

    atexit.register(listener.stop)


def _check_verify_key(args: argparse.Namespace) -> None:
    if args.verify_key:
        from protocol.signing import SnapshotVerifier

        SnapshotVerifier(args.verify_key, args.run)  # a KeyFileError (a ValueError) names the file


def _usage_error(prog: str, message: str) -> int:
    print(f"{prog}: {message}", file=sys.stderr)
    return 2


# --- sim actors -----------------------------------------------------------------------------------

def sim_actor_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcmotor sim-actor", description="simulator actors: act in the 1-NN "
                                     "simulator or the physics plant and send every transition to the learner")
    parser.add_argument("--count", type=int, default=1, help="actors to start, one process each (default 1)")
    parser.add_argument("--sim", choices=("knn", "physics"), default="physics", help="simulator (default physics)")
    parser.add_argument("--data", nargs="+", help="golf-cart .npz files or directories for --sim knn")
    parser.add_argument("--params", help="plant parameter file for --sim physics (default: the shipped one)")
    parser.add_argument("--wheels", type=int, default=1, help="wheels per actor, stepped together (default 1)")
    parser.add_argument("--pace", choices=PACES, default="snapshot",
                        help="free: as fast as possible; realtime: 50 Hz; snapshot (default): one episode per wheel "
                             "per snapshot version, so the learner stays current")
    parser.add_argument("--episodes-per-snapshot", type=int, default=1)
    parser.add_argument("--nice", type=int, default=10,
                        help="scheduling niceness (default 10): simulators take the CPU the learner and the cart's "
                             "actor leave, not the other way round")
    parser.add_argument("--id", help="actor id (default sim-<host>-0); with --count N the ids are <id>-0 .. <id>-(N-1) "
                                     "(default prefix sim-<host>)")
    _common_options(parser)
    return parser


def sim_actor_main(argv: list[str]) -> int:
    parser = sim_actor_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    logging.basicConfig(level=args.log_level, format="%(asctime)s sim-actor %(levelname)s %(message)s")
    if args.count < 1 or args.wheels < 1 or args.episodes_per_snapshot < 1:
        return _usage_error(prog, "--count, --wheels and --episodes-per-snapshot must be >= 1")
    if args.count > 1:
        prefix = args.id or f"sim-{_host()}"
        ids = [f"{prefix}-{index}" for index in range(args.count)]
    else:
        ids = [args.id or f"sim-{_host()}-0"]
    try:
        for actor in ids:
            check_actor(actor)
        transport.config_from_options(args)  # a bad config fails here, before any process starts
        _check_verify_key(args)
        dynamics, description = _make_dynamics(args)
    except (ValueError, transport.TransportError) as error:
        return _usage_error(prog, str(error))
    seed = args.seed if args.seed is not None else 0
    if args.count > 1:
        return _supervise_children(argv, ids, seed)
    from actor.environments import SimEnvironment

    if args.nice:
        os.nice(args.nice)
    sys.setswitchinterval(0.001)  # the courier thread gets its turn beside a busy loop
    actor = ids[0]
    env = SimEnvironment(dynamics, args.wheels, TaskSettings(), args.sim, seed=seed)
    settings = LoopSettings(pace=args.pace, episodes_per_snapshot=args.episodes_per_snapshot, block_when_full=True)
    log.info("%s: %d wheel(s) in %s, pace %s", actor, args.wheels, description, args.pace)
    return _run_actor(args, actor, args.sim, env, settings, seed, courier_in_thread=True)


def _make_dynamics(args: argparse.Namespace):
    if args.sim == "knn":
        from protocol.golfcart import DataError
        from simulator.knn import KnnDynamics

        try:
            dynamics = KnnDynamics.from_files(args.data)
        except DataError as error:
            raise ValueError(f"--sim knn: {error}") from None
        return dynamics, f"the 1-NN simulator over {len(dynamics)} recorded transitions"
    from simulator.plant import ParamsError, PlantDynamics, load_params

    try:
        params = load_params(args.params)
    except ParamsError as error:
        raise ValueError(f"--params: {error}") from None
    return PlantDynamics(params, n=args.wheels, seed=args.seed), "the physics plant"


def _supervise_children(argv: list[str], ids: list[str], seed: int) -> int:
    """Start one single sim actor process per id; stop them all on a signal."""
    children = []
    for index, actor in enumerate(ids):  # later options win: each child gets its own id and seed
        command = [sys.executable, "-m", "deploy.cli", "sim-actor", *argv, "--count", "1", "--id", actor,
                   "--seed", str(seed + index)]
        children.append(subprocess.Popen(command))
    stop = _stop_flag(None)
    while not stop.is_set() and any(child.poll() is None for child in children):
        time.sleep(0.2)
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    codes = [child.wait() for child in children]
    return max(codes) if any(codes) else 0


def _host() -> str:
    name = "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())[:32]
    return name or "host"


# --- the hardware actor ---------------------------------------------------------------------------

def actor_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcmotor actor", description="the hardware actor: drive the cart over its "
                                     "serial port at the Arduino's 50 Hz and send every transition to the learner")
    parser.add_argument("--port", required=True, help="serial device speaking the firmware's protocol (an Arduino, or "
                                                      "the path 'dcmotor virtual-cart' prints)")
    parser.add_argument("--id", default="cart-0", help="actor id, cart-... (default cart-0)")
    parser.add_argument("--priority", type=int, default=DEFAULT_PRIORITY, help="SCHED_FIFO priority of the loop (0: none)")
    _common_options(parser)
    return parser


def actor_main(argv: list[str]) -> int:
    parser = actor_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    _log_off_the_loop(args.log_level, "%(asctime)s actor %(levelname)s %(message)s")
    try:
        check_actor(args.id)
        if not args.id.startswith("cart-"):
            raise ValueError(f"--id {args.id!r}: a hardware actor's id starts with 'cart-'")
        transport.config_from_options(args)
        _check_verify_key(args)
    except (ValueError, transport.TransportError) as error:
        return _usage_error(prog, str(error))
    if not Path(args.port).exists():
        return _usage_error(prog, f"--port {args.port}: no such serial device")
    from actor.driver import SerialCart
    from actor.environments import CartEnvironment

    env = CartEnvironment(SerialCart(args.port), TaskSettings())
    settings = LoopSettings(pace="free", block_when_full=False)
    try:
        return _run_actor(args, args.id, "cart", env, settings, args.seed, courier_in_thread=False)
    finally:
        env.stop()


# --- both -----------------------------------------------------------------------------------------

def _run_actor(args: argparse.Namespace, actor: str, simulator: str, env, settings: LoopSettings,
               seed: int | None, courier_in_thread: bool) -> int:
    from actor.courier import CourierIdentity, CourierLaunch, preset

    state_dir = Path(args.state_dir) if args.state_dir else default_state_dir(args.run, actor)
    identity = CourierIdentity(args.run, actor, simulator, state_dir, args.verify_key)
    gathers = settings.pace != "realtime" and simulator != "cart"
    network = transport.NetworkOptions.from_args(args)
    courier_settings = CourierLaunch(identity, dataclasses.replace(preset(actor, gathers), drain_seconds=args.drain_seconds),
                                     network.zenoh_config, network.connect, network.listen, args.rerun_save,
                                     args.rerun_connect)
    stop = _stop_flag(args.seconds)
    if courier_in_thread:
        block = SharedBlock(RING_ROWS)
    else:
        shm = Path("/dev/shm") if Path("/dev/shm").is_dir() else Path(tempfile.gettempdir())
        block = SharedBlock(RING_ROWS, shm / f"dcmotor-{args.run}-{actor}-{os.getpid()}.ring")
    block.header[LOOP_PID] = os.getpid()
    courier = CourierThread(block, courier_settings, stop) if courier_in_thread else CourierProcess(block, courier_settings)
    loop = ActorLoop(env, block, TaskSettings(), settings, seed=seed)
    if not courier_in_thread:
        from actor.driver import CartError

        loop.on_episode_boundary = courier.revive
        sys.setswitchinterval(0.0005)  # should the log listener hold the GIL, the loop gets it back fast
        if args.priority > 0:
            log.info("control loop: %s", enter_realtime(args.priority))
        freeze_gc()
        try:  # last: from here on every 20 ms status must be answered
            env.connect()
        except CartError as error:
            stop.set()
            block.header[STOPPED] = 1
            courier.join()
            block.unlink()
            return _usage_error("dcmotor actor", f"--port {args.port}: {error}")
    try:
        loop.run(stop.is_set, args.episodes)
    finally:
        block.header[STOPPED] = 1
        stop.set()
        courier.join()
        block.unlink()
    log.info("%s: %d episodes, %d refused snapshots", actor, loop.episodes_done, loop.refused)
    return 1 if getattr(courier, "failed", False) else 0


class CourierThread:
    """A sim actor's courier, a thread of the actor's process; if it fails, the actor stops
    (with status 1, so that whoever started it can start it again: the journal keeps its data)."""

    def __init__(self, block: SharedBlock, settings, stop: threading.Event):
        from actor.courier import run_courier

        self.failed = False

        def run() -> None:
            try:
                run_courier(block, settings, stop.is_set)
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

    def __init__(self, block: SharedBlock, settings):
        self.command = [sys.executable, "-m", "actor.courier", str(block.path), str(block.capacity), settings.encode()]
        self.process = subprocess.Popen(self.command)

    def revive(self) -> None:
        """Between episodes: a courier that died is started again (the ring kept its rows)."""
        if self.process.poll() is not None:
            log.error("the courier exited with status %s; starting it again", self.process.returncode)
            self.process = subprocess.Popen(self.command)

    def join(self) -> None:
        try:
            self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
