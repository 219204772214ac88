"""Held-out fidelity of the physics plant beside the 1-NN and linear models, plus an effect ablation
(``simulator.gap.ablation``).

    python tests/bench/plant_fidelity.py                       # own split, shipped parameters
    python tests/bench/plant_fidelity.py --train A.npz B.npz --test C.npz   # identifies on A, B

Figures: one-step next-velocity RMSE (rev/step) and open-loop position RMSE (rev) after 10,
25 and 50 steps on the test sessions, every recorded start with enough steps after it. The
1-NN and the linear model are built from the training sessions. The physics plant's hidden
state comes from a 10-step warm-up on the recorded steps before each start (see
``simulator.plant.fidelity``). Without --train the shipped parameter file is used, which was
identified on exactly the default training sessions. The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from protocol.golfcart import DEFAULT_DATA_DIR, load_transitions, session_files  # noqa: E402
from simulator.gap.ablation import ablation  # noqa: E402
from simulator.knn import KnnDynamics  # noqa: E402
from simulator.plant import load_params  # noqa: E402
from simulator.plant.fidelity import (  # noqa: E402
    DEFAULT_OBSERVER_GAIN,
    LinearModel,
    build_episodes,
    evaluate,
    knn_rollout,
    physics_rollout,
)
from simulator.plant.identify import identify  # noqa: E402

DEFAULT_TEST_SESSIONS = ("session_20210506_195602", "session_20210506_201740", "session_20210506_203442")
"""Held out by default; the shipped parameter file was identified on the other five sessions."""

def default_split() -> tuple[list[Path], list[Path]]:
    files = session_files(DEFAULT_DATA_DIR)
    test = [f for f in files if f.stem in DEFAULT_TEST_SESSIONS]
    return [f for f in files if f not in test], test


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--train", nargs="+", help="sessions to identify on and build 1-NN/linear from")
    parser.add_argument("--test", nargs="+", help="held-out sessions to measure on")
    parser.add_argument("--params", help="evaluate this parameter file instead of identifying (default: shipped, "
                                         "when no --train is given)")
    parser.add_argument("--max-starts", type=int, default=None, help="cap on starts per horizon (default all)")
    parser.add_argument("--ablation-starts", type=int, default=6000, help="starts per horizon in the ablation")
    args = parser.parse_args(argv)
    if (args.train is None) != (args.test is None):
        parser.error("give both --train and --test, or neither (own split)")
    if args.train is None and not DEFAULT_DATA_DIR.exists():
        parser.error(f"no --train/--test given and the shared sessions are absent ({DEFAULT_DATA_DIR})")
    train_files, test_files = (args.train, args.test) if args.train else default_split()
    train, test = load_transitions(train_files), load_transitions(test_files)
    began = time.time()
    if args.params or not args.train:
        params = load_params(args.params)
        source = args.params or "shipped default"
    else:
        params, _ = identify(train, log=lambda line: print(line, flush=True))
        source = "identified on --train"
    gain = float(params.notes.get("observer_gain", DEFAULT_OBSERVER_GAIN))
    episodes = build_episodes(test)
    knn = KnnDynamics(train)
    linear = LinearModel(train)

    def physics(p):
        return lambda rows, steps, h: physics_rollout(p, episodes, rows, steps, h, observer_gain=gain)

    scores = {
        "physics": evaluate(physics(params), episodes, max_starts=args.max_starts),
        "knn": evaluate(lambda rows, steps, h: knn_rollout(knn, episodes, rows, steps, h), episodes,
                        max_starts=args.max_starts),
        "linear": evaluate(lambda rows, steps, h: linear.rollout(episodes, rows, steps, h), episodes,
                           max_starts=args.max_starts),
    }
    keys = ("one_step_rmse", "rollout_10", "rollout_25", "rollout_50")
    print(f"parameters: {source}; effects on: {', '.join(params.enabled_effects)}")
    print(f"train: {', '.join(Path(f).name for f in train.sources)}")
    print(f"test:  {', '.join(Path(f).name for f in test.sources)} ({len(test)} transitions)")
    print(f"{'model':<8}" + "".join(f"{k:>15}" for k in keys))
    for model, figures in scores.items():
        print(f"{model:<8}" + "".join(f"{figures[k]:>15.5f}" for k in keys))

    table = ablation(params, episodes, max_starts=args.ablation_starts)
    base = table.pop("_all_on")
    print("\nablation (held-out, that effect switched off, no refit; change vs all identified effects on):")
    print(f"{'effect':<20}{'value':<52}" + "".join(f"{k:>15}" for k in keys))
    for effect, row in table.items():
        described = ", ".join(f"{k}={v:.4g}" for k, v in row["values"].items())
        if row.get("reading_only"):
            print(f"{effect:<20}{described:<52}  (encoder reading only: no effect on true-position rollouts)")
            continue
        print(f"{effect:<20}{described:<52}" + "".join(f"{100 * row[k + '_worsening']:>14.1f}%" for k in keys))
    ablation_result = {effect: row for effect, row in table.items() if not row.get("reading_only")}

    result = {k: {model: scores[model][k] for model in scores} for k in keys}
    result.update({
        "units": {"one_step_rmse": "rev/step (next velocity)", "rollout_H": "rev (position after H steps)"},
        "params": source, "effects": params.enabled_effects,
        "train": [Path(f).name for f in train.sources], "test": [Path(f).name for f in test.sources],
        "ablation": ablation_result, "ablation_base": base, "seconds": round(time.time() - began, 1),
    })
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
