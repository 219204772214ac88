"""The learner's model of the cart: its prior plant, recalibrated on the cart's own rows as they arrive.

A process of the learner of its own (a refit costs seconds of CPU; the fit must go on meanwhile).
It follows the dataset on disk as the fit does, keeps the cart's batches (actors ``cart-...``), and
every ``model_every_s``, once ``model_min_episodes`` new cart episodes have come, recalibrates the
prior (the shipped plant, or ``--model-params``) on the latest ``model_window_episodes`` of them
(``simulator.plant.recalibrate``: only the drifting values, checked on episodes the refit did not
see before anything moves). The model goes to ``model.json`` in the state folder (atomically);
the learner process publishes it on ``dcmotor/<run>/learner/model`` for the sim actors that run
``--sim model``, and the fit validates its population in it.

``model.json``: ``version`` (grows), ``params`` (a parameter document), ``rows`` (the cart's
transitions it saw), ``t_wall``, and ``figures``: the open-loop RMSE of the model and of the prior
on the same latest episodes (``rollout_10``, ``rollout_50``, ``prior_rollout_10``,
``prior_rollout_50``, rev), ``accepted`` (1 if the recalibration moved the values), ``episodes``,
``seconds``. Until a model can be made (too few cart episodes, or episodes too short to check
one) ``waiting`` in the learner's status says why, and the sims keep the model they have.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path


from protocol import wire
from protocol.recordlog import RecordLog, atomic_write

# the plant, its recalibration and numba are imported where a model is made or read, not here: the
# learner process and its fit import this module and must start fast

log = logging.getLogger("dcmotor.learner")

MODEL_FILE = "model.json"
STATUS_FILE = "model_status.json"
MODELLER_NICENESS = 10


@dataclass(frozen=True)
class ModellerConfig:
    state_dir: str
    prior: str | None = None
    """Parameter file the model starts from and is recalibrated from (None: the shipped plant)."""
    every_s: float = 30.0
    min_episodes: int = 4
    window_episodes: int = 20


def read_model(state_dir: str | os.PathLike) -> dict | None:
    """The newest model a modeller wrote in ``state_dir``, or None (none yet, or unreadable)."""
    try:
        return json.loads((Path(state_dir) / MODEL_FILE).read_text())
    except (FileNotFoundError, ValueError):
        return None


def model_params(document: dict):
    """The plant (``simulator.plant.PlantParams``) of a ``model.json`` document."""
    from simulator.plant import params_from_document

    return params_from_document(document["params"], MODEL_FILE)


class Modeller:
    """Follows the dataset and makes the model (see the module doc)."""

    def __init__(self, config: ModellerConfig):
        from simulator.plant import load_params

        self.config = config
        self.state_dir = Path(config.state_dir)
        self.prior = load_params(config.prior)
        self.dataset = RecordLog(self.state_dir / "dataset.log", read_only=True)
        self.batches: dict[str, list[wire.Transitions]] = {}
        self.episodes = self._episodes_at_fit = 0
        self.rows = 0
        previous = read_model(self.state_dir)
        self.version = int(previous["version"]) if previous else 0
        self.waiting = "no cart episode yet"
        self._last = 0.0
        self._replayed = False

    def take(self, max_records: int = 2000) -> None:
        """The batches stored since the last call (at the first, everything stored so far)."""
        if not self._replayed:
            self._replayed = True
            for payload in self.dataset.records():
                self._keep(payload)
        for payload in self.dataset.follow(max_records):
            self._keep(payload)

    def _keep(self, payload: bytes) -> None:
        header = wire.peek_transitions(payload)
        if header.source != "real":  # the sims' rows, unread
            return
        batch = wire.decode(payload, expect="transitions", stored=True)
        self.batches.setdefault(batch.actor, []).append(batch)
        self.rows += batch.count
        self.episodes += header.episodes_ended

    def due(self) -> bool:
        return (time.monotonic() - self._last >= self.config.every_s
                and self.episodes - self._episodes_at_fit >= self.config.min_episodes)

    def refit(self) -> dict | None:
        """Recalibrate on the latest episodes; the model document written, or None (``waiting`` says why)."""
        from simulator.plant.recalibrate import RecalibrationError, last_episodes, open_loop_rmse, recalibrate
        from simulator.run_data import cart_recording

        self._last = time.monotonic()
        recording, _, _ = cart_recording(self.batches, name=str(self.state_dir))
        if recording is None:
            self.waiting = "no whole cart episode yet"
            self._write_status()
            return None
        window = last_episodes(recording, self.config.window_episodes)
        try:
            params, figures = recalibrate(self.prior, window)
            fit = open_loop_rmse(params, window, max_starts=2000)
            prior = open_loop_rmse(self.prior, window, max_starts=2000) if figures["accepted"] else fit
        except RecalibrationError as error:
            self.waiting = str(error)
            self._write_status()
            return None
        self._episodes_at_fit = self.episodes
        self.version += 1
        self.waiting = ""
        document = {"version": self.version, "params": params.to_dict(), "rows": len(window), "t_wall": time.time(),
                    "figures": {"rollout_10": fit["rollout_10"], "rollout_50": fit["rollout_50"],
                                "prior_rollout_10": prior["rollout_10"], "prior_rollout_50": prior["rollout_50"],
                                "accepted": float(figures["accepted"]), "episodes": float(figures["episodes"]),
                                "seconds": float(figures.get("seconds", 0.0))}}
        atomic_write(self.state_dir / MODEL_FILE, json.dumps(document).encode())
        self._write_status()
        log.info("model %d of the cart on %d episodes: 10-step RMSE %.4f rev (prior %.4f), %s", self.version,
                 figures["episodes"], fit["rollout_10"], prior["rollout_10"],
                 "recalibrated" if figures["accepted"] else f"prior kept ({figures.get('reason', '')})")
        return document


    def _write_status(self) -> None:
        atomic_write(self.state_dir / STATUS_FILE, json.dumps({"waiting": self.waiting, "cart_episodes": self.episodes,
                                                               "version": self.version}).encode())


def read_status(state_dir: str | os.PathLike) -> dict:
    """The modeller's last word (``waiting``: why there is no model yet, or empty)."""
    try:
        return json.loads((Path(state_dir) / STATUS_FILE).read_text())
    except (FileNotFoundError, ValueError):
        return {}


