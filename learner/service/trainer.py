"""The learner's fit, a process of its own: it follows the dataset on disk and refits NFQ.

It never touches the network: the learner process (``learner.service.process``) receives, stores and
acknowledges transitions and publishes what this process hands it over a pipe (a snapshot
after every iteration, and figures). Kept apart because the fit is CPU-bound Python glue around
the fit kernel: in one process with the intake it held the GIL, and batches waited in the
receive queue for hundreds of milliseconds on a loaded machine.

Every row it reads keeps its source (the actor, real or simulated); the fit keeps every real
row and the ``sim_window`` most recently seen distinct simulated rows, weighted by
``sim_weight`` (see ``learner.service.process``). It checkpoints the network every
``checkpoint_every_s`` and reserves snapshot versions on disk before using them, so after a
kill it resumes where it was with versions that keep increasing.
"""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from pathlib import Path

import numpy as np
import torch

from learner.core.loop import member_seed
from learner.core.nfq import NFQ
from learner.core.schedules import epsilon, start_limit
from learner.core.settings import from_network
from learner.service.checkpoint import Checkpoint, CheckpointError, VersionCounter
from learner.service.choosing import Chooser
from learner.service.feed import Feed
from learner.service.modeller import model_params, read_model
from learner.service.settings import LearnerSettings
from protocol import telemetry, wire
from protocol.policy import QNetwork, Weights
from protocol.recordlog import RecordLog
from protocol.task import TaskSettings

log = logging.getLogger("dcmotor.learner")

FIT_NICENESS = 0
"""The fit weighs as much as the learner's intake, which shares its session's CPU (the cart's actor
runs apart, at real-time priority). At niceness 5 beside the flood of ``tests/bench/transport.py``
(8 sims, 85k rows/s) the intake took most of it and an iteration took 1.5 s of the wall clock; the
intake's latency did not move at 0 (the cart's transition p99 15.8 -> 16.7 ms)."""
REPLAY_CHUNK = 2000
"""Stored batches the replay at start-up adds at once (then the sim window is enforced)."""


@dataclass(frozen=True)
class TrainerConfig:
    """What the fit process is started with (it is spawned afresh, so everything is here)."""

    settings: LearnerSettings
    run: str
    state_dir: str
    learner_id: str
    data: tuple[str, ...] | None = None
    rerun_save: str | None = None
    rerun_connect: str | None = None
    threads: int = 1


