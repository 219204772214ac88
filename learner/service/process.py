"""``dcmotor learner``: refit NFQ continuously on every actor's transitions, publish a snapshot
after every iteration.

Two processes. This one holds the Zenoh session: its intake (``learner.service.ingest``) takes
transition batches from every actor of the run, validates them, drops what it holds already (by
actor and sequence number), appends the rest to the dataset on disk, makes it durable in group
commits and only then acknowledges it; it stamps, signs and publishes the snapshots, answers queries for the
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

import logging
import multiprocessing
import os
import socket
import time
from dataclasses import replace
from pathlib import Path

import zenoh

from learner.service.checkpoint import CheckpointError
from learner.service.ingest import Ingest
from learner.service.modeller import ModellerConfig, ModelPublisher
from learner.service.settings import LearnerSettings
from learner.service.store import DatasetStore
from learner.service.trainer import TrainerConfig, run_trainer
from protocol import wire
from protocol.keys import RunKeys
from protocol.signing import SnapshotSigner

log = logging.getLogger("dcmotor.learner")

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
                                    rerun_save, rerun_connect, threads)
        # the key stays in this process, which publishes: the fit process, which reads what actors sent, never holds it
        self.signer = SnapshotSigner(signing_key, run) if signing_key else None
        self.trainer_figures: dict[str, float] = {}
        self._latest_payload: bytes | None = None
        self._trainer_starts = 0
        self.snapshots_published = 0
        """Snapshots this process published (a count; a snapshot's version is a clock-like number)."""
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
        # before the first heartbeat: the status carries its figures
        self.models = ModelPublisher(session, self.keys, self.id, ModellerConfig(
            str(self.state_dir), settings.model_prior, settings.model_every_s, settings.model_min_episodes,
            settings.model_window_episodes))
        self.ingest.start()
        try:
            self._start_trainer()
        except BaseException:
            self.models.close()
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
        began = time.monotonic()
        while not self._pipe.poll(self.settings.status_every_s):  # heartbeats meanwhile: the intake is at work
            if time.monotonic() - began > 300:
                break
            self._publish_status()
        kind, detail = self._pipe.recv() if self._pipe.poll(0) else ("failed", "the fit process did not start in 300 s")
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
                self._latest_payload = detail = self._issue(detail)
                try:
                    self._pub_snapshot.put(detail)
                    self.snapshots_published += 1
                except zenoh.ZError as error:
                    log.warning("snapshot not published: %s", error)
            elif kind == "figures":
                self.trainer_figures = detail

    def _issue(self, snapshot: wire.Snapshot) -> bytes:
        """The fit's snapshot as published: made now (``t_wall``, which its latency counts from), signed."""
        made = replace(snapshot, t_wall=time.time())
        return wire.encode(self.signer.sign(made) if self.signer is not None else made)

    def status_values(self) -> dict[str, float]:
        """The learner's own figures (a fixed set, whatever the number of actors)."""
        values = {"stored_rows": self.store.rows, "fit_restarts": self._trainer_starts - 1, "actors": len(self.store.held),
                  "snapshots_published": self.snapshots_published, **self.trainer_figures, **self.models.figures()}
        values.update(self.ingest.figures())
        return values

    def actor_statuses(self) -> list[tuple[str, wire.Status]]:
        """(key, heartbeat) about each actor it holds rows of, one key each (``learner/status/<id>``), so
        that any number of actors, with ids of any legal length, fits: ``upto`` (every row below is
        stored), ``held``, and the latency p99s of its rows."""
        latencies = self.ingest.actor_figures()
        return [(self.keys.learner_status_of(actor),
                 wire.Status("learner", self.id, {"upto": held.upto, "held": held.count, **latencies.get(actor, {})}, actor))
                for actor, held in list(self.store.held.items())]

    def _publish_status(self) -> None:
        try:
            self._pub_status.put(wire.encode(wire.Status("learner", self.id, self.status_values(),
                                                         self.models.waiting()[:500])))
            for key, status in self.actor_statuses():
                self.session.put(key, wire.encode(status), congestion_control=zenoh.CongestionControl.DROP)
        except (zenoh.ZError, wire.WireError) as error:
            log.warning("status not published: %s", error)

    def run(self, should_stop) -> None:
        last_status = time.monotonic()
        try:
            while not should_stop():
                self._take_from_trainer(0.05)
                self.models.poll()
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
        self.models.close()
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
