"""The policy every actor runs: greedy on a Q network, evaluated in numpy (no torch needed).

This is part of the contract: a weight snapshot (``protocol.wire``) carries exactly what is
needed to build a ``GreedyPolicy``, and the learner acts in its own simulations with the same
class, so what an actor does with a snapshot is what the learner measured.

| item          | meaning                                                                          |
|---------------|----------------------------------------------------------------------------------|
| input         | the state features in ``features`` order (each times ``input_scale``), then the action (0 or 1) |
| features      | a subset of ``FEATURES``, in order: pos, vel, voltage, pending                   |
| layers        | W (fan_in, fan_out), b (fan_out,), float32; a sigmoid after every layer          |
| output        | one value per (state, action): a monotonic transform of the cost-to-go Q         |
| greedy action | the action with the smaller output (ties go to action 0)                         |

``pending`` is the command already sent, to be applied from the next step on (the actuation
delay: ``protocol.task``); ``voltage`` is the command being applied now.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

FEATURES = ("pos", "vel", "voltage", "pending")
"""State features a network may read; actors keep all four per step, in this order."""
DEFAULT_FEATURES = ("pos", "vel", "voltage")
"""The paper's state."""
VALUE_TRANSFORMS = ("identity", "sqrt", "log")
"""What a network's output may be fitted to: Q itself, its square root, or log(1 + 1000 Q); all
monotonic, so the greedy action is read off the outputs directly."""

Weights = list[tuple[np.ndarray, np.ndarray]]
"""One network: per layer (W of shape (fan_in, fan_out), b of shape (fan_out,))."""


@dataclass(frozen=True)
class QNetwork:
    """One learned Q network and how it reads states: what a policy file holds and a policy
    learner hands over (``simulator.evaluation.PolicyLearner``)."""

    weights: Weights
    input_scale: tuple[float, ...]
    features: tuple[str, ...] = DEFAULT_FEATURES
    meta: dict = field(default_factory=dict)
    """Free figures of how it was learned (e.g. ``training_successes``)."""

    def policy(self) -> "GreedyPolicy":
        """Its greedy policy (one lane)."""
        stacked = [(np.asarray(w)[None], np.asarray(b)[None, None, :]) for w, b in self.weights]
        return GreedyPolicy(stacked, np.asarray(self.input_scale, np.float32)[None], self.features)


def feature_columns(features: Sequence[str]) -> np.ndarray:
    """Column indices into a ``FEATURES``-ordered state row; unknown or repeated names raise."""
    unknown = [name for name in features if name not in FEATURES]
    if unknown or len(set(features)) != len(features) or not features:
        raise ValueError(f"features must be distinct names from {', '.join(FEATURES)}; got {list(features)}")
    return np.array([FEATURES.index(name) for name in features], dtype=np.int64)


def check_chain(weights: Weights, inputs: int) -> None:
    """Raise ValueError unless the layers chain from ``inputs`` + 1 (the action) to one output."""
    fan_in = inputs + 1
    for index, (w, b) in enumerate(weights):
        w, b = np.asarray(w), np.asarray(b)
        if w.ndim != 2 or w.shape[0] != fan_in or b.shape != (w.shape[1],):
            raise ValueError(f"layer {index} has weight {w.shape} and bias {b.shape}; expected weight ({fan_in}, n) "
                             "and bias (n,)")
        fan_in = w.shape[1]
    if fan_in != 1:
        raise ValueError(f"the network must end in one output, ends in {fan_in}")


def _sigmoid(x: np.ndarray) -> np.ndarray:
    # the tanh form never overflows, so no error-state juggling on the acting path
    return 0.5 + 0.5 * np.tanh(0.5 * x)


def forward_numpy(weights: Weights, inputs: np.ndarray) -> np.ndarray:
    """Outputs for (n, features + 1) rows of (state..., action); returns shape (n,)."""
    h = np.asarray(inputs, dtype=np.float32)
    for w, b in weights:
        h = _sigmoid(h @ w + b)
    return h[..., 0]


