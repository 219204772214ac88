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
The numpy forward pass gives the same numbers as the torch one, so an actor can act without torch.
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

Weights = list[tuple[np.ndarray, np.ndarray]]
"""One network: per layer (W of shape (fan_in, fan_out), b of shape (fan_out,))."""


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


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # the tanh form never overflows, so no error-state juggling on the acting path
    return 0.5 + 0.5 * np.tanh(0.5 * x)


def forward_numpy(weights: Weights, inputs: np.ndarray) -> np.ndarray:
    """Q values for (n, 4) rows of (pos, vel, voltage, action); returns shape (n,)."""
    h = np.asarray(inputs, dtype=np.float32)
    for w, b in weights:
        h = _sigmoid(h @ w + b)
    return h[..., 0]


def q_values_numpy(weights: Weights, states: np.ndarray) -> np.ndarray:
    """(n, 2) Q values of both actions for (n, 3) states."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float32))
    n = len(states)
    inputs = np.empty((n, 2, 4), dtype=np.float32)
    inputs[:, :, :3] = states[:, None, :]
    inputs[:, 0, 3] = 0.0
    inputs[:, 1, 3] = 1.0
    return forward_numpy(weights, inputs.reshape(2 * n, 4)).reshape(n, 2)


def greedy_actions_numpy(weights: Weights, states: np.ndarray) -> np.ndarray:
    """The cost-minimising action per state (ties go to action 0)."""
    q = q_values_numpy(weights, states)
    return (q[:, 1] < q[:, 0]).astype(np.int64)


class StackedGreedyPolicy:
    """Greedy actions of ``lanes`` networks in numpy: lane i acts on rows ``states[i]``.

    Acting runs one state at a time, so the cost is numpy's per-call overhead, not
    arithmetic. The layers are rewritten once so that each is a single ``tanh(t @ A + c)``
    on t = tanh(z / 2) = 2 sigmoid(z) - 1, and the first layer's action input becomes a
    per-action offset: half the calls of the plain forward pass, the same function.
    """

    def __init__(self, stacked: list[tuple[np.ndarray, np.ndarray]], scale: np.ndarray | None = None):
        layers = [(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)) for w, b in stacked]
        self.lanes = layers[0][0].shape[0]
        scale = (np.ones((self.lanes, 3)) if scale is None
                 else np.broadcast_to(np.asarray(scale, np.float64), (self.lanes, 3)))
        w0, b0 = layers[0]                                    # (lanes, 4, h), (lanes, 1, h)
        # 0.5 z0 = 0.5 (scale * s) @ W0[:3] + 0.5 (b0 + a W0[3])
        self.first = np.ascontiguousarray(0.5 * w0[:, :3, :] * scale[:, :, None], dtype=np.float32)
        self.offsets = np.ascontiguousarray(0.5 * (b0 + np.stack([np.zeros_like(w0[:, 3, :]), w0[:, 3, :]], axis=1)),
                                            dtype=np.float32)[:, None, :, :]          # (lanes, 1, 2, h)
        # sigmoid(z) = 0.5 + 0.5 t, so 0.5 z' = t @ (0.25 W) + 0.5 b + 0.25 sum_rows(W)
        self.rest = [(np.ascontiguousarray(0.25 * w, dtype=np.float32)[:, None, :, :],
                      np.ascontiguousarray(0.5 * b + 0.25 * w.sum(axis=1, keepdims=True), dtype=np.float32)[:, None, :, :])
                     for w, b in layers[1:]]

    def _output_tanh(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k, 2) of tanh(z_out / 2) for (lanes, k, 3) states; monotonic in Q."""
        t = np.tanh((np.asarray(states, dtype=np.float32) @ self.first)[:, :, None, :] + self.offsets)
        for a, c in self.rest:
            t = np.tanh(t @ a + c)
        return t[..., 0]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k, 2) Q values for (lanes, k, 3) states."""
        return 0.5 + 0.5 * self._output_tanh(states)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k) greedy actions for (lanes, k, 3) states (ties go to action 0)."""
        t = self._output_tanh(states)
        return (t[..., 1] < t[..., 0]).astype(np.int64)
