"""Full-batch Rprop fitting of stacked sigmoid MLPs, with a hand-written backward pass.

The networks are tiny (at most 171 parameters) and the pattern sets large (up to ~10^5
rows), so an epoch is a handful of batched matrix products and element-wise sigmoids; the
autograd graph would only add overhead. Where the C compiler is available, the fused kernel
(learner/core/fused.py) does the same pass block by block in L1, several times faster; the torch
code here is the fallback and the reference. Each lane (one network) has its own rows (padded
with zero-weight rows to a common length), its own loss and its own Rprop state, and stops
on its own when its loss has converged.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from learner.core import fused


@dataclass(frozen=True)
class RpropSettings:
    """Rprop (the iRprop- variant torch uses) and when a fit stops."""

    initial_step: float = 0.01
    """Initial per-weight step size (torch's Rprop lr)."""
    eta_minus: float = 0.5
    """Step size factor after a gradient sign change."""
    eta_plus: float = 1.2
    """Step size factor while the gradient keeps its sign."""
    min_step: float = 1e-6
    max_step: float = 50.0
    max_epochs: int = 150
    """Upper bound on epochs per fit (the authors always ran exactly 150)."""
    min_epochs: int = 0
    """Epochs always run before the convergence test applies."""
    tolerance: float = 0.0
    """Stop a lane when its loss fell by less than this fraction over ``window`` epochs (0: never)."""
    window: int = 5
    weight_decay: float = 0.0
    """L2 penalty on every weight and bias (the loss gains ``weight_decay / 2 * |w|^2``; 0: none)."""


class StackedMLP:
    """``lanes`` sigmoid MLPs as stacked torch tensors, feature-major.

    Inside, weights are (lanes, fan_out, fan_in) and activations (lanes, features, rows): a
    product with a tiny left operand and a long right one is several times faster on the CPU
    than the row-major layout. The numpy side keeps the (fan_in, fan_out) convention.
    """

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]]):
        lanes = layers[0][0].shape[0]
        shapes = [(w.shape[2], w.shape[1]) for w, _ in layers]  # (fan_out, fan_in)
        total = sum(out * fan_in + out for out, fan_in in shapes)
        # One flat (lanes, parameters) tensor holds everything, so an Rprop step is a few
        # element-wise operations instead of a few per layer; weights and biases are views.
        self.flat = torch.empty(lanes, total)
        self.weights, self.biases = [], []
        offset = 0
        for (out, fan_in), (w, b) in zip(shapes, layers):
            weight = self.flat[:, offset:offset + out * fan_in].unflatten(1, (out, fan_in))
            offset += out * fan_in
            bias = self.flat[:, offset:offset + out].unflatten(1, (out, 1))
            offset += out
            weight.copy_(torch.as_tensor(np.swapaxes(w, 1, 2)))
            bias.copy_(torch.as_tensor(np.swapaxes(b, 1, 2)))
            self.weights.append(weight)
            self.biases.append(bias)
        self.lanes = lanes
        self.sizes = (shapes[0][1], *(out for out, _ in shapes))
        self._fused_shape = fused.Shape.of(self.sizes)  # None: sizes the kernel does not take

    def _kernel(self) -> fused.Kernel | None:
        return fused.kernel() if self._fused_shape is not None else None

    def parameters(self) -> list[torch.Tensor]:
        return [p for pair in zip(self.weights, self.biases) for p in pair]

    def numpy_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Weights as numpy in the (lanes, fan_in, fan_out) / (lanes, 1, fan_out) convention: copies,
        never views (a transposed axis of length 1 is contiguous already, and a view of it would go on
        changing with the fit under whoever kept it)."""
        return [(np.swapaxes(w.numpy(), 1, 2).copy(), np.swapaxes(b.numpy(), 1, 2).copy())
                for w, b in zip(self.weights, self.biases)]

    def set_lanes(self, lanes: np.ndarray, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
        """Overwrite the networks of some lanes (a reset) with the matching lanes of ``layers``."""
        index = torch.as_tensor(lanes, dtype=torch.long)
        for w, b, (new_w, new_b) in zip(self.weights, self.biases, layers):
            w[index] = torch.as_tensor(np.swapaxes(new_w[lanes], 1, 2))
            b[index] = torch.as_tensor(np.swapaxes(new_b[lanes], 1, 2))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(lanes, fan_in, rows) -> (lanes, rows) outputs."""
        kernel = self._kernel()
        if kernel is not None:
            return kernel.forward(self._fused_shape, self.flat, x)
        return self._torch_forward(x)

    @torch.no_grad()  # only here: entering no_grad costs microseconds the kernel path need not pay
    def _torch_forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for w, b in zip(self.weights, self.biases):
            h = torch.sigmoid(torch.baddbmm(b, w, h))
        return h[:, 0, :]

    def loss_and_gradients(self, x: torch.Tensor, target: torch.Tensor, row_weight: torch.Tensor
                           ) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-lane weighted squared error and its gradient, laid out like ``flat``.

        ``x`` is (lanes, fan_in, rows); ``row_weight`` is (lanes, rows): 1/n_lane on a lane's
        real rows, 0 on padding, so each lane's loss is its own mean squared error.
        """
        kernel = self._kernel()
        if kernel is not None:
            return kernel.loss_and_gradients(self._fused_shape, self.flat, x, target, row_weight)
        return self._torch_loss_and_gradients(x, target, row_weight)

    @torch.no_grad()
    def _torch_loss_and_gradients(self, x: torch.Tensor, target: torch.Tensor, row_weight: torch.Tensor
                                  ) -> tuple[torch.Tensor, torch.Tensor]:
        activations = [x]
        h = x
        for w, b in zip(self.weights, self.biases):
            h = torch.sigmoid(torch.baddbmm(b, w, h))
            activations.append(h)
        out = h[:, 0, :]
        error = out - target
        weighted = error * row_weight
        loss = (weighted * error).sum(dim=1)
        # d loss / d pre-activation of the output layer, (lanes, 1, rows)
        delta = (2.0 * weighted * out * (1.0 - out)).unsqueeze(1)
        grads: list[torch.Tensor] = []
        for layer in range(len(self.weights) - 1, -1, -1):
            below = activations[layer]
            grads.append(delta.sum(dim=2, keepdim=True))              # bias (lanes, out, 1)
            grads.append(torch.bmm(delta, below.transpose(1, 2)))      # weight (lanes, out, in)
            if layer:
                delta = torch.bmm(self.weights[layer].transpose(1, 2), delta) * below * (1.0 - below)
        grads.reverse()  # now (W0, b0, W1, b1, ...), the order of ``flat``
        return loss, torch.cat([g.flatten(1) for g in grads], dim=1)


class StackedRprop:
    """Rprop state for every parameter of a StackedMLP; lanes can be frozen or reset."""

    def __init__(self, net: StackedMLP, settings: RpropSettings):
        self.net = net
        self.settings = settings
        self.steps = torch.full_like(net.flat, settings.initial_step)
        self.previous = torch.zeros_like(net.flat)

    def reset_lanes(self, lanes: np.ndarray) -> None:
        index = torch.as_tensor(lanes, dtype=torch.long)
        self.steps[index] = self.settings.initial_step
        self.previous[index] = 0.0

    def update(self, grad: torch.Tensor, active: torch.Tensor) -> None:
        """One Rprop step from the flat gradient; lanes where ``active`` is false are left untouched,
        their sign memory included, so that a lane's fit never depends on how long the others run."""
        s = self.settings
        kernel = fused.kernel()
        if kernel is not None:  # the same float32 operations in one call
            kernel.rprop(self.net.flat, self.steps, self.previous, grad.contiguous(), active.contiguous(),
                         s.eta_plus, s.eta_minus, s.min_step, s.max_step)
        else:
            self._torch_update(grad, active)

    @torch.no_grad()
    def _torch_update(self, grad: torch.Tensor, active: torch.Tensor) -> None:
        s = self.settings
        lanes = torch.nonzero(active).flatten()  # a stopped lane keeps its whole state (see ``update``)
        grad, previous, steps = grad[lanes], self.previous[lanes], self.steps[lanes]
        agreement = grad * previous
        factor = torch.where(agreement > 0, s.eta_plus, torch.where(agreement < 0, s.eta_minus, 1.0))
        steps = (steps * factor).clamp_(s.min_step, s.max_step)
        grad = torch.where(agreement < 0, torch.zeros_like(grad), grad)  # iRprop-: skip after a sign change
        self.net.flat[lanes] -= torch.sign(grad) * steps
        self.steps[lanes] = steps
        self.previous[lanes] = grad


