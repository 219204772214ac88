"""How the cost of one NFQ iteration grows with the number of transitions, and what dominates it.

    python tests/bench/nfq_iteration_cost.py [--sizes 10000 25000 50000 100000] [--parameters 61] [--threads 1]

For each pattern-set size it times, on random rows: the targets for both actions in one
network pass, one full-batch Rprop epoch of the hand-written stacked network, the same epoch
with torch autograd and torch.optim.Rprop (the authors' way), and one epoch of 5 lanes batched
into one pass (per lane). Last line: one JSON object with milliseconds per item and size.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.fit import RpropSettings, StackedMLP, StackedRprop  # noqa: E402
from learner.network import init_weights, layer_sizes  # noqa: E402
from learner.nfq import compute_targets  # noqa: E402


def best_of(function, repeats: int = 5) -> float:
    """Fastest of a few timed calls, in ms (the machine is shared: the minimum is the signal)."""
    function()
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        function()
        times.append(time.perf_counter() - started)
    return 1e3 * min(times)


def autograd_epoch(sizes: tuple[int, ...], rows: int) -> float:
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
    return best_of(epoch)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", type=int, nargs="+", default=[10_000, 25_000, 50_000, 100_000])
    parser.add_argument("--parameters", type=int, default=61)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    sizes = layer_sizes(args.parameters)
    rng = np.random.default_rng(0)
    report = {"parameters": args.parameters, "threads": args.threads, "ms": {}}
    for rows in args.sizes:
        figures = {}
        for lanes in (1, 5):
            net = StackedMLP(init_weights(sizes, rng, lanes))
            optimizer = StackedRprop(net, RpropSettings())
            x = torch.rand(lanes, 4, rows)
            target = torch.rand(lanes, rows)
            weight = torch.full((lanes, rows), 1.0 / rows)
            active = torch.ones(lanes, dtype=torch.bool)
            epoch_ms = best_of(lambda: optimizer.update(net.loss_and_gradients(x, target, weight)[1], active))
            if lanes == 1:
                figures["epoch"] = epoch_ms
                next_states = torch.rand(1, 3, rows)
                figures["targets_both_actions"] = best_of(
                    lambda: compute_targets(net, next_states, target, torch.ones(1, rows), torch.ones(1)))
            else:
                figures["epoch_per_lane_of_5"] = epoch_ms / lanes
        figures["epoch_autograd"] = autograd_epoch(sizes, rows)
        figures["ns_per_row_epoch"] = 1e6 * figures["epoch"] / rows
        report["ms"][rows] = {k: round(v, 3) for k, v in figures.items()}
        print(f"{rows:7d} rows: " + ", ".join(f"{k} {v:.3f}" for k, v in figures.items()), file=sys.stderr)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