class Trainer:
    """NFQ on everything stored so far, iteration after iteration, for a population of lanes."""

    def __init__(self, config: TrainerConfig, task: TaskSettings = TaskSettings()):
        self.config, self.task = config, task
        self.settings = config.settings
        self.state_dir = Path(config.state_dir)
        nfq = self.settings.nfq
        self.nfq = NFQ([nfq.replace(seed=member_seed(nfq.seed, m), population=1) for m in range(nfq.population)],
                       task, capacity=100_000)
        self.feed = Feed(self.nfq, self.settings)
        self.chooser = Chooser(self.nfq, self.settings.validate_every_s, task, self.settings.validate_every_iterations)
        self.model = None
        """The learner's model of the cart, which the population is validated in (``learner.service.modeller``;
        the prior plant until the modeller has made one); built at the first validation, off the start-up."""
        self.model_version = 0
        self._model_checked = 0.0
        self.versions = VersionCounter(self.state_dir / "versions.json")
        sink_blueprint = telemetry.blueprint() if (config.rerun_save or config.rerun_connect) else None
        self.telemetry = telemetry.Telemetry(config.run, config.rerun_save, config.rerun_connect, sink_blueprint)
        self.version = 0
        self.report = None
        self.iteration_s = 0.0
        self.validation_s = 0.0
        self.draw_rows = config.settings.nfq.fit_rows
        """Rows the next fit draws (``LearnerSettings.iteration_bound_s``); None: every row."""
        self._rate_mark = (time.monotonic(), 0)
        self.iterations_per_s = 0.0
        self.sim_rows_skipped = 0
        """Simulated rows that arrived while the fit could not take them in (``fit_intake_sim_rows``)."""
        self.drawn = {"real": 0, "sim": 0, "hint": 0}
        """Rows the last fit used, per kind (all of them, or its draw of ``fit_rows``)."""
        if config.data:
            from protocol.golfcart import load_transitions

            self.feed.recorded(load_transitions(list(config.data)))
        self.dataset = RecordLog(self.state_dir / "dataset.log", read_only=True)
        self._replay()
        self._restore_checkpoint()
        log.info("fit: %d stored transitions from %d actors, iteration %d, %d lanes, versions from %d",
                 self.feed.stored_rows, len(self.feed.sources), self.nfq.iterations, self.nfq.lanes,
                 self.versions.last + 1)

    def _replay(self) -> None:
        """The dataset stored before this start: headers first, then the batches the fit will hold
        (``Feed.replayed``), decoded and added ``REPLAY_CHUNK`` at a time; the rest only counted."""
        headers = [wire.peek_transitions(payload) for payload in self.dataset.records()]
        chunk: list[wire.Transitions] = []
        for (offset, length), header, kept in zip(self.dataset.index(), headers, self.feed.replayed(headers)):
            if not kept:
                self.feed.skipped(header)
                continue
            chunk.append(wire.decode(self.dataset.read_at(offset, length), expect="transitions", stored=True))
            if len(chunk) == REPLAY_CHUNK:
                self.feed.batches(chunk)
                self.feed.evict_sim_rows()  # keep the replay's memory and hashing to the window
                chunk = []
        self.feed.batches(chunk)

    def _restore_checkpoint(self) -> None:
        path = self.state_dir / "checkpoint.npz"
        checkpoint = Checkpoint.load(path)
        if checkpoint is None:
            return
        if checkpoint.flat.shape != tuple(self.nfq.net.flat.shape):
            raise CheckpointError(f"{path}: {checkpoint.flat.shape[0]} networks of {checkpoint.flat.shape[1]} parameters, "
                                  f"these settings make {self.nfq.lanes} of {self.nfq.net.flat.shape[1]}")
        self.nfq.net.flat.copy_(torch.from_numpy(checkpoint.flat))
        self.nfq.optimizer.steps.copy_(torch.from_numpy(checkpoint.rprop_steps))
        self.nfq.optimizer.previous.copy_(torch.from_numpy(checkpoint.rprop_previous))
        self.nfq.iterations = checkpoint.iteration
        self.nfq._episodes_at_fit[:] = self.nfq.episodes  # the resets due before the kill were done

    def take_new_rows(self, max_batches: int = 1000) -> int:
        """Feed what the learner process stored since the last call: every real row, and the newest
        ``fit_intake_sim_rows`` simulated ones; older simulated batches are counted, not decoded (they
        stay in the dataset). A backlog goes in over several calls, each followed by an iteration."""
        payloads = self.dataset.follow(max_batches)
        headers = [wire.peek_transitions(payload) for payload in payloads]
        taken = []
        for payload, header, kept in zip(payloads, headers, self.feed.arriving(headers)):
            if kept:
                taken.append(wire.decode(payload, expect="transitions", stored=True))
            else:
                self.feed.skipped(header)
                self.sim_rows_skipped += header.count
        return self.feed.batches(taken)

    # -- the iteration ---------------------------------------------------------------------

    def iterate(self) -> wire.Snapshot | None:
        """New rows, one NFQ iteration on every lane (within ``iteration_budget_s``), a validation round
        when due; the snapshot of the network to publish, unsigned (None without data or if not
        valid). The learner process stamps, signs and publishes it: beside a flood of sims this
        process can wait tens of ms for the CPU between two lines, which would count in every
        snapshot's latency."""
        budget = self.settings.iteration_budget_s
        validating = self.chooser.due()
        started = time.monotonic()
        # A round of validation is inside the budget too: Rprop stops as much earlier as the last round took.
        deadline = started + budget - (self.validation_s if validating else 0.0) if budget else None
        self.take_new_rows()
        if self.nfq.patterns.rows[0] == 0:
            return None
        self.feed.weigh()
        began = time.perf_counter()
        self.report = self.nfq.iterate(deadline, self.draw_rows)
        self.iteration_s = time.perf_counter() - began
        draw = self.nfq.last_draw
        self.drawn = self.feed.rows_by_kind(None if draw is None else draw[0])
        if validating:
            self._follow_model()
            began = time.perf_counter()
            self.chooser.consider(self.model)
            self.validation_s = time.perf_counter() - began
        snapshot = self.snapshot()
        self.draw_rows = next_draw(self.draw_rows, self.settings, time.monotonic() - started, self.iteration_s)
        try:
            wire.encode(snapshot)
        except wire.WireError as error:  # e.g. a fit gone to NaN: actors keep the last good one
            log.error("snapshot not published: %s", error)
            return None
        self.version = self.versions.next()
        return replace(snapshot, version=self.version)

    def _follow_model(self) -> None:
        """Validate in the newest model of the cart the modeller wrote (the prior plant before it)."""
        from simulator.plant import ParamsError, PlantDynamics, load_params

        if self.model is None:
            self.model = PlantDynamics(load_params(self.settings.model_prior))
        document = read_model(self.state_dir)
        if document is not None and int(document["version"]) > self.model_version:
            try:
                self.model = PlantDynamics(model_params(document))
                self.model_version = int(document["version"])
            except (ParamsError, KeyError) as error:
                log.warning("model %s not used for validation: %s", document.get("version"), error)

    def directions(self) -> wire.Directions:
        """What the cart does next: exploration falls with its own episodes (from ``cart_epsilon``
        to ``cart_epsilon_final`` over ``cart_epsilon_episodes``), starts over the whole range."""
        s = self.settings
        progress = min(self.feed.episodes["real"] / max(s.cart_epsilon_episodes, 1), 1.0)
        epsilon = s.cart_epsilon + (s.cart_epsilon_final - s.cart_epsilon) * progress
        return wire.Directions(float(epsilon), "uniform", self.task.start_range)

    def sim_directions(self) -> wire.Directions:
        """What sim actors do next: NFQ's own schedules (exploration, start curriculum) over the sims'
        episodes, as the paper's simulated runs follow them over theirs."""
        s, episodes = self.settings.nfq, self.feed.episodes["sim"]
        rule = "gaussian" if s.starts.startswith("gaussian_") else "uniform"
        width = float(s.starts.split("_", 1)[1]) if rule == "gaussian" else start_limit(
            s.starts, episodes, s.episodes, self.task.start_range, s.curriculum_full_at, s.curriculum_rate)
        return wire.Directions(float(epsilon(s.exploration, episodes, s.episodes)), rule, min(width, 1.0))

    def snapshot(self) -> wire.Snapshot:
        nfq = self.nfq
        return wire.Snapshot(self.config.learner_id, max(self.version, 1), nfq.iterations, self.feed.stored_rows,
                             self.chooser.network(), tuple(nfq.features), tuple(float(v) for v in nfq.scale[0]),
                             self.settings.nfq.value_transform, self.directions(), sim_directions=self.sim_directions())

    def checkpoint(self) -> None:
        nfq = self.nfq
        Checkpoint(nfq.net.flat.numpy().copy(), nfq.optimizer.steps.numpy().copy(), nfq.optimizer.previous.numpy().copy(),
                   nfq.iterations, int(nfq.episodes[0]), self.version, nfq.settings[0].parameters
                   ).save(self.state_dir / "checkpoint.npz")

    def iteration_rate(self) -> float:
        """NFQ iterations per second since the last time this was asked (the status's interval)."""
        now, iterations = time.monotonic(), self.nfq.iterations
        then, before = self._rate_mark
        self._rate_mark = (now, iterations)
        return (iterations - before) / (now - then) if now > then else 0.0

    def figures(self) -> dict[str, float]:
        report, feed = self.report, self.feed
        values = {"iteration": self.nfq.iterations, "version": self.version, "fit_rows": int(self.nfq.patterns.rows[0]),
                  "episodes": int(self.nfq.episodes[0]), "cart_episodes": feed.episodes["real"],
                  "sim_episodes": feed.episodes["sim"], "iteration_s": self.iteration_s,
                  "validation_s": self.validation_s, "iterations_per_s": self.iterations_per_s, "epsilon": self.directions().epsilon, "real_rows": feed.real_rows,
                  "sim_rows_skipped": self.sim_rows_skipped,
                  "fit_stored_rows": feed.stored_rows, "lanes": self.nfq.lanes, "model_version": self.model_version,
                  **{f"drawn_rows/{kind}": rows for kind, rows in self.drawn.items()}, **self.chooser.figures()}
        if report is not None:
            values.update(loss=float(report.loss.min()), epochs=int(report.epochs.max()))
        return {k: v for k, v in values.items() if np.isfinite(v)}

    def log_telemetry(self, maps: bool) -> None:
        t = self.telemetry
        if not t.enabled or self.report is None:
            return
        when = {"iteration": self.nfq.iterations, "wall": time.time()}
        figures = self.figures()
        for name in ("loss", "epochs", "iteration_s", "iterations_per_s", "validation_s", "validation_success",
                     "validation_steps", "epsilon", "chosen_lane", "model_version"):
            if name in figures:
                t.scalar(f"learner/{name}", figures[name], **when)
        t.scalar("learner/snapshot_version", self.version, **when)
        for kind, rows in self.drawn.items():
            t.scalar(f"learner/drawn_rows/{kind}", rows, **when)
        for actor, rows in self.feed.rows_by_actor.items():
            t.scalar(f"learner/rows/{actor}", rows, **when)
        if maps:
            q, greedy = q_maps(self.nfq, self.chooser.network())
            t.image("learner/q_function", q, **when)
            t.image("learner/greedy_policy", greedy, **when)

    def close(self, checkpoint: bool = True) -> None:
        if checkpoint and self.nfq.iterations:
            self.checkpoint()
        self.dataset.close()
        self.telemetry.close()


