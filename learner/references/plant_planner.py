"""The physics plant's limit: beam search over action sequences on copies of the plant's state.

The plant's physics is deterministic: its sensor noise changes what the encoder reads, never
where the wheel goes (``PlantDynamics`` moves the true wheel by commands alone). So an action
sequence found on a noise-free copy of the plant, from the same start at rest, moves the real
(noisy) plant exactly as planned; only readings at the goal set's edge can differ by a count.

``PlantPlanner`` searches, for each start, the whole episode at once: a beam of the ``beam``
most promising action prefixes, each expanded by both actions every step (the plant's hidden
state copied from parent to children), ranked by steps spent outside the goal so far plus a
time-to-go estimate (a point mass that accelerates and brakes at ``accel``), with
duplicate states (same reading, voltage and pending command) kept once. At the last step it
keeps the member that entered the goal for good the earliest. It is a search, not an exact
optimum: its steps to the goal bound the optimum from above, and a start it cannot solve may
still be solvable.
"""

from __future__ import annotations

import numpy as np

from protocol.task import TaskSettings, classify, ramp
from simulator.noise import WheelNoise
from simulator.plant import PlantDynamics, PlantParams


def copy_slots(plant: PlantDynamics, source: np.ndarray, target: np.ndarray) -> None:
    """Give wheels ``target`` the complete hidden state of wheels ``source`` (the plant's own arrays).

    This reaches into ``PlantDynamics`` (its wheel state, latency buffer and encoder remainder);
    ``tests/learner/test_references.py`` checks that a copied wheel then moves exactly as its original.
    """
    plant._state.put(target, plant._state.take(source))
    plant._buffer[target] = plant._buffer[source]
    plant._remainder[target] = plant._remainder[source]


