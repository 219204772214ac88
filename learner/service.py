"""``dcmotor learner``: refit NFQ continuously on every actor's transitions, publish a snapshot
after every iteration.

Two threads. The *ingest* thread takes transition batches from every actor of the run,
validates them, drops what it holds already (by actor and sequence number), appends the rest
to the dataset on disk, makes it durable every ``commit_interval_s``, then acknowledges it and
hands it to the fit. The *fit* thread (the main one) adds what was handed over to the NFQ
learner (``learner.nfq.NFQ``, the same object ``dcmotor train`` drives) and runs iteration
after iteration on everything so far, as fast as the machine allows, publishing a weight
snapshot after each; it checkpoints every ``checkpoint_every_s``.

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
import os
import socket
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch
import zenoh

from learner.checkpoint import Checkpoint, CheckpointError, VersionCounter
from learner.nfq import NFQ, NFQSettings, from_network
from learner.store import DatasetStore
from protocol import telemetry, transport, wire
from protocol.keys import RunKeys, actor_source
from protocol.task import TaskSettings

log = logging.getLogger("dcmotor.learner")

RECORDED, FIRST_ACTOR_SOURCE = 1, 2
"""Source indices: 0 hint rows, 1 recorded golf-cart data, then one per actor."""


@dataclass(frozen=True)
class LearnerSettings:
    """The learner process; ``nfq`` is the algorithm, the rest how it is fed and kept."""

    nfq: NFQSettings = field(default_factory=NFQSettings)
    """NFQ settings; ``episodes`` is the horizon of the schedules, counted in episodes received."""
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
    min_iteration_s: float = 0.01
    """Iterations start at most this often: on a few hundred rows an iteration takes well under
    a millisecond, and no actor can use more than one snapshot per 20 ms step."""

    def __post_init__(self) -> None:
        if not self.sim_weight > 0 or self.sim_weight_halflife < 0 or self.sim_window < 0:
            raise ValueError("sim_weight must be > 0, sim_weight_halflife and sim_window >= 0")


class Latencies:
    """Recent latencies in ms, for percentiles in the status."""

    def __init__(self, size: int = 20_000):
        self.values: deque[float] = deque(maxlen=size)

    def extend(self, values) -> None:
        self.values.extend(float(v) for v in values)

    def summary(self, name: str) -> dict[str, float]:
        if not self.values:
            return {}
        array = np.fromiter(self.values, float)
        return {f"{name}_p50_ms": float(np.percentile(array, 50)), f"{name}_p99_ms": float(np.percentile(array, 99)),
                f"{name}_max_ms": float(array.max())}


class LearnerService:
    """The learner process's work; ``run()`` until told to stop."""

    def __init__(self, settings: LearnerSettings, session: zenoh.Session, run: str, state_dir: str | os.PathLike,
                 recorded=None, telemetry_sink: telemetry.Telemetry | None = None, task: TaskSettings = TaskSettings()):
        self.settings, self.session, self.task = settings, session, task
        self.keys = RunKeys(run)
        self.id = f"learner-{socket.gethostname()[:32]}-{os.getpid()}"
        self.state_dir = Path(state_dir)
        self.telemetry = telemetry_sink or telemetry.Telemetry(run)
        self.nfq = NFQ([settings.nfq], task, capacity=100_000)
        self.store = DatasetStore(self.state_dir)
        self.versions = VersionCounter(self.state_dir / "versions.json")
        self.rejections = wire.Rejections("learner")
        self.sources: dict[str, int] = {}
        self.source_kind: dict[int, str] = {RECORDED: "real"}
        self.rows_by_actor: dict[str, int] = {}
        self.real_rows = 0
        self.version = 0
        self.last_report = None
        self.iteration_s = 0.0
        self.transition_latency = Latencies()
        self.snapshot_latency = Latencies()
        self._published_at: dict[int, float] = {}
        self._first_use: dict[str, int] = {}
        self._staged: list[wire.Transitions] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._latest_payload: bytes | None = None
        self._restore(recorded)
        self._declare()
        self._ingest = threading.Thread(target=self._ingest_loop, name="ingest", daemon=True)

    # -- start-up --------------------------------------------------------------------------

    def _restore(self, recorded) -> None:
        if recorded is not None:
            self._feed_recorded(recorded)
        replayed = 0
        for batch in self.store.replay():
            self._feed(batch)
            replayed += batch.count
        if self.store.cut_bytes:
            log.warning("the dataset's last %d bytes were torn or corrupt and were cut off", self.store.cut_bytes)
        checkpoint = Checkpoint.load(self.state_dir / "checkpoint.npz")
        if checkpoint is not None:
            if checkpoint.flat.shape != tuple(self.nfq.net.flat.shape):
                raise CheckpointError(f"{self.state_dir / 'checkpoint.npz'}: network of {checkpoint.flat.shape[1]} "
                                      f"parameters, these settings make {self.nfq.net.flat.shape[1]}")
            self.nfq.net.flat.copy_(torch.from_numpy(checkpoint.flat))
            self.nfq.optimizer.steps.copy_(torch.from_numpy(checkpoint.rprop_steps))
            self.nfq.optimizer.previous.copy_(torch.from_numpy(checkpoint.rprop_previous))
            self.nfq.iterations = checkpoint.iteration
            self.nfq._episodes_at_fit[:] = self.nfq.episodes  # resets due before the crash were done
        log.info("resumed: %d stored transitions from %d actors, iteration %d, versions from %d", replayed,
                 len(self.store.held), self.nfq.iterations, self.versions.last + 1)

    def _feed_recorded(self, recorded) -> None:
        terminal = recorded.failed.astype(bool)
        self.nfq.add_transitions(0, recorded.states, recorded.action, recorded.cost, recorded.next_states, terminal,
                                 source=RECORDED)
        self.real_rows += len(recorded)
        self.rows_by_actor["recorded"] = len(recorded)

    def _declare(self) -> None:
        keys, session = self.keys, self.session
        self._sub_transitions = session.declare_subscriber(keys.transitions(), zenoh.handlers.FifoChannel(4096))
        self._sub_episodes = session.declare_subscriber(keys.episodes(), zenoh.handlers.FifoChannel(4096))
        drop = zenoh.CongestionControl.DROP
        self._pub_snapshot = session.declare_publisher(keys.snapshot, congestion_control=drop)
        self._pub_status = session.declare_publisher(keys.learner_status, congestion_control=drop)
        self._queryable = session.declare_queryable(keys.snapshot, self._answer_query)
        self._token = session.liveliness().declare_token(keys.alive_learner)

    def _answer_query(self, query: zenoh.Query) -> None:
        payload = self._latest_payload
        if payload is not None:
            query.reply(self.keys.snapshot, payload)

    # -- ingest thread ---------------------------------------------------------------------

    def _ingest_loop(self) -> None:
        s = self.settings
        dirty: set[str] = set()
        fresh: list[wire.Transitions] = []
        last_commit = last_ack_all = time.monotonic()
        while not self._stop.is_set():
            got = 0
            while got < 512:
                sample = self._sub_transitions.try_recv()
                if sample is None:
                    break
                got += 1
                batch = self._accept(sample, dirty)
                if batch is not None:
                    fresh.append(batch)
            while self._sub_episodes.try_recv() is not None:
                pass  # episode summaries are for watchers (dcmotor up, Rerun); the rows carry the ends
            now = time.monotonic()
            if dirty and (now - last_commit >= s.commit_interval_s or got == 0):
                self.store.commit()
                committed = time.monotonic()
                for batch in fresh:
                    self.transition_latency.extend((committed - batch["t_monotonic"]) * 1e3)
                with self._lock:
                    self._staged.extend(fresh)
                for actor in dirty:
                    self._ack(actor)
                dirty.clear()
                fresh = []
                last_commit = now
            if now - last_ack_all >= s.ack_every_s:
                for actor in list(self.store.held):
                    self._ack(actor)
                last_ack_all = now
            if got == 0:
                time.sleep(0.002)

    def _accept(self, sample: zenoh.Sample, dirty: set[str]) -> wire.Transitions | None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        batch = self.rejections.decode(payload, key, expect="transitions")
        if batch is None:
            return None
        if self.keys.actor_of(key) != batch.actor:
            self.rejections.note(wire.InvalidFieldError(f"batch of actor '{batch.actor}' on another actor's key"), key)
            return None
        dirty.add(batch.actor)
        return self.store.add(batch, payload)

    def _ack(self, actor: str) -> None:
        try:
            self.session.put(self.keys.ack(actor), wire.encode(self.store.ack(actor, self.id)),
                             congestion_control=zenoh.CongestionControl.DROP)
        except zenoh.ZError as error:
            log.warning("ack to %s failed (it will be repeated): %s", actor, error)

    # -- fit thread ------------------------------------------------------------------------

    def _feed(self, batch: wire.Transitions) -> None:
        actor = batch.actor
        source = self.sources.get(actor)
        if source is None:
            source = self.sources[actor] = FIRST_ACTOR_SOURCE + len(self.sources)
            self.source_kind[source] = actor_source(actor)
        end = batch["end"]
        self.nfq.add_transitions(0, batch["state"][:, :3], batch["action"], batch["cost"], batch["next_state"][:, :3],
                                 end == wire.END_CODES["forbidden"], source=source)
        self.nfq.end_episodes(0, int(np.isin(end, (wire.END_CODES["forbidden"], wire.END_CODES["time_limit"])).sum()))
        self.rows_by_actor[actor] = self.rows_by_actor.get(actor, 0) + batch.count
        if self.source_kind[source] == "real":
            self.real_rows += batch.count
        self._note_first_use(actor, batch)

    def _note_first_use(self, actor: str, batch: wire.Transitions) -> None:
        versions = batch["policy_version"]
        newest = int(versions.max())
        if newest <= self._first_use.get(actor, 0):
            return
        row = int(np.argmax(versions == newest))
        published = self._published_at.get(newest)
        if published is not None:
            self.snapshot_latency.extend([(batch["t_monotonic"][row] - published) * 1e3])
        self._first_use[actor] = newest

    def _take_staged(self) -> None:
        with self._lock:
            staged, self._staged = self._staged, []
        for batch in staged:
            self._feed(batch)

    def _fit_weights(self) -> None:
        s, patterns = self.settings, self.nfq.patterns
        sims = torch.tensor([i for i, kind in self.source_kind.items() if kind == "sim"], dtype=torch.long)
        if s.sim_window and len(sims) and patterns.source_rows(0, sims) > 1.2 * s.sim_window:
            dropped = patterns.evict(0, sims, s.sim_window)
            log.debug("fit window: dropped %d old simulated rows", dropped)
        sim_weight = s.sim_weight * (0.5 ** (self.real_rows / s.sim_weight_halflife) if s.sim_weight_halflife else 1.0)
        weights = torch.ones(FIRST_ACTOR_SOURCE + len(self.sources))
        for index, kind in self.source_kind.items():
            if kind == "sim":
                weights[index] = sim_weight
        self.nfq.source_weights = None if bool((weights == 1).all()) else weights

    def iterate(self) -> bool:
        """Take new rows, one NFQ iteration, publish its snapshot; False when there is no data yet."""
        self._take_staged()
        if self.nfq.patterns.rows[0] == 0:
            return False
        self._fit_weights()
        began = time.perf_counter()
        self.last_report = self.nfq.iterate()
        self.iteration_s = time.perf_counter() - began
        self._publish()
        return True

    def snapshot(self) -> wire.Snapshot:
        nfq, s = self.nfq, self.settings.nfq
        rule = "gaussian" if s.starts.startswith("gaussian_") else "uniform"
        width = float(s.starts.split("_", 1)[1]) if rule == "gaussian" else nfq.start_limit(0)
        return wire.Snapshot(self.id, max(self.version, 1), nfq.iterations, self.store.rows, nfq.layers(0), ("pos", "vel", "voltage"),
                             tuple(float(v) for v in nfq.scale[0]), s.value_transform,
                             wire.Directions(nfq.epsilon(0), rule, min(width, 1.0)))

    def _publish(self) -> None:
        snapshot = self.snapshot()
        try:
            payload = wire.encode(snapshot)
        except wire.WireError as error:  # e.g. a fit gone to NaN: actors keep the last good one
            log.error("snapshot not published: %s", error)
            return
        self.version = self.versions.next()
        payload = wire.encode(replace(snapshot, version=self.version))
        self._published_at[self.version] = time.monotonic()
        if len(self._published_at) > 10_000:
            for old in sorted(self._published_at)[:5_000]:
                del self._published_at[old]
        self._latest_payload = payload
        try:
            self._pub_snapshot.put(payload)
        except zenoh.ZError as error:
            log.warning("snapshot %d not published: %s", self.version, error)

    def checkpoint(self) -> None:
        nfq = self.nfq
        Checkpoint(nfq.net.flat.numpy().copy(), nfq.optimizer.steps.numpy().copy(), nfq.optimizer.previous.numpy().copy(),
                   nfq.iterations, int(nfq.episodes[0]), self.version, nfq.settings[0].parameters
                   ).save(self.state_dir / "checkpoint.npz")

    def status_values(self) -> dict[str, float]:
        report = self.last_report
        values = {"iteration": self.nfq.iterations, "version": self.version, "stored_rows": self.store.rows,
                  "fit_rows": int(self.nfq.patterns.rows[0]), "episodes": int(self.nfq.episodes[0]),
                  "duplicates": self.store.duplicates, "refused_messages": self.rejections.total,
                  "iteration_s": self.iteration_s, "epsilon": self.nfq.epsilon(0), "real_rows": self.real_rows,
                  "loss": float(report.loss[0]) if report is not None else float("nan"),
                  "epochs": int(report.epochs[0]) if report is not None else 0}
        values = {k: v for k, v in values.items() if np.isfinite(v)}
        for actor, held in list(self.store.held.items())[:100]:
            values[f"upto/{actor}"] = held.upto
            values[f"held/{actor}"] = held.count
        values.update(self.transition_latency.summary("transition_latency"))
        values.update(self.snapshot_latency.summary("snapshot_latency"))
        return values

    def _publish_status(self) -> None:
        try:
            self._pub_status.put(wire.encode(wire.Status("learner", self.id, self.status_values())))
        except zenoh.ZError as error:
            log.warning("status not published: %s", error)

    def _log_telemetry(self, maps: bool) -> None:
        t = self.telemetry
        if not t.enabled or self.last_report is None:
            return
        when = {"iteration": self.nfq.iterations, "wall": time.time()}
        t.scalar("learner/loss", float(self.last_report.loss[0]), **when)
        t.scalar("learner/epochs", int(self.last_report.epochs[0]), **when)
        t.scalar("learner/iteration_s", self.iteration_s, **when)
        t.scalar("learner/snapshot_version", self.version, **when)
        for actor, rows in self.rows_by_actor.items():
            t.scalar(f"learner/rows/{actor}", rows, **when)
        if maps:
            q, greedy = q_maps(self.nfq)
            t.image("learner/q_function", q, **when)
            t.image("learner/greedy_policy", greedy, **when)

    def run(self, should_stop) -> None:
        s = self.settings
        self._ingest.start()
        last_checkpoint = last_status = last_map = time.monotonic()
        try:
            while not should_stop():
                began = time.monotonic()
                if not self.iterate():
                    time.sleep(0.02)
                rest = s.min_iteration_s - (time.monotonic() - began)
                if rest > 0:
                    time.sleep(rest)
                now = time.monotonic()
                if now - last_status >= s.status_every_s:
                    self._publish_status()
                    self._log_telemetry(maps=now - last_map >= s.map_every_s)
                    last_map = now if now - last_map >= s.map_every_s else last_map
                    last_status = now
                if now - last_checkpoint >= s.checkpoint_every_s and self.nfq.iterations:
                    self.checkpoint()
                    last_checkpoint = now
        finally:
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self._ingest.is_alive():
            self._ingest.join(timeout=5)
        if self.nfq.iterations:
            self.checkpoint()
        self.store.close()
        self._publish_status()
        self.telemetry.close()
        for entity in (self._token, self._queryable, self._pub_status, self._pub_snapshot, self._sub_episodes,
                       self._sub_transitions):
            try:
                entity.undeclare()
            except zenoh.ZError:
                pass


