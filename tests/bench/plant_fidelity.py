"""Held-out fidelity of the physics plant beside the 1-NN and linear models, plus an effect ablation
(``simulator.gap.ablation``).

    python tests/bench/plant_fidelity.py                       # own split, shipped parameters
    python tests/bench/plant_fidelity.py --train A.npz B.npz --test C.npz   # identifies on A, B
    python tests/bench/plant_fidelity.py --recalibrate [--fraction 0.2]     # each test session's first
                                          # 20 % of episodes recalibrate the plant; scored on the rest

Figures: one-step next-velocity RMSE (rev/step) and open-loop position RMSE (rev) after 10,
25 and 50 steps on the test sessions, every recorded start with enough steps after it. The
1-NN and the linear model are built from the training sessions. The physics plant's hidden
state comes from a 10-step warm-up on the recorded steps before each start (see
``simulator.plant.fidelity``). Without --train the shipped parameter file is used, which was
identified on exactly the default training sessions. The last line is one JSON object.

With ``--recalibrate`` (``simulator.plant.recalibrate``) each test session is split into its
first ``--fraction`` of episodes and the rest: the plant is recalibrated on the first part (the
drifting values only, checked on folds of it), and the plant before and after, the 1-NN model of
the training sessions and the 1-NN model of the training sessions plus that first part (the same
data the recalibration had) are scored on the rest, on the same starts; per session and pooled.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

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
from simulator.plant.recalibrate import first_episodes, open_loop_rmse, recalibrate  # noqa: E402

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
    parser.add_argument("--recalibrate", action="store_true",
                        help="recalibrate on each test session's first episodes, score on the rest (no ablation)")
    parser.add_argument("--fraction", type=float, default=0.2, help="--recalibrate: share of each session's episodes")
    args = parser.parse_args(argv)
    if (args.train is None) != (args.test is None):
        parser.error("give both --train and --test, or neither (own split)")
    if args.train is None and not DEFAULT_DATA_DIR.exists():
        parser.error(f"no --train/--test given and the shared sessions are absent ({DEFAULT_DATA_DIR})")
    train_files, test_files = (args.train, args.test) if args.train else default_split()
    train, test = load_transitions(train_files), load_transitions(test_files)
    if args.recalibrate and not (args.params or not args.train):
        parser.error("--recalibrate needs a parameter file (--params, or the shipped one without --train)")
    if args.recalibrate:
        print(json.dumps(recalibration(load_params(args.params), train, test_files, args.fraction, args.max_starts)))
        return 0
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


def recalibration(params, train, test_files, fraction: float, max_starts: int | None) -> dict:
    """Per test session: recalibrated on its first ``fraction`` of episodes, scored on the rest."""
    began = time.time()
    knn = KnnDynamics(train)
    sessions, pooled = {}, {}
    for path in test_files:
        session = load_transitions([path])
        first, rest = first_episodes(session, fraction)
        refitted, figures = recalibrate(params, first)
        knn_more = KnnDynamics(concatenate(train, first))
        scores = {"plant": open_loop_rmse(params, rest, max_starts), "recalibrated": open_loop_rmse(refitted, rest, max_starts),
                  "knn": open_loop_rmse(knn, rest, max_starts), "knn_with_first": open_loop_rmse(knn_more, rest, max_starts)}
        sessions[Path(path).stem] = {"first_episodes": figures["episodes"], "first_transitions": figures["transitions"],
                                     "rest_transitions": len(rest), "recalibration": figures, **scores}
        for model, values in scores.items():
            for key in ("one_step", "rollout_10", "rollout_50"):
                pooled.setdefault(model, {}).setdefault(key, []).append((values[key] ** 2, values["starts"]))
        line = ", ".join(f"{m} {v['rollout_50']:.4f}" for m, v in scores.items())
        print(f"{Path(path).stem}: first {figures['episodes']} episodes ({figures['transitions']} transitions), "
              f"{'moved' if figures['accepted'] else 'kept'} ({figures['reason']}; {figures['seconds']:.1f} s); "
              f"50-step RMSE on the rest: {line}", flush=True)
    mean = {m: {k: float(np.sqrt(sum(a * n for a, n in v) / sum(n for _, n in v))) for k, v in d.items()}
            for m, d in pooled.items()}
    ratios = {f"{base}_over_recalibrated": mean[base]["rollout_50"] / mean["recalibrated"]["rollout_50"]
              for base in ("knn", "knn_with_first")}
    per_session = {name: {f"{base}_over_recalibrated": s[base]["rollout_50"] / s["recalibrated"]["rollout_50"]
                          for base in ("knn", "knn_with_first")} for name, s in sessions.items()}
    return {"fraction": fraction, "pooled": mean, "ratios": ratios, "ratios_per_session": per_session,
            "sessions": sessions, "params_identified_from": params.notes.get("identified_from"),
            "seconds": round(time.time() - began, 1)}


def concatenate(a, b):
    """Two recordings as one (b's sessions after a's)."""
    from protocol.golfcart import Recording
    fields = ("pos", "vel", "voltage", "action", "cost", "next_pos", "next_vel", "next_voltage", "failed", "episode",
              "step")
    return Recording(**{f: np.concatenate([getattr(a, f), getattr(b, f)]) for f in fields},
                     session=np.concatenate([a.session, b.session + len(a.sources)]).astype(np.int16),
                     sources=a.sources + b.sources)


if __name__ == "__main__":
    sys.exit(main())
