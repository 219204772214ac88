"""A setting tried on tuning starts only: the tuned preset with changes, judged where no evaluation looks.

    python tests/bench/tuning.py --sim knn|physics [--seeds 0 1 2 3] [--set KEY=VALUE ...]

The preset (``NFQSettings.tuned``) with the ``--set`` changes trains one lane per seed in one
``train_lanes`` run; each run's chosen network then acts as it was validated (greedily, or through
its own model with ``lookahead``) from the 100 starts of seeds 7 and 1001, the tuning starts
(never the evaluation's fixed starts, never seed 2612's). Against the oracle and bang-bang on the
same starts, ``steps_ratio`` over the starts both solve (``tests/bench/controllers.py``).

Last line: one JSON object, keys ``sim``, ``set``, ``seeds``, ``wall_s`` (training), ``chosen`` (per seed
the member the validation chose and whether it acts greedily or through its lookahead) and per start seed
``success`` (over all seeds' runs), ``x_oracle``, ``x_bang_bang``, ``steps`` (mean steps to goal per
seed), ``bang_bang_success``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from controllers import make_simulator, steps_ratio  # noqa: E402
from learner.core.loop import played_as_validated, train_lanes  # noqa: E402
from learner.core.settings import NFQSettings, parse_overrides  # noqa: E402
from learner.references.command import oracle_for, tuned_classical  # noqa: E402
from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.evaluation import controller_episodes, fixed_starts  # noqa: E402

TASK = TaskSettings()
TUNING_SEEDS = (7, 1001)


def chosen_member(result) -> str:
    """Which member's network the run chose, and how it acts: e.g. ``1 lookahead``, ``0 greedy``."""
    member = result.validation["member"] if result.validation else 0
    return f"{member} {'greedy' if result.model is None else 'lookahead'}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sim", choices=("knn", "physics"), required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="changes to the tuned preset")
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    args = parser.parse_args()
    try:
        settings = parse_overrides(args.set, NFQSettings.tuned())
    except ValueError as error:
        parser.error(f"--set: {error}")
    if args.sim == "knn" and not Path(args.data).exists():
        parser.error(f"--sim knn: no golf-cart data at {args.data}")
    torch.set_num_threads(1)
    dynamics = make_simulator(args.sim, args)
    started = time.perf_counter()
    results = train_lanes([settings.replace(seed=s) for s in args.seeds], dynamics, TASK)
    report: dict = {"sim": args.sim, "set": args.set, "seeds": args.seeds, "wall_s": round(time.perf_counter() - started),
                    "chosen": [chosen_member(r) for r in results]}
    bang_bang = tuned_classical("bang_bang", TASK)[0]
    for seed in TUNING_SEEDS:
        starts = fixed_starts(seed=seed, task=TASK)
        oracle = controller_episodes(oracle_for(dynamics, TASK), dynamics, TASK, starts).steps_to_goal(TASK.episode_steps, TASK)
        reference = controller_episodes(bang_bang, dynamics, TASK, starts).steps_to_goal(TASK.episode_steps, TASK)
        played = played_as_validated(results, dynamics, TASK, starts)
        steps = played.steps_to_goal(TASK.episode_steps, TASK).reshape(len(results), -1)
        report[str(seed)] = {
            "success": round(float(np.isfinite(steps).mean()), 4),
            "x_oracle": steps_ratio(steps, oracle.reshape(-1)), "x_bang_bang": steps_ratio(steps, reference.reshape(-1)),
            "steps": [round(float(np.nanmean(row)), 1) if np.isfinite(row).any() else None for row in steps],
            "bang_bang_success": float(np.isfinite(reference).mean())}
        print(f"{args.sim} starts of seed {seed}: {report[str(seed)]}", file=sys.stderr)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
