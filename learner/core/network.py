"""The Q network: a tiny sigmoid MLP over (pos, vel, voltage, action), in torch and numpy.

Sizes of the paper, by parameter count, with the authors' layer shapes:

| parameters | layers      |
|------------|-------------|
| 39         | 4-4-3-1     |
| 61         | 4-5-5-1     |
| 91         | 4-8-5-1     |
| 121        | 4-8-8-1     |
| 171        | 4-10-10-1   |

A sigmoid follows every layer, so Q lies in (0, 1) (costs are in [0, 1]); weights and biases
start uniform in [-0.5, 0.5]. The learner trains ``lanes`` independent networks at once (one per
seed or configuration) as stacked tensors, so one batched matrix product serves them all.
The numpy forward pass that actors use (``protocol.policy``) gives the same numbers as the torch
one, so an actor can act without torch.
"""

from __future__ import annotations

import numpy as np

ARCHITECTURES: dict[int, tuple[int, ...]] = {
    39: (4, 4, 3, 1),
    61: (4, 5, 5, 1),
    91: (4, 8, 5, 1),
    121: (4, 8, 8, 1),
    171: (4, 10, 10, 1),
}
INIT_RANGE = 0.5

from protocol.policy import Weights


def layer_sizes(parameters: int) -> tuple[int, ...]:
    """The layer shape for a paper parameter count (39, 61, 91, 121 or 171)."""
    if parameters not in ARCHITECTURES:
        raise ValueError(f"unknown network size {parameters}; choose one of {sorted(ARCHITECTURES)}")
    return ARCHITECTURES[parameters]


def count_parameters(sizes: tuple[int, ...]) -> int:
    return sum(fan_in * fan_out + fan_out for fan_in, fan_out in zip(sizes[:-1], sizes[1:]))


def init_weights(sizes: tuple[int, ...], rng: np.random.Generator, lanes: int = 1) -> list[tuple[np.ndarray, np.ndarray]]:
    """Stacked float32 weights for ``lanes`` networks: W (lanes, fan_in, fan_out), b (lanes, 1, fan_out)."""
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        weight = rng.uniform(-INIT_RANGE, INIT_RANGE, (lanes, fan_in, fan_out)).astype(np.float32)
        bias = rng.uniform(-INIT_RANGE, INIT_RANGE, (lanes, 1, fan_out)).astype(np.float32)
        layers.append((weight, bias))
    return layers


def lane_weights(stacked: list[tuple[np.ndarray, np.ndarray]], lane: int) -> Weights:
    """One network's weights out of a stack, in the plain (W, b) form."""
    return [(np.array(w[lane]), np.array(b[lane, 0])) for w, b in stacked]
