"""Classical controllers a control engineer would try first, and their tuning by search.

Both act on (n, 4) rows (pos, vel, voltage, pending) (``protocol.policy.FEATURES``; pos is the
error to the target) and answer with the task's actions: the command can only ramp by 0.1 per
step, so each controller computes the command it wants and ramps the *pending* command (the
one already sent, applied from the next step on) toward it: up where the wish is above it,
down otherwise. Gains are arrays broadcast over the wheels, so a search runs many candidate
settings side by side as wheels of one environment.

- ``PID``: u = -(kp pos + ki sum(pos) + kd vel), clipped to +-limit; the integral is clamped
  (anti-windup) and reset when the error changes sign.
- ``BangBang``: full command toward the target while the wheel's speed toward it is below a
  braking curve ``sqrt(2 decel d)`` of the distance left ``d`` (predicted ``lead`` steps
  ahead, over the actuation delay), full command against the motion above the curve, and zero
  command inside a hold zone around the target.

``tune`` searches the gains on starts drawn from a training seed (never the evaluation's):
the most successes, then the fewest steps to the goal.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.env import GolfCartVecEnv
from simulator.evaluation import EVAL_SEED, fixed_starts
from simulator.rollout import run_episodes

TUNING_SEED = 1
"""Seed of the starts gains are tuned on (the evaluation uses ``simulator.evaluation.EVAL_SEED``)."""


def ramp_toward(wish: np.ndarray, pending: np.ndarray) -> np.ndarray:
    """The action that moves the pending command toward the wished one (1: up)."""
    return (wish > pending).astype(np.int64)


@dataclass
class PID:
    """Position PID whose output is quantised to the task's +-0.1 ramp."""

    kp: np.ndarray | float = 4.0
    """Command per revolution of error."""
    ki: np.ndarray | float = 0.0
    """Command per revolution-step of summed error."""
    kd: np.ndarray | float = 40.0
    """Command per revolution/step of velocity."""
    limit: np.ndarray | float = 1.0
    """Largest command asked for."""
    windup: np.ndarray | float = 1.0
    """Bound on the integral's contribution to the command (anti-windup)."""

    def __post_init__(self) -> None:
        self._integral = np.zeros(1)

    def reset(self, n: int) -> None:
        self._integral = np.zeros(n)

    def act(self, states: np.ndarray) -> np.ndarray:
        pos, vel, pending = states[:, 0], states[:, 1], states[:, 3]
        integral = np.where(self._integral * pos < 0, 0.0, self._integral + pos)  # reset on a sign change
        bound = self.windup / np.maximum(self.ki, 1e-12)
        self._integral = np.clip(integral, -bound, bound)
        wish = np.clip(-(self.kp * pos + self.ki * self._integral + self.kd * vel), -self.limit, self.limit)
        return ramp_toward(wish, pending)


@dataclass
class BangBang:
    """Full command toward the target below a braking curve, against the motion above it."""

    decel: np.ndarray | float = 0.002
    """Braking deceleration the curve assumes (rev/step^2)."""
    lead: np.ndarray | float = 2.0
    """Steps the position is predicted ahead (the actuation delay)."""
    drive: np.ndarray | float = 0.8
    """Command while driving toward the target."""
    brake: np.ndarray | float = 0.8
    """Command against the motion while braking."""
    hold: np.ndarray | float = 0.03
    """Inside |pos| < hold the wish is zero command (the goal is |pos| < 0.05)."""

    def reset(self, n: int) -> None:
        pass

    def act(self, states: np.ndarray) -> np.ndarray:
        pos, vel, pending = states[:, 0], states[:, 1], states[:, 3]
        ahead = pos + self.lead * vel                          # where the wheel is when a command bites
        distance = np.abs(ahead)
        toward = -np.sign(ahead)                               # direction of the target
        speed_toward = vel * toward                            # > 0: moving toward it
        curve = np.sqrt(2.0 * self.decel * distance)
        wish = np.where(speed_toward < curve, toward * self.drive, -toward * self.brake)
        wish = np.where(distance < self.hold, 0.0, wish)
        return ramp_toward(wish, pending)


