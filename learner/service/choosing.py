"""Which network the learner publishes: the population validated in the learner's model of the cart.

Every ``validate_every_s``, and at most once in ``validate_every_iterations`` iterations, the fit
runs each lane's current network, and the network it publishes now, greedily from the same
validation starts in the model the sims run (the learner's model of the cart: the shipped plant
until a recalibrated one exists), and publishes the one of lowest mean cost (the task's measure:
failures, stalls and slow approaches alike). The published network is validated again each round, so
a model that changed, or a lane that got better, takes over; a lane's fresh network never replaces a
better one. The validation starts come from the run's own seed, never from the evaluation's
(``learner.core.loop.validation_starts``).

| figure            | meaning                                                    |
|-------------------|------------------------------------------------------------|
| ``chosen_lane``   | the lane whose network was last chosen                     |
| ``validation_success``, ``validation_steps``, ``validation_cost`` | its figures there   |
| ``lane_success/<lane>`` | each lane's validation success in the last round     |
"""

from __future__ import annotations

import time

import numpy as np

from learner.core.loop import validation_starts
from learner.core.nfq import NFQ
from protocol.policy import Weights
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.evaluation import Evaluation, evaluations_of, greedy_episodes


class Chooser:
    """Keeps the network to publish, chosen by validation in a model (see the module doc)."""

    def __init__(self, nfq: NFQ, every_s: float, task: TaskSettings = TaskSettings(), every_iterations: int = 1):
        self.nfq, self.every_s, self.every_iterations, self.task = nfq, every_s, every_iterations, task
        self.starts = validation_starts(nfq.settings[0], task)
        self.chosen: Weights | None = None
        self.chosen_lane = 0
        self.chosen_figures: Evaluation | None = None
        self.lane_figures: list[Evaluation] = []
        self.rounds = 0
        self._last = -np.inf
        self._last_iteration = -every_iterations

    def due(self) -> bool:
        """A round is due: ``every_s`` since the last, and ``every_iterations`` iterations of the fit."""
        return (time.monotonic() - self._last >= self.every_s
                and self.nfq.iterations - self._last_iteration >= self.every_iterations)

    def consider(self, dynamics: Dynamics) -> bool:
        """One validation round in ``dynamics``; True if the network to publish changed."""
        self._last, self._last_iteration = time.monotonic(), self.nfq.iterations
        nfq, lanes = self.nfq, self.nfq.lanes
        candidates = [nfq.layers(lane) for lane in range(lanes)] + ([self.chosen] if self.chosen is not None else [])
        played = greedy_episodes(candidates, dynamics, self.task, self.starts, [nfq.scale[0]] * len(candidates),
                                 nfq.features)
        figures = evaluations_of(played, len(candidates), self.task)
        self.lane_figures = figures[:lanes]
        self.rounds += 1
        best = int(np.argmin([f.mean_cost for f in figures]))
        if self.chosen is not None and best == lanes:  # the network in use stays
            self.chosen_figures = figures[best]
            return False
        self.chosen, self.chosen_lane, self.chosen_figures = candidates[best], best, figures[best]
        return True

    def network(self) -> Weights:
        """What to publish: the chosen network, or lane 0's current one before the first round."""
        return self.chosen if self.chosen is not None else self.nfq.layers(0)

    def figures(self) -> dict[str, float]:
        values: dict[str, float] = {"validation_rounds": self.rounds}
        if self.chosen_figures is not None:
            f = self.chosen_figures
            values.update(chosen_lane=self.chosen_lane, validation_success=f.success_rate, validation_cost=f.mean_cost)
            if np.isfinite(f.mean_steps_to_goal):
                values["validation_steps"] = f.mean_steps_to_goal
        for lane, f in enumerate(self.lane_figures):
            values[f"lane_success/{lane}"] = f.success_rate
        return values
