"""``dcmotor learner``: refit NFQ continuously on every actor's transitions, publish a snapshot
after every iteration.

Two processes. This one holds the Zenoh session: its intake (``learner.service.ingest``) takes
transition batches from every actor of the run, validates them, drops what it holds already (by
actor and sequence number), appends the rest to the dataset on disk, makes it durable in group
commits and only then acknowledges it; it publishes the snapshots, answers queries for the
newest, and sends the heartbeat. The fit (``learner.service.trainer``, a process of its own, so that its
Python work never holds up the intake) follows the dataset on disk, adds new rows to the NFQ
learner (``learner.core.nfq.NFQ``, the same object ``dcmotor train`` drives), runs iteration after
iteration on everything so far, as fast as the machine allows, and hands over a snapshot after
each; it checkpoints every ``checkpoint_every_s``.

How it stays current when simulators outrun the cart: a simulator's fresh rows are worth
less than the cart's, and free-running ones would grow a full-batch fit without bound (4 of
them at ~13k steps/s make ~31M rows in 10 minutes). So (1) sim actors pace themselves by
default, one episode per wheel per snapshot version (``actor.loop``), which keeps their data
close to the current policy; (2) the fit keeps every real row but only the ``sim_window``
most recently seen distinct simulated rows (older ones stay on disk, out of the fit), which
bounds an iteration's cost whatever the actors do; (3) simulated rows can weigh less
(``sim_weight``), and less again as real rows accumulate (``sim_weight_halflife``).
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing
import os
import socket
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from learner.core.nfq import NFQSettings
from learner.core.settings import PRESETS
from learner.service.checkpoint import CheckpointError
from learner.service.ingest import Ingest
from learner.service.store import DatasetStore
from learner.service.trainer import TrainerConfig, run_trainer
from protocol import telemetry, transport, wire
from protocol.keys import RunKeys
from protocol.signing import SnapshotSigner

log = logging.getLogger("dcmotor.learner")

@dataclass(frozen=True)
class LearnerSettings:
    """The learner process; ``nfq`` is the algorithm, the rest how it is fed and kept."""

    nfq: NFQSettings = field(default_factory=NFQSettings.tuned)
    """NFQ settings (default: the tuned preset); ``episodes`` is the horizon of the schedules,
    counted in episodes received."""
    sim_weight: float = 1.0
    """Weight of a simulated row relative to a real one."""
    sim_weight_halflife: int = 0
    """Real transitions after which simulated rows weigh half as much again (0: never)."""
    sim_window: int = 200_000
    """Distinct simulated rows kept in the fit, the most recently seen (0: all)."""
    commit_interval_s: float = 0.02
    """Group commit: the dataset is fsynced (then acknowledged) this often."""
    ack_every_s: float = 1.0
    """Every actor heard from is told what is stored this often, even with nothing new."""
    checkpoint_every_s: float = 10.0
    status_every_s: float = 1.0
    map_every_s: float = 5.0
    """How often the Q function and greedy policy images go to Rerun."""
    latency_window_s: float = 30.0
    """The status reports latencies over this last stretch of time."""
    min_iteration_s: float = 0.01
    """Iterations start at most this often: on a few hundred rows an iteration takes well under
    a millisecond, and no actor can use more than one snapshot per 20 ms step."""

    def __post_init__(self) -> None:
        if not self.sim_weight > 0 or self.sim_weight_halflife < 0 or self.sim_window < 0:
            raise ValueError("sim_weight must be > 0, sim_weight_halflife and sim_window >= 0")


class LearnerService:
    """The learner process: intake, the fit process, publishing; ``run()`` until told to stop."""

    def __init__(self, settings: LearnerSettings, session: zenoh.Session, run: str, state_dir: str | os.PathLike,
                 data: list[str] | None = None, rerun_save: str | None = None, rerun_connect: str | None = None,
                 threads: int = 1, signing_key: str | None = None):
        self.settings, self.session = settings, session
        self.keys = RunKeys(run)
        self.id = f"learner-{socket.gethostname()[:32]}-{os.getpid()}"
        self.state_dir = Path(state_dir)
        self.store = DatasetStore(self.state_dir)
        replayed = sum(batch.count for batch in self.store.replay())
        if self.store.cut_bytes:
            log.warning("the dataset's last %d bytes were torn or corrupt and were cut off", self.store.cut_bytes)
        log.info("resumed: %d stored transitions from %d actors", replayed, len(self.store.held))
        self.config = TrainerConfig(settings, run, str(self.state_dir), self.id, tuple(data) if data else None,
                                    rerun_save, rerun_connect, threads, signing_key)
        self.trainer_figures: dict[str, float] = {}
        self._latest_payload: bytes | None = None
        self._trainer_starts = 0
        self._trainer_deaths: list[float] = []
        self._pipe = self._trainer = None
        # intake first: actors' rows are stored and acknowledged while the fit process replays the dataset
        self.ingest = Ingest(session, self.keys, self.store, self.id, settings.commit_interval_s, settings.ack_every_s,
                             settings.latency_window_s)
        drop = zenoh.CongestionControl.DROP
        self._pub_snapshot = session.declare_publisher(self.keys.snapshot, congestion_control=drop,
                                                       priority=zenoh.Priority.INTERACTIVE_HIGH)  # ahead of bulk data
        self._pub_status = session.declare_publisher(self.keys.learner_status, congestion_control=drop)
        self._queryable = session.declare_queryable(self.keys.snapshot, self._answer_query)
        self._token = session.liveliness().declare_token(self.keys.alive_learner)
        self.ingest.start()
        try:
            self._start_trainer()
        except BaseException:
            self._close_intake()
            raise

    def _start_trainer(self) -> None:
        """Spawn the fit process and wait for it to say it is ready (or why it is not)."""
        context = multiprocessing.get_context("spawn")
        self._pipe, child_end = context.Pipe()
        self._trainer = context.Process(target=run_trainer, args=(child_end, self.config), name="learner-fit", daemon=True)
        self._trainer.start()
        child_end.close()
        self._trainer_starts += 1
        kind, detail = self._pipe.recv() if self._pipe.poll(300) else ("failed", "the fit process did not start in 300 s")
        if kind == "failed":
            self._trainer.join(timeout=5)
            raise CheckpointError(detail)
        self.trainer_figures = detail

    def _answer_query(self, query: zenoh.Query) -> None:
        payload = self._latest_payload
        if payload is not None:
            query.reply(self.keys.snapshot, payload)

    def _take_from_trainer(self, timeout_s: float) -> None:
        """Publish every snapshot the fit handed over (in order), keep its latest figures."""
        while self._pipe.poll(timeout_s):
            timeout_s = 0
            try:
                kind, detail = self._pipe.recv()
            except (EOFError, OSError):
                return
            if kind == "snapshot":
                self._latest_payload = detail
                try:
                    self._pub_snapshot.put(detail)
                except zenoh.ZError as error:
                    log.warning("snapshot not published: %s", error)
            elif kind == "figures":
                self.trainer_figures = detail

    def status_values(self) -> dict[str, float]:
        values = {"stored_rows": self.store.rows, "fit_restarts": self._trainer_starts - 1, **self.trainer_figures}
        for actor, held in list(self.store.held.items())[:100]:
            values[f"upto/{actor}"] = held.upto
            values[f"held/{actor}"] = held.count
        values.update(self.ingest.figures())
        return values

    def _publish_status(self) -> None:
        try:
            self._pub_status.put(wire.encode(wire.Status("learner", self.id, self.status_values())))
        except (zenoh.ZError, wire.WireError) as error:
            log.warning("status not published: %s", error)

    def run(self, should_stop) -> None:
        last_status = time.monotonic()
        try:
            while not should_stop():
                self._take_from_trainer(0.05)
                if not self._trainer.is_alive():
                    log.error("the fit process exited (status %s); starting it again", self._trainer.exitcode)
                    recent = [t for t in self._trainer_deaths if t > time.monotonic() - 300] + [time.monotonic()]
                    self._trainer_deaths = recent
                    if len(recent) > 5:
                        raise RuntimeError("the fit process failed 6 times in 5 minutes; see the log above")
                    self._start_trainer()
                if time.monotonic() - last_status >= self.settings.status_every_s:
                    self._publish_status()
                    last_status = time.monotonic()
        finally:
            self.close()

    def close(self) -> None:
        try:
            self._pipe.send("stop")
        except (BrokenPipeError, OSError):
            pass
        deadline = time.monotonic() + 30
        while self._trainer.is_alive() and time.monotonic() < deadline:
            self._take_from_trainer(0.1)
        if self._trainer.is_alive():
            self._trainer.kill()
        self._close_intake()

    def _close_intake(self) -> None:
        self.ingest.stop()
        self.store.close()
        self._publish_status()
        for entity in (self._token, self._queryable, self._pub_status, self._pub_snapshot):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


# --- the command ----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcmotor learner", description="refit NFQ continuously on every actor's "
                                     "transitions and publish a weight snapshot after every iteration")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="dataset, checkpoint and version reservation (default ~/.local/state/dcmotor-rl/<run>/learner); "
                             "a restart with the same directory resumes")
    parser.add_argument("--data", nargs="+", metavar="NPZ", help="recorded golf-cart sessions to learn from before any actor comes")
    parser.add_argument("--preset", choices=PRESETS, default="tuned", help="NFQ settings to start from (default tuned)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings fields, e.g. gamma=0.98")
    parser.add_argument("--sim-weight", type=float, default=1.0, help="weight of a simulated row against a real one")
    parser.add_argument("--sim-weight-halflife", type=int, default=0, metavar="ROWS",
                        help="real transitions after which simulated rows weigh half as much again (default: never)")
    parser.add_argument("--sim-window", type=int, default=200_000, metavar="ROWS",
                        help="distinct simulated rows kept in the fit, newest first (0: all)")
    parser.add_argument("--signing-key", metavar="FILE", help="sign every snapshot with this Ed25519 key (dcmotor keys: "
                                                            "snapshot-signing.key); actors with --verify-key need it")
    parser.add_argument("--seconds", type=float, help="stop after this long")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser, listens_by_default=True)
    telemetry.add_options(parser)
    return parser


def main(argv: list[str]) -> int:
    import signal

    from learner.commands.train import parse_overrides
    from protocol.golfcart import DataError, load_transitions, session_files

    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    logging.basicConfig(level=args.log_level, format="%(asctime)s learner %(levelname)s %(message)s")
    try:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        settings = LearnerSettings(parse_overrides(args.set, NFQSettings.preset(args.preset)), args.sim_weight,
                                   args.sim_weight_halflife, args.sim_window)
        config = transport.config_from_options(args, listens_by_default=True)
        data = [str(p) for p in session_files(args.data)] if args.data else None
        if data:
            load_transitions(data)  # refused here, with the file named, rather than in the fit process
        if args.signing_key:
            SnapshotSigner(args.signing_key, args.run)
    except (ValueError, DataError, transport.TransportError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.001)  # the receiver and the committer take turns quickly
    state_dir = Path(args.state_dir) if args.state_dir else (
        Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "dcmotor-rl" / args.run / "learner")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    if args.seconds is not None:
        timer = threading.Timer(args.seconds, stop.set)
        timer.daemon = True
        timer.start()
    try:
        with transport.open_session(config, "learner session") as session:
            service = LearnerService(settings, session, args.run, state_dir, data, args.rerun_save, args.rerun_connect,
                                     args.threads, args.signing_key)
            log.info("learner %s on run '%s', state in %s", service.id, args.run, state_dir)
            service.run(stop.is_set)
    except (transport.TransportError, CheckpointError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 1
    return 0
