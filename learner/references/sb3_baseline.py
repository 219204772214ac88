"""What an RL user would pick instead of NFQ: Stable-Baselines3 DQN on the project's Gymnasium env.

Plain settings (SB3's defaults for DQN, an MLP on the paper's 3-feature observation), the same
interaction budget as NFQ (300 episodes of 250 steps: 75,000 steps), starts uniform over the
task's range. Stable-Baselines3 is an optional extra (``pip install -e '.[bench]'``), never a
dependency of the package: ``available()`` says whether it is installed.
"""

from __future__ import annotations

import importlib.util

import numpy as np

from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.env import GolfCartEnv

BUDGET_STEPS = 75_000
"""Environment steps of training: NFQ's 300 episodes of 250 steps."""


def available() -> bool:
    """Whether stable-baselines3 can be imported here."""
    return importlib.util.find_spec("stable_baselines3") is not None


class DQNController:
    """A trained SB3 DQN acting greedily (a ``simulator.evaluation.Controller``)."""

    def __init__(self, model):
        self.model = model

    def reset(self, n: int) -> None:
        pass

    def act(self, states: np.ndarray) -> np.ndarray:
        actions, _ = self.model.predict(np.asarray(states[:, :3], dtype=np.float64), deterministic=True)
        return np.asarray(actions, dtype=np.int64).reshape(-1)


def train_dqn(dynamics: Dynamics, seed: int, task: TaskSettings = TaskSettings(), steps: int = BUDGET_STEPS) -> DQNController:
    """SB3 DQN with its default settings, ``steps`` environment steps, one torch thread."""
    import torch
    from stable_baselines3 import DQN

    torch.set_num_threads(1)
    env = GolfCartEnv(dynamics, task)
    env.reset(seed=seed)
    model = DQN("MlpPolicy", env, seed=seed, device="cpu", verbose=0)
    model.learn(total_timesteps=steps)
    return DQNController(model)
