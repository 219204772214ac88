"""The gap diagnosis checked on data whose effect is withheld: every effect, three collection policies, pairs.

    python tests/bench/gap_selftest.py [--seeds 1] [--cases N] [--out runs/gap_selftest]
    python tests/bench/gap_selftest.py --shard 0/2 --out A & python tests/bench/gap_selftest.py --shard 1/2 --out B
    python tests/bench/gap_selftest.py --merge A/selftest.json B/selftest.json     # one summary of both

Each case draws a plant (base motor plus one or two effects, values spread over plausible
ranges; the library's own or the second motor model's, ``simulator.gap.otherplant``; or nothing
at all, the null cases), records it with a random, an epsilon-greedy NFQ or a PD policy, and
diagnoses ``--sim physics`` with the effect withheld (``simulator.gap.selftest``). Prints one line
per case, then the summary; the last line is one JSON object with at least ``cases``,
``top1_accuracy_visible``, ``pair_accuracy``, ``null_accuracy``, ``median_shrink_rollout_50``,
``accuracy_by_policy`` and ``confusion``. Targets: top-1 >= 0.95 over the cases whose data show
the effect, pairs >= 0.8, nulls >= 0.95, 50-step shrink >= 0.5.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from deploy.gap import learn_policy  # noqa: E402
from simulator.gap.selftest import SelftestSettings, run_selftest, selftest_summary  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, default=1, help="cases per effect and policy")
    parser.add_argument("--cases", type=int, default=None, help="run only the first N cases")
    parser.add_argument("--no-pairs", action="store_true")
    parser.add_argument("--pairs-only", action="store_true")
    parser.add_argument("--skip", nargs="+", default=(), help="selftest.jsonl files whose cases are not run again")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--policies-per-effect", type=int, default=2,
                        help="library singles: each effect under this many collection policies (rotating; 3 = all)")
    parser.add_argument("--shard", default=None, help="i/n: run every n-th case from the i-th (two cores: two shards)")
    parser.add_argument("--merge", nargs="+", default=None,
                        help="summarise the selftest.json (or, of a run cut short, selftest.jsonl) files of shards")
    parser.add_argument("--out", default="runs/gap_selftest")
    args = parser.parse_args(argv)
    began = time.time()
    if args.merge:
        results, seen = [], set()
        for path in map(Path, args.merge):  # selftest.json of a finished shard, or selftest.jsonl of any
            text = path.read_text()
            cases = ([json.loads(line) for line in text.splitlines() if line.strip()] if path.suffix == ".jsonl"
                     else json.loads(text)["cases"])
            for case in cases:  # shards that overlap count each case once
                key = (tuple(case["effects"]), case["policy"], case["seed"])
                if key not in seen:
                    seen.add(key)
                    results.append(case)
        summary = selftest_summary(results)
        summary["seconds"] = round(sum(case["seconds"] for case in results), 1)
    else:
        done = {(tuple(c["effects"]), c["policy"], c["seed"]) for path in args.skip
                for c in map(json.loads, filter(str.strip, Path(path).read_text().splitlines()))}
        shard = tuple(int(x) for x in args.shard.split("/")) if args.shard else (0, 1)
        summary = run_selftest(SelftestSettings(seeds=args.seeds, pairs=not args.no_pairs, max_cases=args.cases,
                                                seed=args.seed, shard=shard, singles=not args.pairs_only,
                                                policies_per_effect=args.policies_per_effect,
                                                skip=frozenset(done)), out=Path(args.out),
                               log=lambda line: print(line, flush=True), learn_policy=learn_policy)
        summary["seconds"] = round(time.time() - began, 1)
    targets = {"top1_accuracy_visible": 0.95, "median_shrink_rollout_50": 0.5, "pair_accuracy": 0.8,
               "null_accuracy": 0.95}
    summary["targets_met"] = {k: (summary[k] is not None and summary[k] >= v) for k, v in targets.items()}
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