def run_modeller(config: ModellerConfig) -> None:
    """The modeller process: take rows, refit when due, until the parent is gone."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s learner-model %(levelname)s %(message)s")
    os.nice(MODELLER_NICENESS)
    parent = os.getppid()
    modeller = Modeller(config)
    while os.getppid() == parent:
        modeller.take()
        if modeller.due():
            modeller.refit()
        time.sleep(1.0)


class ModelPublisher:
    """The learner process's side: start the modeller, publish each new model it writes (and answer
    queries for the newest), keep its figures for the status (see the module doc)."""

    def __init__(self, session, keys, learner_id: str, config: ModellerConfig):
        import multiprocessing

        import zenoh

        self.keys, self.learner_id, self.config = keys, learner_id, config
        self._context = multiprocessing.get_context("spawn")
        self._process = None
        self.starts = 0
        self.version = 0
        self._payload: bytes | None = None
        self._figures: dict[str, float] = {}
        self._publisher = session.declare_publisher(keys.model, congestion_control=zenoh.CongestionControl.DROP)
        self._queryable = session.declare_queryable(keys.model, self._answer)
        self._last_poll = 0.0
        self.start()

    def start(self) -> None:
        self._process = self._context.Process(target=run_modeller, args=(self.config,), name="learner-model", daemon=True)
        self._process.start()
        self.starts += 1

    def _answer(self, query) -> None:
        if self._payload is not None:
            query.reply(self.keys.model, self._payload)

    def poll(self) -> None:
        """Publish a model the modeller wrote since the last poll; start it again should it have died."""
        import zenoh

        if time.monotonic() - self._last_poll < 1.0:
            return
        self._last_poll = time.monotonic()
        if not self._process.is_alive() and self.starts < 6:
            log.error("the modeller exited (status %s); starting it again", self._process.exitcode)
            self.start()
        document = read_model(self.config.state_dir)
        if document is None or int(document["version"]) <= self.version:
            return
        params = document["params"]
        model = wire.Model(self.learner_id, int(document["version"]), {k: params[k] for k in ("format", "motor", "effects")},
                           {k: float(v) for k, v in document["figures"].items()}, int(document["rows"]))
        try:
            self._payload = wire.encode(model)
            self._publisher.put(self._payload)
        except (wire.WireError, zenoh.ZError) as error:
            log.warning("model %s not published: %s", document["version"], error)
            return
        self.version = model.version
        self._figures = {f"model_{k}": v for k, v in model.figures.items()}
        self._figures["model_rows"] = model.rows

    def figures(self) -> dict[str, float]:
        waiting = read_status(self.config.state_dir).get("waiting", "") if not self.version else ""
        return {"model_version": self.version, "model_waiting": float(bool(waiting)), **self._figures}

    def waiting(self) -> str:
        """Why there is no model yet ('' once there is one)."""
        return "" if self.version else read_status(self.config.state_dir).get("waiting", "starting")

    def close(self) -> None:
        for entity in (self._queryable, self._publisher):
            try:
                entity.undeclare()
            except Exception:  # noqa: BLE001 - a session already closed: nothing left to undeclare
                pass
        if self._process is not None and self._process.is_alive():
            self._process.terminate()
            self._process.join(timeout=5)