@dataclass
class FitReport:
    epochs: np.ndarray
    """Epochs each lane ran."""
    loss: np.ndarray
    """Each lane's loss at its last epoch."""


def fit(net: StackedMLP, optimizer: StackedRprop, x: torch.Tensor, target: torch.Tensor,
        row_weight: torch.Tensor, settings: RpropSettings, max_epochs: np.ndarray | None = None,
        deadline: float | None = None) -> FitReport:
    """Full-batch Rprop on every lane until it converges or reaches its epoch budget, or, past
    ``min_epochs``, until ``time.monotonic()`` reaches ``deadline``."""
    lanes = net.lanes
    budget = np.full(lanes, settings.max_epochs) if max_epochs is None else np.asarray(max_epochs)
    active = torch.ones(lanes, dtype=torch.bool)
    epochs = np.zeros(lanes, dtype=np.int64)
    history: list[np.ndarray] = []
    last_loss = np.full(lanes, np.nan)
    for epoch in range(int(budget.max())):
        loss, grad = net.loss_and_gradients(x, target, row_weight)
        if settings.weight_decay:
            loss = loss + 0.5 * settings.weight_decay * net.flat.square().sum(dim=1)
            grad = grad + settings.weight_decay * net.flat
        loss_np = loss.numpy()
        live = active.numpy()
        last_loss[live] = loss_np[live]
        epochs[live] += 1
        history.append(loss_np)
        stop = epochs >= budget
        if settings.tolerance > 0 and epoch + 1 >= max(settings.min_epochs, settings.window + 1):
            before = history[-1 - settings.window]
            stop |= (before - loss_np) <= settings.tolerance * np.maximum(before, 1e-12)
        if deadline is not None and epoch + 1 >= settings.min_epochs and time.monotonic() >= deadline:
            stop[:] = True
        still = live & ~stop
        if not still.any():
            break
        active = torch.from_numpy(still)
        optimizer.update(grad, active)
    return FitReport(epochs, last_loss)