def q_maps(nfq: NFQ, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """RGB images over position (columns, -0.7..0.7) x velocity (rows, +0.04 top): the cost-to-go
    min_a Q (dark = near the goal) and the greedy action (blue: down, orange: up), voltage 0."""
    import matplotlib

    pos = np.linspace(-0.7, 0.7, size)
    vel = np.linspace(0.04, -0.04, size)
    grid = np.stack(np.meshgrid(pos, vel), axis=-1).reshape(-1, 2)
    states = np.column_stack([grid, np.zeros(len(grid))])
    outputs = nfq.policy().q_values(states[None])[0]
    q = from_network(torch.from_numpy(outputs.min(axis=1).astype(np.float32)), nfq.settings[0].value_transform).numpy()
    q_image = matplotlib.colormaps["viridis"](np.clip(q, 0, 1).reshape(size, size))[..., :3]
    greedy = (outputs[:, 1] < outputs[:, 0]).reshape(size, size)
    colours = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05]])
    return (q_image * 255).astype(np.uint8), (colours[greedy.astype(int)] * 255).astype(np.uint8)


# --- the command ----------------------------------------------------------------------------------

def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dcmotor learner", description="refit NFQ continuously on every actor's "
                                     "transitions and publish a weight snapshot after every iteration")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="dataset, checkpoint and version reservation (default ~/.local/state/dcmotor-rl/<run>/learner); "
                             "a restart with the same directory resumes")
    parser.add_argument("--data", nargs="+", metavar="NPZ", help="recorded golf-cart sessions to learn from before any actor comes")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings fields, e.g. gamma=0.98")
    parser.add_argument("--sim-weight", type=float, default=1.0, help="weight of a simulated row against a real one")
    parser.add_argument("--sim-weight-halflife", type=int, default=0, metavar="ROWS",
                        help="real transitions after which simulated rows weigh half as much again (default: never)")
    parser.add_argument("--sim-window", type=int, default=200_000, metavar="ROWS",
                        help="distinct simulated rows kept in the fit, newest first (0: all)")
    parser.add_argument("--seconds", type=float, help="stop after this long")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser, listens_by_default=True)
    telemetry.add_options(parser)
    return parser


