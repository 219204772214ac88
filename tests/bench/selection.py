"""What each way of choosing a run's network would publish, judged on starts no choice saw.

    python tests/bench/selection.py --sim plant --seeds 0 1 2 3 --eval-seed 4242

Trains the tuned preset (the seeds as lanes of one run, validated from 100 starts as the preset was
until the fifth stop), keeps every network the run validated, validates each again from the
preset's 500 starts (``learner.core.loop.validation_starts``: the run's own seed, never the
evaluation's), and runs each greedily from ``--eval-starts`` fresh starts of ``--eval-seed``.

| rule            | the run's network                                                       |
|-----------------|-------------------------------------------------------------------------|
| margin_100      | 100 starts, the fastest within 0.02 of the best success (the old preset) |
| margin_500      | 500 starts, the same rule                                                |
| margin_500_005  | 500 starts, the fastest within 0.005                                     |
| cost_500        | 500 starts, the lowest mean cost (the preset now)                        |
| best_500        | 500 starts, the fastest of the best success                              |
| last            | the run's last network                                                   |
| ceiling         | the best on the evaluation starts (no rule may use it: the most any could reach) |

Last line: one JSON object, per rule the mean over seeds of greedy success and of mean steps to goal,
and per seed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import learner.core.loop as loop  # noqa: E402
from learner.core.settings import NFQSettings  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.evaluation import evaluations_of, greedy_episodes  # noqa: E402

TASK = TaskSettings()


class KeepingSelection(loop.Selection):
    """A Selection that hands out copies (``train_lanes`` takes the chosen one's layers out)."""

    made: list["KeepingSelection"] = []

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        KeepingSelection.made.append(self)

    def best(self, run: int) -> dict | None:
        chosen = super().best(run)
        return None if chosen is None else dict(chosen)


def figures(networks: list, dynamics, starts: np.ndarray, settings: NFQSettings) -> list[dict]:
    played = greedy_episodes(networks, dynamics, TASK, starts, [settings.input_scale] * len(networks), settings.features)
    return [e.as_dict() for e in evaluations_of(played, len(networks), TASK)]


def choices(candidates: list[dict]) -> dict[str, int]:
    v100, v500 = [c["v100"] for c in candidates], [c["v500"] for c in candidates]
    by_cost = min(range(len(candidates)), key=lambda i: v500[i]["mean_cost"])
    rules = {"margin_100": loop.fastest_within(v100, 0.02),
             "margin_500": loop.fastest_within(v500, 0.02),
             "margin_500_005": loop.fastest_within(v500, 0.005),
             "cost_500": by_cost,
             "best_500": loop.fastest_within(v500, 0.0),
             "last": len(candidates) - 1,
             "ceiling": max(range(len(candidates)), key=lambda i: (candidates[i]["eval"]["success_rate"],
                                                                   -candidates[i]["eval"]["mean_steps_to_goal"]))}
    return {rule: by_cost if index is None else index for rule, index in rules.items()}  # none succeeded: by cost


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sim", choices=("plant", "knn"), default="plant")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3])
    parser.add_argument("--eval-seed", type=int, default=4242, help="the evaluation starts' seed (no rule sees them)")
    parser.add_argument("--eval-starts", type=int, default=1000)
    parser.add_argument("--episodes", type=int, default=300)
    args = parser.parse_args()
    torch.set_num_threads(1)
    if args.sim == "knn":
        from simulator.knn import KnnDynamics
        dynamics = KnnDynamics.from_files()
    else:
        from simulator.plant import PlantDynamics, load_params
        dynamics = PlantDynamics(load_params())
    settings = NFQSettings.tuned(episodes=args.episodes, validation_starts=100)
    began = time.perf_counter()
    loop.Selection = KeepingSelection
    loop.train_lanes([settings.replace(seed=s) for s in args.seeds], dynamics, TASK)
    trained_s = time.perf_counter() - began
    selection = KeepingSelection.made[-1]
    evaluation = np.random.default_rng([args.eval_seed, 77]).uniform(-TASK.start_range, TASK.start_range, args.eval_starts)
    per_rule: dict[str, list[tuple[float, float]]] = {}
    per_seed = []
    for run, seed in enumerate(args.seeds):
        candidates = selection.candidates[run]
        networks = [c["layers"] for c in candidates]
        five_hundred = loop.validation_starts(settings.replace(seed=seed, validation_starts=500), TASK)
        for candidate, v500, shown in zip(candidates, figures(networks, dynamics, five_hundred, settings),
                                          figures(networks, dynamics, evaluation, settings)):
            candidate.update(v100={k: candidate[k] for k in ("success_rate", "mean_steps_to_goal", "mean_cost")},
                             v500=v500, eval=shown)
        chosen = choices(candidates)
        row = {"seed": seed}
        for rule, index in chosen.items():
            shown = candidates[index]["eval"]
            per_rule.setdefault(rule, []).append((shown["success_rate"], shown["mean_steps_to_goal"]))
            row[rule] = {"episode": candidates[index]["episode"], "success": shown["success_rate"],
                         "steps": round(shown["mean_steps_to_goal"], 2)}
        per_seed.append(row)
        print(f"seed {seed}: " + ", ".join(f"{r} {v['success']:.3f}" for r, v in row.items() if r != "seed"), file=sys.stderr)
    report = {rule: {"success": round(float(np.mean([v[0] for v in values])), 4),
                     "steps": round(float(np.mean([v[1] for v in values])), 2)} for rule, values in per_rule.items()}
    print(json.dumps({"sim": args.sim, "seeds": args.seeds, "eval_seed": args.eval_seed, "eval_starts": args.eval_starts,
                      "episodes": args.episodes, "training_s": round(trained_s), "rules": report, "per_seed": per_seed}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
