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

from learner.core.nfq import NFQ
from learner.core.settings import from_network
from learner.service.checkpoint import Checkpoint, CheckpointError, VersionCounter
from learner.service.settings import LearnerSettings
from protocol import telemetry, wire
from protocol.keys import actor_source
from protocol.recordlog import RecordLog
from protocol.signing import KeyFileError, SnapshotSigner
from protocol.task import TaskSettings
from simulator.rollout import recorded_rows

log = logging.getLogger("dcmotor.learner")

FIT_NICENESS = 5
"""The fit yields the CPU to the learner's intake (latency) and the cart's actor: it has throughput
to give, they have deadlines."""
RECORDED, FIRST_ACTOR_SOURCE = 1, 2
"""Source indices: 0 hint rows, 1 recorded golf-cart data, then one per actor."""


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
    signing_key: str | None = None
    """The learner's Ed25519 key: every snapshot is signed with it (``protocol.signing``)."""


class Trainer:
    """NFQ on everything stored so far, iteration after iteration."""

    def __init__(self, config: TrainerConfig, task: TaskSettings = TaskSettings()):
        self.config, self.task = config, task
        self.settings = config.settings
        self.state_dir = Path(config.state_dir)
        self.nfq = NFQ([self.settings.nfq], task, capacity=100_000)
        self.versions = VersionCounter(self.state_dir / "versions.json")
        self.signer = SnapshotSigner(config.signing_key, config.run) if config.signing_key else None
        sink_blueprint = telemetry.blueprint() if (config.rerun_save or config.rerun_connect) else None
        self.telemetry = telemetry.Telemetry(config.run, config.rerun_save, config.rerun_connect, sink_blueprint)
        self.sources: dict[str, int] = {}
        self.source_kind: dict[int, str] = {RECORDED: "real"}
        self.rows_by_actor: dict[str, int] = {}
        self.stored_rows = self.real_rows = 0
        self.version = 0
        self.report = None
        self.iteration_s = 0.0
        if config.data:
            from protocol.golfcart import load_transitions

            self._feed_recorded(load_transitions(list(config.data)))
        self.dataset = RecordLog(self.state_dir / "dataset.log", read_only=True)
        for index, payload in enumerate(self.dataset.records()):
            self._feed(wire.decode(payload, expect="transitions"))
            if index % 1000 == 999:
                self._evict_sim_rows()  # keep the replay's memory and hashing to the window
        self._restore_checkpoint()
        log.info("fit: %d stored transitions from %d actors, iteration %d, versions from %d", self.stored_rows,
                 len(self.sources), self.nfq.iterations, self.versions.last + 1)

    def _restore_checkpoint(self) -> None:
        path = self.state_dir / "checkpoint.npz"
        checkpoint = Checkpoint.load(path)
        if checkpoint is None:
            return
        if checkpoint.flat.shape != tuple(self.nfq.net.flat.shape):
            raise CheckpointError(f"{path}: network of {checkpoint.flat.shape[1]} parameters, these settings make "
                                  f"{self.nfq.net.flat.shape[1]}")
        self.nfq.net.flat.copy_(torch.from_numpy(checkpoint.flat))
        self.nfq.optimizer.steps.copy_(torch.from_numpy(checkpoint.rprop_steps))
        self.nfq.optimizer.previous.copy_(torch.from_numpy(checkpoint.rprop_previous))
        self.nfq.iterations = checkpoint.iteration
        self.nfq._episodes_at_fit[:] = self.nfq.episodes  # the resets due before the kill were done

    # -- rows in ---------------------------------------------------------------------------

    def _feed_recorded(self, recorded) -> None:
        states, next_states = recorded_rows(recorded)
        self.nfq.add_transitions(0, states, recorded.action, recorded.cost, next_states, recorded.failed.astype(bool),
                                 source=RECORDED)
        self.real_rows += len(recorded)
        self.rows_by_actor["recorded"] = len(recorded)

    def _feed(self, batch: wire.Transitions) -> None:
        actor = batch.actor
        source = self.sources.get(actor)
        if source is None:
            source = self.sources[actor] = FIRST_ACTOR_SOURCE + len(self.sources)
            self.source_kind[source] = actor_source(actor)
        end = batch["end"]
        self.nfq.add_transitions(0, batch["state"], batch["action"], batch["cost"], batch["next_state"],
                                 end == wire.END_CODES["forbidden"], source=source)
        self.nfq.end_episodes(0, int(np.isin(end, (wire.END_CODES["forbidden"], wire.END_CODES["time_limit"])).sum()))
        self.rows_by_actor[actor] = self.rows_by_actor.get(actor, 0) + batch.count
        self.stored_rows += batch.count
        if self.source_kind[source] == "real":
            self.real_rows += batch.count

    def take_new_rows(self, max_batches: int = 100) -> int:
        """Feed what the learner process stored since the last call (a backlog goes in over several
        calls, each followed by an iteration and its snapshot)."""
        taken = 0
        for payload in self.dataset.follow(max_batches):
            batch = wire.decode(payload, expect="transitions")
            self._feed(batch)
            taken += batch.count
        return taken

    def _evict_sim_rows(self) -> None:
        """Keep the ``sim_window`` most recently seen simulated rows (once they are 20 % over)."""
        s, patterns = self.settings, self.nfq.patterns
        sims = torch.tensor([i for i, kind in self.source_kind.items() if kind == "sim"], dtype=torch.long)
        if s.sim_window and len(sims) and patterns.source_rows(0, sims) > 1.2 * s.sim_window:
            patterns.evict(0, sims, s.sim_window)

    def _fit_weights(self) -> None:
        s = self.settings
        self._evict_sim_rows()
        sim_weight = s.sim_weight * (0.5 ** (self.real_rows / s.sim_weight_halflife) if s.sim_weight_halflife else 1.0)
        weights = torch.ones(FIRST_ACTOR_SOURCE + len(self.sources))
        for index, kind in self.source_kind.items():
            if kind == "sim":
                weights[index] = sim_weight
        self.nfq.source_weights = None if bool((weights == 1).all()) else weights

    # -- the iteration ---------------------------------------------------------------------

    def iterate(self) -> bytes | None:
        """New rows, one NFQ iteration; the encoded snapshot (None without data or if not valid)."""
        self.take_new_rows()
        if self.nfq.patterns.rows[0] == 0:
            return None
        self._fit_weights()
        began = time.perf_counter()
        self.report = self.nfq.iterate()
        self.iteration_s = time.perf_counter() - began
        snapshot = self.snapshot()
        try:
            wire.encode(snapshot)
        except wire.WireError as error:  # e.g. a fit gone to NaN: actors keep the last good one
            log.error("snapshot not published: %s", error)
            return None
        self.version = self.versions.next()
        snapshot = replace(snapshot, version=self.version)
        return wire.encode(self.signer.sign(snapshot) if self.signer is not None else snapshot)

    def snapshot(self) -> wire.Snapshot:
        nfq, s = self.nfq, self.settings.nfq
        rule = "gaussian" if s.starts.startswith("gaussian_") else "uniform"
        width = float(s.starts.split("_", 1)[1]) if rule == "gaussian" else nfq.start_limit(0)
        return wire.Snapshot(self.config.learner_id, max(self.version, 1), nfq.iterations, self.stored_rows, nfq.layers(0),
                             tuple(nfq.features), tuple(float(v) for v in nfq.scale[0]), s.value_transform,
                             wire.Directions(nfq.epsilon(0), rule, min(width, 1.0)))

    def checkpoint(self) -> None:
        nfq = self.nfq
        Checkpoint(nfq.net.flat.numpy().copy(), nfq.optimizer.steps.numpy().copy(), nfq.optimizer.previous.numpy().copy(),
                   nfq.iterations, int(nfq.episodes[0]), self.version, nfq.settings[0].parameters
                   ).save(self.state_dir / "checkpoint.npz")

    def figures(self) -> dict[str, float]:
        report = self.report
        values = {"iteration": self.nfq.iterations, "version": self.version, "fit_rows": int(self.nfq.patterns.rows[0]),
                  "episodes": int(self.nfq.episodes[0]), "iteration_s": self.iteration_s, "epsilon": self.nfq.epsilon(0),
                  "real_rows": self.real_rows, "fit_stored_rows": self.stored_rows}
        if report is not None:
            values.update(loss=float(report.loss[0]), epochs=int(report.epochs[0]))
        return {k: v for k, v in values.items() if np.isfinite(v)}

    def log_telemetry(self, maps: bool) -> None:
        t = self.telemetry
        if not t.enabled or self.report is None:
            return
        when = {"iteration": self.nfq.iterations, "wall": time.time()}
        t.scalar("learner/loss", float(self.report.loss[0]), **when)
        t.scalar("learner/epochs", int(self.report.epochs[0]), **when)
        t.scalar("learner/iteration_s", self.iteration_s, **when)
        t.scalar("learner/snapshot_version", self.version, **when)
        for actor, rows in self.rows_by_actor.items():
            t.scalar(f"learner/rows/{actor}", rows, **when)
        if maps:
            q, greedy = q_maps(self.nfq)
            t.image("learner/q_function", q, **when)
            t.image("learner/greedy_policy", greedy, **when)

    def close(self, checkpoint: bool = True) -> None:
        if checkpoint and self.nfq.iterations:
            self.checkpoint()
        self.dataset.close()
        self.telemetry.close()


