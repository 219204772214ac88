"""Exploration schedules and start-position strategies of the paper's sweeps.

Every schedule is a plain function of the episode index (0-based) and the run length, so its
values can be tabled and tested; none of them keeps state.

Exploration (probability of replacing the greedy action by a uniformly random one):

| name          | epsilon at episode e of E                     |
|---------------|-----------------------------------------------|
| none          | 0                                             |
| constant_2    | 0.02                                          |
| constant_10   | 0.10                                          |
| linear        | 1 - 0.95 e / (E - 1): 100 % down to 5 %        |
| exponential   | 0.05 ** (e / (E - 1)): 100 % down to 5 %       |

Start positions (error to the target, clipped to [-0.5, 0.5]):

| name                | draw                                                            |
|---------------------|-----------------------------------------------------------------|
| gaussian_0.15       | N(0, 0.15)                                                      |
| gaussian_0.3        | N(0, 0.3)                                                       |
| uniform             | U(-0.5, 0.5)                                                    |
| curriculum_linear   | U(-l, l), l growing linearly to 0.5 at ``full_at`` of the run   |
| curriculum_exponential | U(-l, l), l = 0.5 exp(rate (e + 1 - full_at E)), capped at 0.5   |

The authors' exponential curriculum is ``min(0.5, exp(e + 1) / (0.5 exp(200)))``: rate 1 per
episode, reaching the full range near episode 200 of 300; ``rate`` and ``full_at`` default to
that (a smaller rate, e.g. 0.023, grows the range gradually from 0.005 instead).
"""

from __future__ import annotations

import numpy as np

EXPLORATIONS = ("none", "constant_2", "constant_10", "linear", "exponential")
STARTS = ("gaussian_0.15", "gaussian_0.3", "uniform", "curriculum_linear", "curriculum_exponential")
FINAL_EPSILON = 0.05


def epsilon(schedule: str, episode: int, episodes: int) -> float:
    """Exploration probability for ``episode`` (0-based) of a run of ``episodes``; past the run's
    end (a learner that keeps receiving episodes) the last value holds."""
    progress = min(episode / max(episodes - 1, 1), 1.0)
    if schedule == "none":
        return 0.0
    if schedule == "constant_2":
        return 0.02
    if schedule == "constant_10":
        return 0.10
    if schedule == "linear":
        return 1.0 - (1.0 - FINAL_EPSILON) * progress
    if schedule == "exponential":
        return FINAL_EPSILON ** progress
    raise ValueError(f"unknown exploration schedule '{schedule}'; choose one of {', '.join(EXPLORATIONS)}")


def start_limit(strategy: str, episode: int, episodes: int, full_range: float = 0.5, full_at: float = 2 / 3,
                rate: float = 1.0) -> float:
    """Half-width of the start range a curriculum allows at ``episode``; full_range for the others."""
    full_episode = max(full_at * episodes, 1.0)
    if strategy == "curriculum_linear":
        return full_range * min((episode + 1) / full_episode, 1.0)
    if strategy == "curriculum_exponential":
        return full_range * float(np.exp(min(rate * (episode + 1 - full_episode), 0.0)))
    if strategy in STARTS:
        return full_range
    raise ValueError(f"unknown start strategy '{strategy}'; choose one of {', '.join(STARTS)}")


def start_position(strategy: str, episode: int, episodes: int, rng: np.random.Generator,
                   full_range: float = 0.5, full_at: float = 2 / 3, rate: float = 1.0) -> float:
    """One start position (error to the target) for ``episode``."""
    if strategy.startswith("gaussian_") and strategy in STARTS:
        std = float(strategy.split("_", 1)[1])
        return float(np.clip(rng.normal(0.0, std), -full_range, full_range))
    limit = start_limit(strategy, episode, episodes, full_range, full_at, rate)
    return float(rng.uniform(-limit, limit))


def exploration_draws(rng: np.random.Generator, steps: int, eps: float, run: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Which of ``steps`` steps explore, and the random action each exploring step takes.

    ``run`` 1 is plain epsilon-greedy: each step explores with probability ``eps``. With ``run``
    > 1 an exploring step starts a run of 1..run steps (uniform) that repeat one random action
    (temporally extended epsilon-greedy, Dabney et al. 2021): single random actions only jiggle
    the +-0.1 ramp, a run can ramp the command through the breakaway level. Runs start with
    probability ``eps / mean run length``, so about ``eps`` of the steps still explore.
    """
    if run <= 1:
        return rng.random(steps) < eps, rng.integers(0, 2, steps)
    explore = np.zeros(steps, dtype=bool)
    actions = np.zeros(steps, dtype=np.int64)
    starts = rng.random(steps) < eps / ((run + 1) / 2)
    lengths = rng.integers(1, run + 1, steps)
    chosen = rng.integers(0, 2, steps)
    t = 0
    while t < steps:
        if starts[t]:
            end = min(steps, t + int(lengths[t]))
            explore[t:end], actions[t:end] = True, chosen[t]
            t = end
        else:
            t += 1
    return explore, actions
