"""The control task every process agrees on: state, actions, cost, goal and forbidden sets.

State (what the learner sees), one row per step:

| index | name    | meaning                                                              |
|-------|---------|----------------------------------------------------------------------|
| 0     | pos     | wheel position minus the target, in fractions of a circle (0.1 = 36 deg) |
| 1     | vel     | pos minus the previous step's pos (fractions of a circle per 20 ms)  |
| 2     | voltage | the command being applied now, on a 0.1 grid in [-1, 1]              |

Actions: 0 ramps the command down by 0.1, 1 ramps it up by 0.1 (clipped to [-1, 1]).

Actuation delay: the voltage in a state is the command sent one step before the one the
action sets (the hardware reads the position, then sends the command decided on the
previous reading). So ``next.voltage == ramp(state.voltage, previous_action)``: an action
shows in the state's voltage two steps later. The real data obey this on every transition.

Cost of a transition, judged on the state it lands in:
  1 in the forbidden set (|pos_abs| > 0.7 or |vel| > 0.04; the episode ends there),
  0 in the goal set (|pos| < 0.05 and |vel| < 0.01),
  0.001 otherwise, doubled when the applied command drives the wheel away from the goal.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np


def replace_fields(settings, changes: dict, what: str):
    """``dataclasses.replace`` that names unknown fields and lists the known ones."""
    known = {f.name for f in dataclasses.fields(settings)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"unknown {what}(s): {', '.join(unknown)}; known: {', '.join(sorted(known))}")
    return dataclasses.replace(settings, **changes)


ACTION_DOWN = 0
ACTION_UP = 1
N_ACTIONS = 2
STATE_FIELDS = ("pos", "vel", "voltage")


@dataclass(frozen=True)
class TaskSettings:
    """The paper's task; every field defaults to the paper's value."""

    goal_pos: float = 0.05
    """Goal set: |pos - target| strictly below this (fractions of a circle)."""
    goal_vel: float = 0.01
    """Goal set: |vel| strictly below this (fractions of a circle per step)."""
    forbidden_pos: float = 0.7
    """Forbidden set: |absolute position| strictly above this ends the episode."""
    forbidden_vel: float = 0.04
    """Forbidden set: |vel| strictly above this ends the episode."""
    step_cost: float = 0.001
    """Cost of a step outside both sets."""
    away_factor: float = 2.0
    """Multiplier on step_cost when the applied command drives the wheel away from the goal."""
    forbidden_cost: float = 1.0
    """Cost of entering the forbidden set."""
    voltage_step: float = 0.1
    """How far one action ramps the command."""
    max_voltage: float = 1.0
    """Commands are clipped to [-max_voltage, max_voltage]."""
    episode_steps: int = 250
    """Transitions per episode (the episode is truncated after this many)."""
    target: float = 0.0
    """Target wheel position; the state's pos is the error to it."""
    start_range: float = 0.5
    """Start positions are drawn within [-start_range, start_range] around the target."""
    control_period_s: float = 0.02
    """One control step: the firmware's 50 Hz clock."""
    counts_per_rev: int = 11208
    """Encoder counts per wheel revolution (4 x 2802)."""

    def __post_init__(self) -> None:
        positive = ("goal_pos", "goal_vel", "forbidden_pos", "forbidden_vel", "voltage_step",
                    "max_voltage", "control_period_s")
        for name in positive:
            if not getattr(self, name) > 0:
                raise ValueError(f"TaskSettings.{name} must be > 0, got {getattr(self, name)!r}")
        if self.episode_steps < 1:
            raise ValueError(f"TaskSettings.episode_steps must be >= 1, got {self.episode_steps}")
        if self.goal_pos >= self.forbidden_pos or self.goal_vel >= self.forbidden_vel:
            raise ValueError("TaskSettings: the goal set must lie inside the allowed set")

    def replace(self, **changes) -> "TaskSettings":
        """A copy with some fields changed; unknown field names raise a clear error."""
        return replace_fields(self, changes, "TaskSettings field")


def action_delta(action, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """The command change an action asks for: -voltage_step for 0, +voltage_step for 1."""
    action = np.asarray(action)
    return np.where(action == ACTION_UP, task.voltage_step, -task.voltage_step)


def ramp(voltage, action, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """Apply an action to a command: step by +-0.1, clip, and snap to the 0.1 grid.

    Snapping keeps repeated ramps exact (0.1 added thrice is 0.3, not 0.30000000000000004),
    so a zero command is a zero command and never reads as 'driving away'.
    """
    new = np.clip(np.asarray(voltage, dtype=np.float64) + action_delta(action, task),
                  -task.max_voltage, task.max_voltage)
    # the outer round lands on the double nearest the grid value (3 * 0.1 is 0.30000000000000004)
    return np.round(np.round(new / task.voltage_step) * task.voltage_step, 12) + 0.0  # + 0.0 turns -0.0 into 0.0


def ramp_one(voltage: float, action: int, task: TaskSettings = TaskSettings()) -> float:
    """``ramp`` for one wheel in plain floats (the single-wheel acting path; equal to ``ramp``)."""
    step = task.voltage_step if action == ACTION_UP else -task.voltage_step
    new = min(max(voltage + step, -task.max_voltage), task.max_voltage)
    # numpy's round(x, 12) is rint(x * 1e12) / 1e12, and Python's round() is rint
    return round(round(new / task.voltage_step) * task.voltage_step * 1e12) / 1e12 + 0.0


def is_goal(pos, vel, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """Goal set on the error to the target: |pos| < goal_pos and |vel| < goal_vel (strict)."""
    return (np.abs(pos) < task.goal_pos) & (np.abs(vel) < task.goal_vel)


def is_forbidden(pos, vel, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """Forbidden set: |absolute position| > forbidden_pos or |vel| > forbidden_vel (strict)."""
    absolute = np.asarray(pos) + task.target
    return (np.abs(absolute) > task.forbidden_pos) | (np.abs(vel) > task.forbidden_vel)


def classify(pos, vel, voltage, task: TaskSettings = TaskSettings()) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(cost, forbidden, goal) of landing in state (pos, vel, voltage); pos is the error to the target.

    Forbidden is checked first, then goal, then the step cost, doubled when the applied
    command pushes the wheel further from the target (pos and voltage of the same sign).
    """
    pos = np.asarray(pos, dtype=np.float64)
    vel = np.asarray(vel, dtype=np.float64)
    forbidden = is_forbidden(pos, vel, task)
    goal = is_goal(pos, vel, task)
    away = pos * np.asarray(voltage, dtype=np.float64) > 0
    step = np.where(away, task.step_cost * task.away_factor, task.step_cost)
    return np.where(forbidden, task.forbidden_cost, np.where(goal, 0.0, step)), forbidden, goal


def classify_one(pos: float, vel: float, voltage: float, task: TaskSettings = TaskSettings()) -> tuple[float, bool, bool]:
    """``classify`` for one wheel in plain floats (the single-wheel acting path; equal to ``classify``)."""
    forbidden = abs(pos + task.target) > task.forbidden_pos or abs(vel) > task.forbidden_vel
    goal = abs(pos) < task.goal_pos and abs(vel) < task.goal_vel
    if forbidden:
        return task.forbidden_cost, True, goal
    if goal:
        return 0.0, False, True
    return (task.step_cost * task.away_factor if pos * voltage > 0 else task.step_cost), False, False


def cost(pos, vel, voltage, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """Cost of landing in state (pos, vel, voltage); see ``classify``."""
    return classify(pos, vel, voltage, task)[0]