class PlantPlanner:
    """Beam-search planner on a noise-free copy of the plant (a ``simulator.evaluation.Controller``).

    ``act`` plans from the starts at step 0 (the states' positions, at rest) and then plays the
    plans open loop, one step per call.
    """

    def __init__(self, params: PlantParams, task: TaskSettings = TaskSettings(), beam: int = 64,
                 accel: float = 0.008, top_speed: float = 0.035):
        if beam < 1:
            raise ValueError(f"PlantPlanner: beam must be >= 1, got {beam}")
        self.params = params.with_effects(off=["sensor_noise"]) if params.enabled("sensor_noise") else params
        self.task = task
        self.beam = beam
        self.accel = accel
        """Acceleration and braking (rev/step^2) the time-to-go estimate assumes."""
        self.top_speed = top_speed
        """Top speed (rev/step) the estimate assumes (the forbidden set starts at 0.04)."""
        self.plans = np.zeros((0, task.episode_steps), dtype=np.int64)
        self.planned_steps = np.zeros(0)
        self._t = 0

    def time_to_go(self, pos: np.ndarray, vel: np.ndarray) -> np.ndarray:
        """Steps for a point that accelerates and brakes at ``accel`` (up to ``top_speed``) to come to
        rest at the goal set's edge; one too fast to stop short first brakes to rest past it."""
        a, top = self.accel, self.top_speed
        distance = np.maximum(np.abs(pos) - self.task.goal_pos, 0.0)
        toward = -vel * np.sign(pos)                                    # speed toward the target (< 0: away)
        past = np.maximum(toward, 0.0) ** 2 / (2 * a) - distance         # > 0: cannot stop short
        overshoot = np.maximum(toward, 0.0) / a + 2 * np.sqrt(np.maximum(past, 0.0) / a)
        peak = np.sqrt(a * distance + 0.5 * toward ** 2)               # accelerate to the peak, then brake
        direct = (2 * peak - toward) / a
        capped = (top - toward) / a + top / a + (distance - (2 * top ** 2 - toward ** 2) / (2 * a)) / top
        return np.where(past > 0, overshoot, np.where(peak > top, capped, direct))

    def plan(self, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(actions (n, T), steps to goal (n,), NaN where no plan succeeds) from rest at ``starts``."""
        task, beam = self.task, self.beam
        starts = np.asarray(starts, dtype=np.float64)
        n, steps, width = len(starts), task.episode_steps, 2 * beam
        plant = PlantDynamics(self.params, n=n * width)
        slots = np.arange(n * width)
        owner = slots // width                                          # which start a slot plans for
        plant.reset(slots, np.repeat(starts, width) + task.target, WheelNoise(0, len(slots)))  # the copy has no sensor noise
        pos = np.repeat(starts, width)
        vel, voltage, pending = np.zeros(n * width), np.zeros(n * width), np.zeros(n * width)
        valid = np.zeros((n, width), dtype=bool)
        valid[:, 0:2] = True                                           # one member: the start, both actions
        outside = np.zeros(n * width)
        last_outside = np.full(n * width, -1)
        history = np.zeros((n, width, steps), dtype=np.int8)
        action = np.tile(np.arange(width) % 2, n)
        for t in range(steps):
            states = np.stack([pos + task.target, vel, voltage], axis=1)
            result = plant.step(states, action, slots)
            pos, vel = result.next_pos - task.target, result.next_vel
            voltage, pending = pending, ramp(pending, action, task)
            _, forbidden, goal = classify(pos, vel, voltage, task)
            history[:, :, t] = action.reshape(n, width)
            outside += ~goal
            last_outside = np.where(goal, last_outside, t)
            alive = valid.reshape(-1) & ~forbidden
            score = np.where(alive, outside + self.time_to_go(pos, vel), np.inf)
            if t == steps - 1:
                break
            keep = self._select(score, alive, owner, pos, vel, voltage, pending, n, width)  # (n, beam) slot indices
            chosen = keep.reshape(-1)
            kept = np.isfinite(score[chosen]).reshape(n, beam)
            parent = np.repeat(chosen, 2)                              # each kept member -> two children
            copy_slots(plant, parent, slots)
            pos, vel, voltage, pending = pos[parent], vel[parent], voltage[parent], pending[parent]
            outside, last_outside = outside[parent], last_outside[parent]
            history = history.reshape(n * width, steps)[parent].reshape(n, width, steps)
            valid = np.repeat(kept, 2, axis=1)
        success = (valid.reshape(-1) & ~forbidden & goal).reshape(n, width)
        reached = np.where(success, last_outside.reshape(n, width) + 2.0, np.inf)
        best = np.argmin(reached + 1e-6 * outside.reshape(n, width), axis=1)
        plans = history[np.arange(n), best].astype(np.int64)
        planned = reached[np.arange(n), best]
        return plans, np.where(np.isfinite(planned), planned, np.nan)

    def _select(self, score: np.ndarray, alive: np.ndarray, owner: np.ndarray, pos: np.ndarray, vel: np.ndarray,
                voltage: np.ndarray, pending: np.ndarray, n: int, width: int) -> np.ndarray:
        """The ``beam`` best distinct slots of every start (dead or duplicate slots fill up the rest)."""
        counts = self.task.counts_per_rev
        key = np.stack([owner, np.round(pos * counts), np.round(vel * counts), np.round(voltage * 10),
                        np.round(pending * 10)], axis=1)
        order = np.lexsort((score, *key[:, ::-1].T))                   # by key, then score within a key
        first = np.ones(len(order), dtype=bool)
        first[1:] = (np.diff(key[order], axis=0) != 0).any(axis=1)
        distinct = np.full(len(score), np.inf)
        distinct[order[first]] = score[order[first]]                   # duplicates rank as dead
        ranked = np.argsort(distinct.reshape(n, width), axis=1, kind="stable")[:, :self.beam]
        return ranked + (np.arange(n) * width)[:, None]

    # -- as a controller ---------------------------------------------------------------------

    def reset(self, n: int) -> None:
        self._t = 0

    def act(self, states: np.ndarray) -> np.ndarray:
        """Step 0: plan from the states' positions (at rest, as every episode starts); then play the plans."""
        t, self._t = self._t, self._t + 1
        if t == 0:
            self.plans, self.planned_steps = self.plan(np.asarray(states, dtype=np.float64)[:, 0])
        return self.plans[:, min(t, self.plans.shape[1] - 1)]
