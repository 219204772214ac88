"""Running episodes of many wheels at once, and the paper's success measures."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from protocol.task import is_goal, ramp
from simulator.env import GolfCartVecEnv


@dataclass
class Episodes:
    """One episode per wheel, time-major; rows past a wheel's end are masked out by ``live``."""

    states: np.ndarray        # (T, n, 3)
    pending: np.ndarray       # (T, n) the command already sent at each state, applied from the next step on
    actions: np.ndarray       # (T, n)
    costs: np.ndarray         # (T, n)
    next_states: np.ndarray   # (T, n, 3)
    terminal: np.ndarray      # (T, n) the transition entered the forbidden set
    live: np.ndarray          # (T, n) the wheel was still running at this step
    max_distance: np.ndarray  # (n,) farthest 1-NN distance met (0 for physics)

    @property
    def length(self) -> np.ndarray:
        return self.live.sum(axis=0)

    @property
    def total_cost(self) -> np.ndarray:
        # summed along each wheel's own contiguous row: the rounding is that of one wheel alone
        return np.ascontiguousarray((self.costs * self.live).T).sum(axis=1)

    def success(self, steps: int, task) -> np.ndarray:
        """The paper's success: the wheel is in the goal set at the last of ``steps`` steps."""
        last = self.next_states[-1]
        return (self.length == steps) & is_goal(last[:, 0], last[:, 1], task)

    def steps_to_goal(self, steps: int, task) -> np.ndarray:
        """Steps until the wheel entered the goal set for good (NaN where it never did)."""
        goal = is_goal(self.next_states[..., 0], self.next_states[..., 1], task) & self.live
        success = self.success(steps, task)
        # last step not in the goal; the wheel stays in the goal from the step after it
        outside = ~goal
        last_outside = np.where(outside.any(axis=0), len(goal) - 1 - np.argmax(outside[::-1], axis=0), -1)
        return np.where(success, last_outside + 2.0, np.nan)  # +1 for the index, +1 to count steps

    def lane_rows(self, wheel: int, with_pending: bool = False) -> tuple[np.ndarray, ...]:
        """(states, actions, costs, next_states, terminal) of one wheel's episode; with
        ``with_pending`` the states are 4-wide rows in ``protocol.policy.FEATURES`` order."""
        keep = self.live[:, wheel]
        states, next_states = self.states[keep, wheel], self.next_states[keep, wheel]
        if with_pending:
            pending = self.pending[keep, wheel]
            # the next state's pending command is the one this step's action set
            next_pending = ramp(pending, self.actions[keep, wheel])
            states = np.column_stack([states, pending])
            next_states = np.column_stack([next_states, next_pending])
        return states, self.actions[keep, wheel], self.costs[keep, wheel], next_states, self.terminal[keep, wheel]


def run_episodes(env: GolfCartVecEnv, act: Callable[[np.ndarray, int], np.ndarray], starts: np.ndarray,
                 with_pending: bool = False) -> Episodes:
    """One episode on every wheel of ``env`` from ``starts``; ``act(states, t)`` picks actions.

    ``states`` are (n, 3) rows, or with ``with_pending`` (n, 4) rows that end in the pending
    command (``protocol.policy.FEATURES``)."""
    steps = env.task.episode_steps
    n = env.n
    states = np.zeros((steps, n, 3))
    pending = np.zeros((steps, n))
    next_states = np.zeros((steps, n, 3))
    actions = np.zeros((steps, n), dtype=np.int64)
    costs = np.zeros((steps, n))
    terminal = np.zeros((steps, n), dtype=bool)
    live = np.zeros((steps, n), dtype=bool)
    max_distance = np.zeros(n)
    obs = env.reset(starts=starts)
    for t in range(steps):
        running = ~env.done
        if not running.any():
            break
        live[t] = running
        states[t] = obs
        pending[t] = env.pending
        actions[t] = act(np.column_stack([obs, env.pending]) if with_pending else obs, t)
        obs, costs[t], terminal[t], _, info = env.step(actions[t])
        next_states[t] = obs
        np.maximum(max_distance, info["distance"], out=max_distance)
    return Episodes(states, pending, actions, costs, next_states, terminal, live, max_distance)


def recorded_rows(transitions) -> tuple[np.ndarray, np.ndarray]:
    """4-wide (pos, vel, voltage, pending) states and next states of recorded transitions.

    A recording has no pending column, but its next state's voltage *is* the command that was
    pending (the actuation delay: ``protocol.task``), and the action ramps it into the next
    pending command. ``transitions`` is a ``protocol.golfcart.Recording``.
    """
    pending = transitions.next_voltage
    next_pending = ramp(pending, transitions.action)
    return (np.column_stack([transitions.states, pending]),
            np.column_stack([transitions.next_states, next_pending]))
