"""The loss and gradient of stacked sigmoid MLPs through float64 torch autograd: the reference
that the hand-written backward pass (learner.core.fit) and the fused kernel (learner.core.fused) are checked against."""

from __future__ import annotations

import numpy as np
import torch


def autograd_reference(layers, x: torch.Tensor, target: torch.Tensor, row_weight: torch.Tensor
                       ) -> tuple[torch.Tensor, torch.Tensor, list[torch.Tensor]]:
    """(outputs, per-lane weighted squared error, per-layer gradients in (W0, b0, W1, b1, ...) order).

    ``layers`` are numpy (lanes, fan_in, fan_out) weights and (lanes, 1, fan_out) biases; the
    gradients come in the feature-major (lanes, fan_out, fan_in) / (lanes, fan_out, 1) layout.
    """
    params = []
    for w, b in layers:
        params.append(torch.tensor(np.swapaxes(w, 1, 2), dtype=torch.float64, requires_grad=True))
        params.append(torch.tensor(np.swapaxes(b, 1, 2), dtype=torch.float64, requires_grad=True))
    h = x.double()
    for weight, bias in zip(params[::2], params[1::2]):
        h = torch.sigmoid(bias + weight @ h)
    out = h[:, 0, :]
    loss = (row_weight.double() * (out - target.double()) ** 2).sum(dim=1)
    loss.sum().backward()  # lanes do not share parameters, so one backward gives every lane's gradient
    return out.detach(), loss.detach(), [p.grad for p in params]
