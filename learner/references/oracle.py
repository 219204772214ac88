"""The limit a learned policy is measured against: planners that know the simulator.

``KnnOracle``: the 1-NN model is deterministic and every next (pos, vel) it returns is a
recorded one, so after the first step the wheel lives on a finite set of states: a recorded
next (pos, vel), the voltage being applied (a 0.1 grid) and the command already sent (the
pending one of the actuation delay, ``ramp(voltage, b)`` for the last action b). Dynamic
programming over that set, backwards over the episode's steps, gives for every state and every
number of steps left the fewest steps to enter the goal set *for good* (in it at every step
from then on to the episode's end, the evaluation's success), or that no action sequence can.
Run forwards as a controller it reaches that optimum; from the evaluation's starts it answers
which starts can be solved at all and in how few steps.

``PlantPlanner`` (``learner.references.plant_planner``) does the same job on the physics plant by search.
"""

from __future__ import annotations

import numpy as np

from protocol.task import TaskSettings, is_forbidden, is_goal, ramp
from simulator.knn import KnnDynamics

UNSOLVED = np.iinfo(np.int16).max
"""Steps-to-goal value of a state from which no action sequence succeeds."""


def voltage_grid(task: TaskSettings) -> np.ndarray:
    """Every command the ramp can reach from 0, in increasing order, as the exact doubles ``ramp`` makes."""
    levels = {0.0}
    frontier = [0.0]
    while frontier:
        value = frontier.pop()
        for action in (0, 1):
            new = float(ramp(value, action, task))
            if new not in levels:
                levels.add(new)
                frontier.append(new)
    return np.array(sorted(levels))


