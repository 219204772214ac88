"""A numba version of the fused fit kernel (learner/core/fused.c), for the side-by-side measurement only.

Same computation as ``fused_loss_grad``: per lane, the weighted squared error of a sigmoid MLP
(a sigmoid after every layer) over all rows, and its gradient laid out like
``StackedMLP.flat`` (per layer: weight (fan_out, fan_in) row-major, then bias). Rows go
through in blocks that stay in cache, forward and backward, float32 activations with float64
gradient sums, like the C kernel. Imported by ``tests/bench/nfq_iteration_cost.py`` when numba
is installed (the optional ``bench`` extra); the package itself does not use it (README: "The fit
kernel").
"""

from __future__ import annotations

import numba
import numpy as np

BLOCK = 256
MAX_WIDTH = 16


def _lane(widths, flat, x, target, weight, grad):
    layers = len(widths) - 1
    offsets = np.zeros(layers + 1, dtype=np.int64)
    for l in range(layers):
        offsets[l + 1] = offsets[l] + widths[l + 1] * (widths[l] + 1)
    rows = x.shape[1]
    h = np.zeros((layers + 1, MAX_WIDTH, BLOCK), dtype=np.float32)
    delta = np.zeros((MAX_WIDTH, BLOCK), dtype=np.float32)
    below = np.zeros((MAX_WIDTH, BLOCK), dtype=np.float32)
    total = np.zeros(offsets[layers], dtype=np.float64)
    loss = 0.0
    for start in range(0, rows, BLOCK):
        count = min(BLOCK, rows - start)
        for i in range(widths[0]):
            for r in range(count):
                h[0, i, r] = x[i, start + r]
        for l in range(layers):
            fan_in, fan_out = widths[l], widths[l + 1]
            w = offsets[l]
            b = w + fan_out * fan_in
            for o in range(fan_out):
                for r in range(count):
                    h[l + 1, o, r] = flat[b + o]
                for i in range(fan_in):
                    wi = flat[w + o * fan_in + i]
                    for r in range(count):
                        h[l + 1, o, r] += wi * h[l, i, r]
                for r in range(count):
                    h[l + 1, o, r] = np.float32(1.0) / (np.float32(1.0) + np.exp(-h[l + 1, o, r]))
        for r in range(count):
            y = h[layers, 0, r]
            error = y - target[start + r]
            weighted = weight[start + r] * error
            loss += weighted * error
            delta[0, r] = np.float32(2.0) * weighted * y * (np.float32(1.0) - y)
        for l in range(layers - 1, -1, -1):
            fan_in, fan_out = widths[l], widths[l + 1]
            w = offsets[l]
            b = w + fan_out * fan_in
            for o in range(fan_out):
                s = np.float32(0.0)
                for r in range(count):
                    s += delta[o, r]
                total[b + o] += s
            for i in range(fan_in):
                for r in range(count):
                    below[i, r] = 0.0
                for o in range(fan_out):
                    s = np.float32(0.0)
                    for r in range(count):
                        s += delta[o, r] * h[l, i, r]
                    total[w + o * fan_in + i] += s
                    if l:
                        wi = flat[w + o * fan_in + i]
                        for r in range(count):
                            below[i, r] += wi * delta[o, r]
            if l:
                for i in range(fan_in):
                    for r in range(count):
                        hv = h[l, i, r]
                        delta[i, r] = below[i, r] * hv * (np.float32(1.0) - hv)
    for p in range(offsets[layers]):
        grad[p] = total[p]
    return loss


def _compile(fastmath: bool):
    lane = numba.njit(fastmath=fastmath)(_lane)  # no cache: the two variants would share one entry

    @numba.njit
    def loss_grad(widths, flat, x, target, weight, loss, grad):
        for index in range(flat.shape[0]):
            loss[index] = lane(widths, flat[index], x[index], target[index], weight[index], grad[index])
    return loss_grad


KERNELS = {"numba": _compile(False), "numba_fastmath": _compile(True)}
"""``numba``: the C kernel's semantics (no reassociation); ``numba_fastmath``: LLVM may reorder sums and
vectorise the exponential, so sums depend on the CPU's vector width, as the C kernel's do."""


def loss_and_gradients(sizes: tuple[int, ...], flat: np.ndarray, x: np.ndarray, target: np.ndarray,
                       row_weight: np.ndarray, variant: str = "numba") -> tuple[np.ndarray, np.ndarray]:
    """(lanes,) loss and (lanes, parameters) gradient, like ``learner.core.fused.Kernel.loss_and_gradients``."""
    lanes = flat.shape[0]
    loss = np.empty(lanes, dtype=np.float32)
    grad = np.empty_like(flat)
    KERNELS[variant](np.asarray(sizes, dtype=np.int64), flat, x, target, row_weight, loss, grad)
    return loss, grad
