"""How the cost of one NFQ iteration grows with the number of transitions, and what dominates it.

    python tests/bench/nfq_iteration_cost.py [--sizes 10000 25000 50000 100000] [--parameters 61] [--threads 1]
                                             [--repeats 5]

For each pattern-set size it times, on random rows, side by side in one process: the targets for
both actions in one network pass and one full-batch Rprop epoch, each with the fused C kernel
(learner/core/fused.py; the default where it builds) and with the torch code of the stacked network
(the fallback); the same epoch with torch autograd and torch.optim.Rprop (the authors' way); and
one fused epoch of 5 lanes batched into one pass (per lane); and, where numba is installed (the
``bench`` extra), the loss-and-gradient pass of the numba version of the kernel
(``tests/bench/numba_fit.py``, plain and with fastmath) beside the C kernel's. Last line: one JSON
object with milliseconds per item and size, and the speed-ups of the fused kernel.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.core import fused  # noqa: E402
from learner.core.fit import RpropSettings, StackedMLP, StackedRprop  # noqa: E402
from learner.core.network import init_weights, layer_sizes  # noqa: E402
from learner.core.nfq import compute_targets  # noqa: E402

try:
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import numba_fit  # noqa: E402  (the optional bench extra)
except ImportError:
    numba_fit = None


def best_of(function, repeats: int) -> float:
    """Fastest of a few timed calls, in ms (the machine is shared: the minimum is the signal)."""
    function()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return 1e3 * min(times)


def autograd_epoch(sizes: tuple[int, ...], rows: int, repeats: int) -> float:
    layers = []
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        layers += [torch.nn.Linear(fan_in, fan_out), torch.nn.Sigmoid()]
    net = torch.nn.Sequential(*layers)
    optimizer = torch.optim.Rprop(net.parameters())
    x, target = torch.rand(rows, 4), torch.rand(rows)

    def epoch() -> None:
        loss = torch.nn.functional.mse_loss(net(x).squeeze(1), target)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    return best_of(epoch, repeats)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 25_000, 50_000, 100_000])
    parser.add_argument("--parameters", type=int, default=61)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=5, help="timed calls per figure (the fastest counts)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = layer_sizes(args.parameters)
    rng = np.random.default_rng(0)
    report = {"parameters": args.parameters, "threads": args.threads, "ms": {}, "speedup": {}}
    if fused.kernel() is None:
        print("the fused kernel is unavailable: its columns repeat the torch path", file=sys.stderr)
    report["fused_kernel"] = fused.kernel() is not None
    for rows in args.sizes:
        figures = {}
        for lanes in (1, 5):
            net = StackedMLP(init_weights(sizes, rng, lanes))
            optimizer = StackedRprop(net, RpropSettings())
            x = torch.rand(lanes, 4, rows)
            target = torch.rand(lanes, rows)
            weight = torch.full((lanes, rows), 1.0 / rows)
            active = torch.ones(lanes, dtype=torch.bool)

            def epoch() -> None:
                optimizer.update(net.loss_and_gradients(x, target, weight)[1], active)
            if lanes == 1 and numba_fit is not None:
                flat, xs, ts, ws = net.flat.numpy(), x.numpy(), target.numpy(), weight.numpy()
                for _ in range(2):  # alternated with the C kernel, as below
                    figures["loss_grad_fused"] = min(figures.get("loss_grad_fused", np.inf), best_of(
                        lambda: net.loss_and_gradients(x, target, weight), args.repeats))
                    for variant in numba_fit.KERNELS:
                        figures[f"loss_grad_{variant}"] = min(figures.get(f"loss_grad_{variant}", np.inf), best_of(
                            lambda: numba_fit.loss_and_gradients(sizes, flat, xs, ts, ws, variant), args.repeats))
            if lanes == 1:
                next_states = torch.rand(1, 3, rows)

                def targets() -> None:
                    compute_targets(net, next_states, target, torch.ones(1, rows), torch.ones(1))
                # alternate the two paths so a burst of load on the shared machine hits both alike
                for path in ("torch", "fused", "torch", "fused"):
                    with fused.torch_path() if path == "torch" else contextlib.nullcontext():
                        for name, function in (("epoch", epoch), ("targets_both_actions", targets)):
                            key = f"{name}_{path}"
                            figures[key] = min(figures.get(key, np.inf), best_of(function, args.repeats))
            else:
                figures["epoch_fused_per_lane_of_5"] = best_of(epoch, args.repeats) / lanes
        figures["epoch_autograd"] = autograd_epoch(sizes, rows, args.repeats)
        figures["ns_per_row_epoch_torch"] = 1e6 * figures["epoch_torch"] / rows
        figures["ns_per_row_epoch_fused"] = 1e6 * figures["epoch_fused"] / rows
        report["ms"][rows] = {k: round(v, 3) for k, v in figures.items()}
        numba_share = ({f"{variant}_share_of_fused_speed": round(figures["loss_grad_fused"] / figures[f"loss_grad_{variant}"], 3)
                        for variant in numba_fit.KERNELS} if numba_fit is not None else {})
        report["speedup"][rows] = {**numba_share,
            "epoch_fused_vs_torch": round(figures["epoch_torch"] / figures["epoch_fused"], 2),
            "epoch_fused_vs_autograd": round(figures["epoch_autograd"] / figures["epoch_fused"], 2),
            "targets_fused_vs_torch": round(figures["targets_both_actions_torch"] / figures["targets_both_actions_fused"], 2)}
        print(f"{rows:7d} rows: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items())
              + " | speed-up " + ", ".join(f"{k} {v:.2f}" for k, v in report["speedup"][rows].items()), file=sys.stderr)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