def q_values_numpy(weights: Weights, states: np.ndarray) -> np.ndarray:
    """(n, 2) outputs of both actions for (n, features) states."""
    states = np.atleast_2d(np.asarray(states, dtype=np.float32))
    n, width = states.shape
    inputs = np.empty((n, 2, width + 1), dtype=np.float32)
    inputs[:, :, :width] = states[:, None, :]
    inputs[:, 0, width] = 0.0
    inputs[:, 1, width] = 1.0
    return forward_numpy(weights, inputs.reshape(2 * n, width + 1)).reshape(n, 2)


def greedy_actions_numpy(weights: Weights, states: np.ndarray) -> np.ndarray:
    """The cost-minimising action per state (ties go to action 0)."""
    q = q_values_numpy(weights, states)
    return (q[:, 1] < q[:, 0]).astype(np.int64)


class GreedyPolicy:
    """Greedy actions of ``lanes`` networks in numpy: lane i acts on rows ``states[i]``.

    Acting runs one state at a time, so the cost is numpy's per-call overhead, not
    arithmetic. The layers are rewritten once so that each is a single ``tanh(t @ A + c)``
    on t = tanh(z / 2) = 2 sigmoid(z) - 1, and the first layer's action input becomes a
    per-action offset: half the calls of the plain forward pass, the same function.

    ``stacked`` holds W (lanes, fan_in, fan_out) and b (lanes, 1, fan_out) per layer; states
    are (lanes, k, len(features)) rows of the named features, unscaled.
    """

    def __init__(self, stacked: list[tuple[np.ndarray, np.ndarray]], scale: np.ndarray | None = None,
                 features: Sequence[str] = DEFAULT_FEATURES):
        self.features = tuple(features)
        self.columns = feature_columns(self.features)
        """Where this policy's features sit in a ``FEATURES``-ordered row."""
        width = len(self.features)
        layers = [(np.asarray(w, dtype=np.float64), np.asarray(b, dtype=np.float64)) for w, b in stacked]
        self.lanes = layers[0][0].shape[0]
        if layers[0][0].shape[1] != width + 1:
            raise ValueError(f"the first layer takes {layers[0][0].shape[1]} inputs; {width} features and the action "
                             f"make {width + 1}")
        scale = (np.ones((self.lanes, width)) if scale is None
                 else np.broadcast_to(np.asarray(scale, np.float64), (self.lanes, width)))
        w0, b0 = layers[0]                                    # (lanes, width + 1, h), (lanes, 1, h)
        # 0.5 z0 = 0.5 (scale * s) @ W0[:width] + 0.5 (b0 + a W0[width])
        self.first = np.ascontiguousarray(0.5 * w0[:, :width, :] * scale[:, :, None], dtype=np.float32)
        self.offsets = np.ascontiguousarray(0.5 * (b0 + np.stack([np.zeros_like(w0[:, width, :]), w0[:, width, :]], axis=1)),
                                            dtype=np.float32)[:, None, :, :]          # (lanes, 1, 2, h)
        # sigmoid(z) = 0.5 + 0.5 t, so 0.5 z' = t @ (0.25 W) + 0.5 b + 0.25 sum_rows(W)
        self.rest = [(np.ascontiguousarray(0.25 * w, dtype=np.float32)[:, None, :, :],
                      np.ascontiguousarray(0.5 * b + 0.25 * w.sum(axis=1, keepdims=True), dtype=np.float32)[:, None, :, :])
                     for w, b in layers[1:]]

    def _output_tanh(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k, 2) of tanh(z_out / 2) for (lanes, k, features) states; monotonic in Q."""
        t = np.tanh((np.asarray(states, dtype=np.float32) @ self.first)[:, :, None, :] + self.offsets)
        for a, c in self.rest:
            t = np.tanh(t @ a + c)
        return t[..., 0]

    def q_values(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k, 2) outputs for (lanes, k, features) states."""
        return 0.5 + 0.5 * self._output_tanh(states)

    def __call__(self, states: np.ndarray) -> np.ndarray:
        """(lanes, k) greedy actions for (lanes, k, features) states (ties go to action 0)."""
        t = self._output_tanh(states)
        return (t[..., 1] < t[..., 0]).astype(np.int64)