class KnnOracle:
    """Exact minimum-time control of the 1-NN model by dynamic programming (a ``Controller``).

    States are indexed ``(pv * voltages + v) * 2 + b``: ``pv`` a distinct recorded next
    (pos, vel), ``v`` the applied voltage's grid index, ``b`` the last action (the pending
    command is ``ramp(voltage, b)``). The backward pass keeps, per number of steps left, only
    the best action of every state (one bit each), so a 250-step table of ~2.6M states takes
    ~80 MB.
    """

    def __init__(self, knn: KnnDynamics, task: TaskSettings = TaskSettings()):
        self.knn = knn
        self.task = task
        self.horizon = task.episode_steps
        records = knn.transitions
        pv = np.stack([records.next_pos - task.target, records.next_vel], axis=1)
        self.pv, row_pv = np.unique(pv, axis=0, return_inverse=True)
        row_pv = row_pv.reshape(-1)
        self.grid = voltage_grid(task)
        self._pv_index = {key: i for i, key in enumerate(map(bytes, self.pv))}
        self._grid_index = {value: i for i, value in enumerate(self.grid)}
        levels, n_pv = len(self.grid), len(self.pv)
        self.states = n_pv * levels * 2
        # successor of every (state, action): the neighbour's recorded next (pos, vel), then the
        # pending command becomes the applied one and the action sets the new pending command
        ramp_index = np.array([[self._grid_index[float(ramp(v, b, task))] for b in (0, 1)] for v in self.grid])
        self.successor = np.empty((self.states, 2), dtype=np.int32)
        self._action_rows = [np.flatnonzero(records.action == a) for a in (0, 1)]
        query = np.empty((n_pv, levels, 3))
        query[:, :, 0] = (self.pv[:, 0] + task.target)[:, None]
        query[:, :, 1] = self.pv[:, 1][:, None]
        query[:, :, 2] = self.grid[None, :]
        for action in (0, 1):
            _, rows = knn._trees[action].query(query.reshape(-1, 3))
            next_pv = row_pv[self._action_rows[action][rows]].reshape(n_pv, levels)
            for b in (0, 1):
                index = (next_pv * levels + ramp_index[None, :, b]) * 2 + action
                self.successor[b::2, action] = index.reshape(-1)
        lands_goal = is_goal(self.pv[:, 0], self.pv[:, 1], task)
        lands_forbidden = is_forbidden(self.pv[:, 0], self.pv[:, 1], task)
        state_pv = np.arange(self.states) // (levels * 2)
        self._goal = lands_goal[state_pv]           # the state itself is in the goal set
        self._forbidden = lands_forbidden[state_pv]
        self._solve()
        self._t = 0
        self._n = 0

    def _solve(self) -> None:
        """Backward pass: ``_best[k - 1]`` is the best action with k steps left, ``_steps``/``_stay``
        the values with ``horizon - 1`` steps left (what the start's first step lands on)."""
        goal_next = self._goal[self.successor]                # (states, 2)
        forbidden_next = self._forbidden[self.successor]
        steps = np.full(self.states, UNSOLVED, dtype=np.int32)   # no steps left: too late to enter
        stay = np.ones(self.states, dtype=bool)                  # no steps left: trivially stays
        self._best = np.zeros((self.horizon - 1, (self.states + 7) // 8), dtype=np.uint8)
        for left in range(1, self.horizon):
            steps, stay = self._backup(steps, stay, goal_next, forbidden_next, left)
        self._steps, self._stay = steps, stay

    def _backup(self, steps: np.ndarray, stay: np.ndarray, goal_next: np.ndarray, forbidden_next: np.ndarray,
                left: int) -> tuple[np.ndarray, np.ndarray]:
        """Values with ``left`` steps left from those with ``left - 1``."""
        stays_next = goal_next & stay[self.successor]
        option = np.where(stays_next, 1, np.minimum(steps[self.successor] + 1, UNSOLVED))
        option[forbidden_next] = UNSOLVED
        best = (option[:, 1] < option[:, 0]).astype(np.uint8)
        self._best[left - 1] = np.packbits(best)
        return option.min(axis=1), stays_next.any(axis=1)

    # -- the first step, from a start that is not a recorded state -------------------------

    def _first(self, starts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(steps to goal of each action, (n, 2)) from rest at ``starts`` (errors to target)."""
        levels = len(self.grid)
        zero = self._grid_index[0.0]
        option = np.empty((len(starts), 2), dtype=np.int64)
        query = np.stack([starts + self.task.target, np.zeros_like(starts), np.zeros_like(starts)], axis=1)
        for action in (0, 1):
            next_pos_vel, _ = self.knn.query(query, np.full(len(starts), action))
            pv = np.array([self._pv_index[bytes(row)] for row in np.stack(
                [next_pos_vel[:, 0] - self.task.target, next_pos_vel[:, 1]], axis=1)])
            state = (pv * levels + zero) * 2 + action
            forbidden = self._forbidden[state]
            value = np.where(self._goal[state] & self._stay[state], 1, np.minimum(self._steps[state] + 1, UNSOLVED))
            option[:, action] = np.where(forbidden, UNSOLVED, value)
        return option, query

    def steps_to_goal(self, starts: np.ndarray) -> np.ndarray:
        """The fewest steps to enter the goal for good from rest at each start; NaN where none succeeds."""
        best = self._first(np.asarray(starts, dtype=np.float64))[0].min(axis=1)
        return np.where(best >= UNSOLVED, np.nan, best.astype(np.float64))

    # -- as a controller ---------------------------------------------------------------------

    def reset(self, n: int) -> None:
        """A new episode for ``n`` wheels, all at step 0."""
        self._t = 0
        self._n = n

    def index(self, states: np.ndarray) -> np.ndarray:
        """DP state index of (n, 4) rows (pos, vel, voltage, pending) of the model's reachable states."""
        pv = np.array([self._pv_index.get(bytes(np.ascontiguousarray(row[:2])), -1) for row in states])
        if (pv < 0).any():
            raise ValueError("KnnOracle: a state's (pos, vel) is not a recorded next state of the 1-NN model "
                             "(a different model, or a start queried after step 0)")
        voltage = np.array([self._grid_index[float(v)] for v in states[:, 2]])
        bit = (states[:, 3] > states[:, 2]) | ((states[:, 3] == states[:, 2]) & (states[:, 2] > 0))
        return (pv * len(self.grid) + voltage) * 2 + bit.astype(np.int64)

    def act(self, states: np.ndarray) -> np.ndarray:
        """Optimal actions for (n, 4) states at the episode's current step (one call per step)."""
        states = np.asarray(states, dtype=np.float64)
        t, self._t = self._t, self._t + 1
        if t == 0:
            option, _ = self._first(states[:, 0].copy())
            return (option[:, 1] < option[:, 0]).astype(np.int64)
        left = self.horizon - t
        index = self.index(states)
        bits = self._best[left - 1]
        return ((bits[index >> 3] >> (7 - (index & 7))) & 1).astype(np.int64)