def _evaluate_settings(make, candidates: list[dict], dynamics: Dynamics, starts: np.ndarray,
                       task: TaskSettings) -> tuple[np.ndarray, np.ndarray]:
    """(success rate, mean steps to goal over successes) of each candidate, all run side by side."""
    k = len(starts)
    names = candidates[0].keys()
    gains = {name: np.repeat([c[name] for c in candidates], k).astype(np.float64) for name in names}
    controller = make(**gains)
    env = GolfCartVecEnv(dynamics, len(candidates) * k, task, seed=EVAL_SEED + 1, noise_keys=np.tile(np.arange(k), len(candidates)))
    controller.reset(env.n)
    played = run_episodes(env, lambda states, t: controller.act(states), np.tile(starts, len(candidates)),
                          with_pending=True)
    success = played.success(task.episode_steps, task).reshape(len(candidates), k)
    steps = played.steps_to_goal(task.episode_steps, task).reshape(len(candidates), k)
    solved = success.sum(axis=1)
    mean_steps = np.where(solved > 0, np.where(success, steps, 0.0).sum(axis=1) / np.maximum(solved, 1), np.inf)
    return success.mean(axis=1), mean_steps


SEARCH_SPACES: dict[str, dict[str, tuple[float, float, bool]]] = {
    "pid": {"kp": (0.5, 30.0, True), "ki": (0.0, 0.5, False), "kd": (2.0, 400.0, True), "limit": (0.3, 1.0, False),
            "windup": (0.0, 0.8, False)},
    "bang_bang": {"decel": (0.0002, 0.01, True), "lead": (0.0, 6.0, False), "drive": (0.3, 1.0, False),
                  "brake": (0.3, 1.0, False), "hold": (0.0, 0.05, False)},
}
"""Per controller and gain: (low, high, log-uniform)."""
CONTROLLERS = {"pid": PID, "bang_bang": BangBang}


def tune(name: str, dynamics: Dynamics, task: TaskSettings = TaskSettings(), rounds: int = 4, candidates: int = 64,
         starts: int = 50, seed: int = TUNING_SEED) -> tuple[dict, dict]:
    """Random search, then searches narrowed around the best, on starts from ``seed``.

    Returns the best gains and what they scored on the tuning starts. The score ranks success
    first and steps to the goal second.
    """
    space = SEARCH_SPACES[name]
    make = CONTROLLERS[name]
    rng = np.random.default_rng(seed)
    tuning_starts = fixed_starts(starts, seed=seed, task=task)
    best, best_score = None, (-1.0, np.inf)
    default = {f.name: getattr(make(), f.name) for f in fields(make) if f.name in space}
    for round_ in range(rounds):
        width = 1.0 / (2 ** round_)  # the fraction of the range sampled around the best
        pool = [default] if best is None else [best]
        for _ in range(candidates - 1):
            candidate = {}
            for gain, (low, high, log) in space.items():
                a, b = (np.log(low), np.log(high)) if log else (low, high)
                if best is None:
                    value = rng.uniform(a, b)
                else:
                    centre = np.log(best[gain]) if log else best[gain]
                    value = np.clip(centre + rng.uniform(-0.5, 0.5) * width * (b - a), a, b)
                candidate[gain] = float(np.exp(value) if log else value)
            pool.append(candidate)
        success, steps = _evaluate_settings(make, pool, dynamics, tuning_starts, task)
        for candidate, s, m in zip(pool, success, steps):
            if (s, -m) > (best_score[0], -best_score[1]):
                best, best_score = candidate, (float(s), float(m))
    return best, {"success_rate": best_score[0], "mean_steps_to_goal": best_score[1], "starts": starts,
                  "starts_seed": seed, "candidates": rounds * candidates}
