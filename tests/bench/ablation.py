"""Ablation of the tuned preset: the paper's settings, then the tuned preset's changes added one at a time.

    python tests/bench/ablation.py [--seeds 0 ... 7] [--sims knn physics] [--starts-seed S] [--rows N ...]

Each row trains 300 episodes per seed (the seeds as lanes of one run) and runs the final networks
greedily from the 100 starts (default: the fixed evaluation's); the figures are means with their
standard deviation over the seeds. The last row is ``NFQSettings.tuned()`` itself. Last line: one
JSON object ``{"rows": [{"row": ..., "changes": ..., "knn": {...}, "physics": {...}}], ...}``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import torch  # noqa: E402
from controllers import mean_over  # noqa: E402

from learner.core.loop import train_lanes  # noqa: E402
from learner.core.settings import (
    TUNED,  # noqa: E402
    NFQSettings,  # noqa: E402
)
from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.evaluation import EVAL_SEED, evaluate, fixed_starts  # noqa: E402

TASK = TaskSettings()
STEPS = [
    ("pending command in the state", ("features", "input_scale")),
    ("hidden layers 16-16", ("hidden",)),
]
"""The tuned preset's changes in the order they are added; names absent from ``TUNED`` are skipped."""


def rows() -> list[tuple[str, dict]]:
    out, changes = [("paper", {})], {}
    for name, fields in STEPS:
        if all(field in TUNED for field in fields):
            changes = {**changes, **{field: TUNED[field] for field in fields}}
            out.append((f"+ {name}", dict(changes)))
    if changes != TUNED:
        out.append(("tuned", dict(TUNED)))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    parser.add_argument("--sims", nargs="+", default=["knn", "physics"], choices=["knn", "physics"])
    parser.add_argument("--starts-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--rows", type=int, nargs="*", default=None, help="only these row numbers (0: paper)")
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    args = parser.parse_args()
    torch.set_num_threads(1)
    simulators = {}
    if "knn" in args.sims and Path(args.data).exists():
        from simulator.knn import KnnDynamics
        simulators["knn"] = KnnDynamics.from_files(args.data)
    if "physics" in args.sims:
        from simulator.plant import PlantDynamics, load_params
        simulators["physics"] = PlantDynamics(load_params())
    starts = fixed_starts(seed=args.starts_seed, task=TASK)
    report: dict = {"seeds": args.seeds, "starts_seed": args.starts_seed, "rows": []}
    for number, (name, changes) in enumerate(rows()):
        if args.rows is not None and number not in args.rows:
            continue
        settings = NFQSettings(**changes)
        entry = {"row": name, "changes": {k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()}}
        for sim, dynamics in simulators.items():
            started = time.perf_counter()
            results = train_lanes([settings.replace(seed=s) for s in args.seeds], dynamics, TASK)
            wall = (time.perf_counter() - started) / len(args.seeds)
            evaluations = evaluate([r.layers for r in results], dynamics, TASK, starts,
                                   [r.settings.input_scale for r in results], settings.features)
            per_seed = [{**e.as_dict(), "train_successes": r.train_successes} for e, r in zip(evaluations, results)]
            entry[sim] = mean_over(per_seed, {"wall_s_per_seed": round(wall, 1)})
            print(f"{name} / {sim}: {entry[sim]['success_rate']} +- {entry[sim]['success_rate_std']}, "
                  f"steps {entry[sim]['mean_steps_to_goal']}", file=sys.stderr)
        report["rows"].append(entry)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