def q_maps(nfq: NFQ, network: Weights | None = None, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """RGB images over position (columns, -0.7..0.7) x velocity (rows, +0.04 top): the cost-to-go
    min_a Q (dark = near the goal) and the greedy action (blue: down, orange: up), voltage 0, of
    ``network`` (default: lane 0's)."""
    import matplotlib

    pos = np.linspace(-0.7, 0.7, size)
    vel = np.linspace(0.04, -0.04, size)
    grid = np.stack(np.meshgrid(pos, vel), axis=-1).reshape(-1, 2)
    rows = np.column_stack([grid, np.zeros((len(grid), 2))])  # FEATURES order: pos, vel, voltage 0, pending 0
    policy = QNetwork(network if network is not None else nfq.layers(0), tuple(nfq.scale[0]), nfq.features).policy()
    outputs = policy.q_values(rows[None, :, policy.columns])[0]
    q = from_network(torch.from_numpy(outputs.min(axis=1).astype(np.float32)), nfq.settings[0].value_transform).numpy()
    q_image = matplotlib.colormaps["viridis"](np.clip(q, 0, 1).reshape(size, size))[..., :3]
    greedy = (outputs[:, 1] < outputs[:, 0]).reshape(size, size)
    colours = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05]])
    return (q_image * 255).astype(np.uint8), (colours[greedy.astype(int)] * 255).astype(np.uint8)


