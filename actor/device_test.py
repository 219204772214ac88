"""A policy's greedy test on a device: the cart itself (or anything speaking the firmware's protocol).

From each start the wheel is driven there and left to settle (``CartEnvironment.begin``, as
between the actor's episodes), then the policy acts without exploration for an episode of the
task's 250 steps; the figures are the simulator evaluation's, computed the same way
(``simulator.rollout.Episodes``: success = in the goal set at the last step, steps to goal =
steps until it entered the goal for good, failures = episodes that entered the forbidden set).

| figure                    | meaning                                                          |
|---------------------------|------------------------------------------------------------------|
| ``success_rate``          | share of the starts that ended in the goal set                   |
| ``mean_steps_to_goal``    | over the successes                                               |
| ``failures``              | episodes that entered the forbidden set (the motor answered 0)   |
| ``starts``                | episodes run                                                     |
| ``start_error``           | mean distance between a requested start and where the wheel settled |
| ``late_steps``            | steps whose status came late (the firmware's window)             |

A device that goes away mid-test (``DeviceLost``) ends it: the figures cover the episodes run, and
``lost`` says why.
"""

from __future__ import annotations

import logging
import time
from dataclasses import asdict, dataclass

import numpy as np

from actor.driver import SerialCart
from actor.environments import CartEnvironment, DeviceLost
from actor.realtime import enter_realtime
from protocol.policy import QNetwork
from protocol.task import TaskSettings
from simulator.rollout import Episodes

log = logging.getLogger(__name__)

DEVICE_STARTS = 20
"""Starts of the default test (the first of the evaluation's fixed starts)."""


@dataclass
class DeviceEvaluation:
    success_rate: float
    mean_steps_to_goal: float
    failures: int
    starts: int
    start_error: float
    late_steps: int
    seconds: float
    lost: str | None = None

    def as_dict(self) -> dict:
        return asdict(self)


def greedy_on_device(port: str, network: QNetwork, starts: np.ndarray, task: TaskSettings = TaskSettings(),
                     priority: int = 0) -> DeviceEvaluation:
    """Run ``network`` greedily on the device at ``port`` from every start (see the module doc);
    ``priority`` > 0 runs the loop at that SCHED_FIFO priority where permitted."""
    if priority > 0:
        log.info("device test: %s", enter_realtime(priority))
    policy = network.policy()
    began = time.monotonic()
    env = CartEnvironment(SerialCart(port), task)
    steps, n = task.episode_steps, len(starts)
    states, next_states = np.zeros((steps, n, 3)), np.zeros((steps, n, 3))
    pending, actions = np.zeros((steps, n)), np.zeros((steps, n), dtype=np.int64)
    costs, terminal, live = np.zeros((steps, n)), np.zeros((steps, n), dtype=bool), np.zeros((steps, n), dtype=bool)
    start_error, run, lost = [], 0, None
    try:
        env.connect()
        for episode, start in enumerate(starts):
            first = env.begin(np.array([0]), np.array([start]))
            start_error.append(abs(float(first[0, 0]) - float(start)))
            for t in range(steps):
                row = env.states()
                action = int(policy(row[None, :, policy.columns])[0, 0])
                outcome = env.step(np.array([action]))
                live[t, episode] = True
                states[t, episode], pending[t, episode], actions[t, episode] = row[0, :3], row[0, 3], action
                costs[t, episode], next_states[t, episode] = outcome.costs[0], outcome.next_states[0, :3]
                terminal[t, episode] = outcome.end[0] == 1
                if outcome.end[0]:
                    break
            run += 1
    except DeviceLost as error:
        lost = str(error)
        log.error("device test: the device went away after %d episodes: %s", run, error)
    finally:
        env.stop()
    played = Episodes(states[:, :run], pending[:, :run], actions[:, :run], costs[:, :run], next_states[:, :run],
                      terminal[:, :run], live[:, :run], np.zeros(run))
    success = played.success(steps, task)
    to_goal = played.steps_to_goal(steps, task)
    reached = to_goal[~np.isnan(to_goal)]
    return DeviceEvaluation(success_rate=float(success.mean()) if run else float("nan"),
                            mean_steps_to_goal=float(reached.mean()) if reached.size else float("nan"),
                            failures=int(terminal.any(axis=0)[:run].sum()), starts=run,
                            start_error=float(np.mean(start_error)) if start_error else float("nan"),
                            late_steps=int(env.late_steps), seconds=round(time.monotonic() - began, 1), lost=lost)
