"""Greedy evaluation from 100 fixed start positions (the policy file: ``protocol.policy_file``)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from protocol.policy import DEFAULT_FEATURES, GreedyPolicy, QNetwork, Weights
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.env import GolfCartVecEnv
from simulator.rollout import Episodes, run_episodes


class Controller(Protocol):
    """Anything that steers wheels: plain numpy, one call per control step for n wheels at once."""

    def reset(self, n: int) -> None:
        """Start an episode for ``n`` wheels (clears integrators, step counters)."""

    def act(self, states: np.ndarray) -> np.ndarray:
        """(n,) actions (0 or 1) for (n, 4) rows (pos, vel, voltage, pending): ``protocol.policy.FEATURES``."""


class GreedyController:
    """One Q network's greedy policy as a ``Controller`` (for loops that hand it 4-wide rows)."""

    def __init__(self, weights: Weights, input_scale=None, features: Sequence[str] = DEFAULT_FEATURES):
        stacked = [(np.asarray(w)[None], np.asarray(b)[None, None, :]) for w, b in weights]
        scale = None if input_scale is None else np.asarray(input_scale, np.float32)[None]
        self.policy = GreedyPolicy(stacked, scale, features)

    def reset(self, n: int) -> None:
        pass

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.policy(np.asarray(states)[None, :, self.policy.columns])[0]


PolicyLearner = Callable[[Dynamics, int, int], QNetwork]
"""Learns a greedy policy in a simulator: ``(dynamics, episodes, seed) -> QNetwork``. Whoever needs
one (the gap diagnosis) is handed it by the command that wires the layers together
(``deploy.gap``: ``learner.core.loop.learn_policy``), so that the simulator never imports the learner."""


EVAL_SEED = 20210507
EVAL_STARTS = 100


def fixed_starts(n: int = EVAL_STARTS, seed: int = EVAL_SEED, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """The evaluation's start positions: uniform in [-0.5, 0.5] from a fixed seed."""
    return np.random.default_rng(seed).uniform(-task.start_range, task.start_range, n)


@dataclass
class Evaluation:
    success_rate: float
    """Fraction of episodes in the goal set at step 250 (the paper's success)."""
    mean_steps_to_goal: float
    """Mean steps until the wheel entered the goal set for good, over successful episodes."""
    mean_cost: float
    """Mean summed cost per episode."""
    failures: int
    """Episodes that ended in the forbidden set."""
    episodes: int

    def as_dict(self) -> dict:
        return asdict(self)


Chooser = Callable[[GreedyPolicy, np.ndarray], np.ndarray]
"""How networks that do not act greedily choose: ``(policy, rows) -> actions``, rows (lanes, k, 4) in
``protocol.policy.FEATURES`` order, actions (lanes, k) (the learner's lookahead)."""


def greedy_episodes(policies: list[Weights], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                    starts: np.ndarray | None = None, scales: list | None = None,
                    features: Sequence[str] = DEFAULT_FEATURES, chooser: Chooser | None = None) -> Episodes:
    """Every policy run greedily (or as ``chooser`` says) from every start in one batch; wheel i*k + j
    is policy i, start j."""
    starts = fixed_starts(task=task) if starts is None else np.asarray(starts, dtype=np.float64)
    lanes, k = len(policies), len(starts)
    stacked = [(np.stack([p[layer][0] for p in policies]), np.stack([p[layer][1] for p in policies])[:, None, :])
               for layer in range(len(policies[0]))]
    policy = GreedyPolicy(stacked, None if scales is None else np.asarray(scales, np.float32), features)
    # the same noise for every evaluation, and from start j the same for every policy beside it
    env = GolfCartVecEnv(dynamics, lanes * k, task, seed=EVAL_SEED, noise_keys=np.tile(np.arange(k), lanes))
    if chooser is not None:
        return run_episodes(env, lambda states, t: chooser(policy, states.reshape(lanes, k, 4)).reshape(-1),
                            np.tile(starts, lanes), with_pending=True)
    if tuple(features) == DEFAULT_FEATURES:  # the paper's state: no column selection on the acting path
        return run_episodes(env, lambda states, t: policy(states.reshape(lanes, k, 3)).reshape(-1), np.tile(starts, lanes))
    width = len(policy.columns)
    return run_episodes(env, lambda states, t: policy(states[:, policy.columns].reshape(lanes, k, width)).reshape(-1),
                        np.tile(starts, lanes), with_pending=True)


def evaluations_of(played: Episodes, lanes: int, task: TaskSettings) -> list[Evaluation]:
    """One Evaluation per lane of ``played``, whose wheels are ``lanes`` blocks of equal size."""
    success = played.success(task.episode_steps, task).reshape(lanes, -1)
    steps = played.steps_to_goal(task.episode_steps, task).reshape(lanes, -1)
    cost = played.total_cost.reshape(lanes, -1)
    failures = (played.terminal.any(axis=0)).reshape(lanes, -1)
    results = []
    for lane in range(lanes):
        reached = steps[lane][~np.isnan(steps[lane])]
        results.append(Evaluation(
            success_rate=float(success[lane].mean()),
            mean_steps_to_goal=float(reached.mean()) if reached.size else float("nan"),
            mean_cost=float(cost[lane].mean()), failures=int(failures[lane].sum()), episodes=success.shape[1]))
    return results


def evaluate(policies: list[Weights], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
             starts: np.ndarray | None = None, scales: list | None = None,
             features: Sequence[str] = DEFAULT_FEATURES) -> list[Evaluation]:
    """Run each policy greedily from every start at once; one Evaluation per policy."""
    return evaluations_of(greedy_episodes(policies, dynamics, task, starts, scales, features), len(policies), task)


def controller_episodes(controller: Controller, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                        starts: np.ndarray | None = None) -> Episodes:
    """A controller (``learner.references.controllers.Controller``) run from every start at once, as ``greedy_episodes``."""
    starts = fixed_starts(task=task) if starts is None else np.asarray(starts, dtype=np.float64)
    env = GolfCartVecEnv(dynamics, len(starts), task, seed=EVAL_SEED)
    controller.reset(len(starts))
    return run_episodes(env, lambda states, t: controller.act(states), starts, with_pending=True)


def evaluate_controller(controller: Controller, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                        starts: np.ndarray | None = None) -> Evaluation:
    """The same figures as ``evaluate`` for any controller acting on (pos, vel, voltage, pending) rows."""
    return evaluations_of(controller_episodes(controller, dynamics, task, starts), 1, task)[0]