def next_draw(rows: int | None, settings: LearnerSettings, took_s: float, fit_s: float) -> int | None:
    """The rows the next fit draws after an iteration of ``took_s``, ``fit_s`` of it the fit's
    (``LearnerSettings.iteration_bound_s``): over the bound, as many as let the fit take what the
    rest left of it (a fit's time grows with its rows once ``min_epochs`` outlast the budget); well
    within it, a tenth more; never below an eighth of ``fit_rows`` nor above it."""
    full, bound = settings.nfq.fit_rows, settings.iteration_bound_s
    if not full or not bound or rows is None:
        return rows
    if took_s > bound and fit_s > 0:
        rows = int(rows * max(bound - (took_s - fit_s), 0.0) / fit_s)
    elif took_s < 0.9 * bound:
        rows = int(rows * 1.1) + 1
    return min(max(rows, full // 8, 256), full)


def run_trainer(connection: Connection, config: TrainerConfig) -> None:
    """The fit process: iterate until told to stop (or the learner process is gone); every
    iteration's snapshot and figures go over ``connection``."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s learner-fit %(levelname)s %(message)s")
    os.nice(FIT_NICENESS)
    torch.set_num_threads(config.threads)
    parent = os.getppid()
    s = config.settings
    try:
        trainer = Trainer(config)
    except (CheckpointError, ValueError, OSError) as error:
        connection.send(("failed", str(error)))
        return
    connection.send(("ready", trainer.figures()))
    last_checkpoint = last_map = last_figures = time.monotonic()
    orderly = False
    try:
        while os.getppid() == parent:
            if connection.poll(0) and connection.recv() == "stop":
                orderly = True
                break
            began = time.monotonic()
            snapshot = trainer.iterate()
            now = time.monotonic()
            if snapshot is not None:
                connection.send(("snapshot", snapshot))
            if now - last_figures >= s.status_every_s:
                trainer.iterations_per_s = trainer.iteration_rate()
                connection.send(("figures", trainer.figures()))
                trainer.log_telemetry(maps=now - last_map >= s.map_every_s)
                last_map = now if now - last_map >= s.map_every_s else last_map
                last_figures = now
            if now - last_checkpoint >= s.checkpoint_every_s and trainer.nfq.iterations:
                trainer.checkpoint()
                last_checkpoint = now
            rest = (s.min_iteration_s if snapshot is not None else 0.02) - (time.monotonic() - began)
            if rest > 0:
                time.sleep(rest)
    except (BrokenPipeError, EOFError, ConnectionResetError):
        log.info("the learner process is gone; the fit stops")  # it was killed: a successor takes over
    finally:
        # a learner process that was killed may already have a successor: only an orderly stop
        # writes the last checkpoint (the periodic ones are there either way)
        trainer.close(checkpoint=orderly)
        try:
            connection.send(("figures", trainer.figures()))
        except (BrokenPipeError, OSError):
            pass