def main(argv: list[str]) -> int:
    import signal

    from learner.commands import parse_overrides
    from protocol.golfcart import DataError, load_transitions

    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    logging.basicConfig(level=args.log_level, format="%(asctime)s learner %(levelname)s %(message)s")
    try:
        if args.threads < 1:
            raise ValueError(f"--threads must be >= 1, got {args.threads}")
        settings = LearnerSettings(parse_overrides(args.set, NFQSettings()), args.sim_weight, args.sim_weight_halflife,
                                   args.sim_window)
        config = transport.config_from_options(args, listens_by_default=True)
        recorded = load_transitions(args.data) if args.data else None
    except (ValueError, DataError, transport.TransportError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    sys.setswitchinterval(0.001)  # the ingest thread (acks) gets the GIL within 1 ms of the fit's Python work
    state_dir = Path(args.state_dir) if args.state_dir else (
        Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "dcmotor-rl" / args.run / "learner")
    stop = threading.Event()
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda *_: stop.set())
    if args.seconds is not None:
        timer = threading.Timer(args.seconds, stop.set)
        timer.daemon = True
        timer.start()
    sink = telemetry.Telemetry(args.run, args.rerun_save, args.rerun_connect, blueprint=telemetry.blueprint())
    try:
        with transport.open_session(config, "learner session") as session:
            service = LearnerService(settings, session, args.run, state_dir, recorded, sink)
            log.info("learner %s on run '%s', state in %s", service.id, args.run, state_dir)
            service.run(stop.is_set)
    except (transport.TransportError, CheckpointError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    return 0