def q_maps(nfq: NFQ, size: int = 64) -> tuple[np.ndarray, np.ndarray]:
    """RGB images over position (columns, -0.7..0.7) x velocity (rows, +0.04 top): the cost-to-go
    min_a Q (dark = near the goal) and the greedy action (blue: down, orange: up), voltage 0."""
    import matplotlib

    pos = np.linspace(-0.7, 0.7, size)
    vel = np.linspace(0.04, -0.04, size)
    grid = np.stack(np.meshgrid(pos, vel), axis=-1).reshape(-1, 2)
    rows = np.column_stack([grid, np.zeros((len(grid), 2))])  # FEATURES order: pos, vel, voltage 0, pending 0
    policy = nfq.policy()
    outputs = policy.q_values(rows[None, :, policy.columns])[0]
    q = from_network(torch.from_numpy(outputs.min(axis=1).astype(np.float32)), nfq.settings[0].value_transform).numpy()
    q_image = matplotlib.colormaps["viridis"](np.clip(q, 0, 1).reshape(size, size))[..., :3]
    greedy = (outputs[:, 1] < outputs[:, 0]).reshape(size, size)
    colours = np.array([[0.12, 0.47, 0.71], [1.0, 0.5, 0.05]])
    return (q_image * 255).astype(np.uint8), (colours[greedy.astype(int)] * 255).astype(np.uint8)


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
    except (CheckpointError, KeyFileError, ValueError, OSError) as error:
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
            payload = trainer.iterate()
            now = time.monotonic()
            if payload is not None:
                connection.send(("snapshot", payload))
            if now - last_figures >= s.status_every_s:
                connection.send(("figures", trainer.figures()))
                trainer.log_telemetry(maps=now - last_map >= s.map_every_s)
                last_map = now if now - last_map >= s.map_every_s else last_map
                last_figures = now
            if now - last_checkpoint >= s.checkpoint_every_s and trainer.nfq.iterations:
                trainer.checkpoint()
                last_checkpoint = now
            rest = (s.min_iteration_s if payload is not None else 0.02) - (time.monotonic() - began)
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
