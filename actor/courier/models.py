"""Model intake: the learner's newest model of the cart, for a sim actor that runs it (``--sim model``).

| check                   | a model that fails it                                            |
|-------------------------|------------------------------------------------------------------|
| decode and validate     | refused, counted in ``refused_messages`` (``protocol.wire``)      |
| newer than the one in use | ignored                                                        |
| the simulator can run it (``SimEnvironment.use_model``: a valid plant of the same latency) | refused, counted in ``models_refused`` (the model in use stays) |

Models come latest-wins on a subscriber, and the newest the learner has answers a query at
start-up, as snapshots do. The swap happens in the loop's thread, between steps.
"""

from __future__ import annotations

import logging
from typing import Callable

import zenoh

from actor.courier.publisher import undeclare
from protocol import wire
from protocol.keys import RunKeys

log = logging.getLogger(__name__)

ModelSink = Callable[[wire.Model], "str | None"]
"""Takes a model to run; returns None, or why it cannot run it."""


class ModelIntake:
    """The learner's models for one sim actor."""

    def __init__(self, run: str, session: zenoh.Session, sink: ModelSink, rejections: wire.Rejections):
        self.sink, self.rejections = sink, rejections
        self.version = 0
        self.refused = 0
        self.figures_of_model: dict[str, float] = {}
        keys = RunKeys(run)
        self._subscriber = session.declare_subscriber(keys.model, zenoh.handlers.RingChannel(1))
        self._initial = session.get(keys.model, zenoh.handlers.FifoChannel(4), timeout=2.0)

    def take(self) -> None:
        sample = self._subscriber.try_recv()
        if sample is not None:
            self.offer(str(sample.key_expr), sample.payload.to_bytes())
        if self._initial is not None:
            try:
                reply = self._initial.try_recv()
            except zenoh.ZError:
                reply, self._initial = None, None
            if reply is not None and reply.ok is not None:
                self.offer(str(reply.ok.key_expr), reply.ok.payload.to_bytes())

    def offer(self, key: str, payload: bytes) -> bool:
        """Hand one model to the sink (module doc); True if it will run."""
        model = self.rejections.decode(payload, key, expect="model")
        if model is None or model.version <= self.version:
            return False
        problem = self.sink(model)
        if problem is not None:
            self.refused += 1
            self.rejections.note(wire.InvalidFieldError(f"model version {model.version}: {problem}"), key)
            return False
        self.version = model.version
        self.figures_of_model = {f"model_{k}": v for k, v in model.figures.items()}
        log.info("model version %d of the cart from %s (%d rows)", model.version, model.learner, model.rows)
        return True

    def figures(self) -> dict[str, float]:
        return {"model_version": self.version, "models_refused": self.refused, **self.figures_of_model}

    def close(self) -> None:
        undeclare(self._subscriber)
