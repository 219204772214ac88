"""What a simulator of the wheel must provide: one control step for many wheels at once.

Both the 1-nearest-neighbour model of the paper and the physics plant implement
``Dynamics``; the environments in ``simulator.env`` wrap either of them with the task's
actuation delay, cost and termination, so every simulator offers the same interface.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from simulator.noise import WheelNoise


@dataclass
class StepResult:
    """Where n wheels are one control step later."""

    next_pos: np.ndarray
    """(n,) absolute wheel position, fractions of a circle."""
    next_vel: np.ndarray
    """(n,) position change over the step."""
    distance: np.ndarray
    """(n,) how far the model is from anything it was built on (0 for a physics plant)."""


class Dynamics(ABC):
    """Advances wheels by one 20 ms control step.

    ``states`` are absolute (pos, vel, voltage) rows where voltage is the command applied over
    the coming step; ``actions`` are the actions chosen in those states. A stateful model
    (one with hidden state such as motor current or chain slack) keeps one slot per wheel,
    addressed by ``index``.
    """

    def reset(self, index: np.ndarray, pos: np.ndarray, noise: WheelNoise) -> None:
        """Put the wheels in slots ``index`` at rest at absolute positions ``pos``; a stochastic model
        draws for slot ``i`` from ``noise``'s stream of wheel ``i`` from now on."""

    @abstractmethod
    def step(self, states: np.ndarray, actions: np.ndarray, index: np.ndarray) -> StepResult:
        """One control step for the wheels in slots ``index``."""
