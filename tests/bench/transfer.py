"""Transfer: networks learned in one simulator, run in both (the cart: ``cart_loop.py``).

    python tests/bench/controllers.py --save-networks DIR ...     # learns nfq_tuned, saves the networks
    python tests/bench/transfer.py DIR [--starts-seed S]

Runs every policy file in DIR greedily from the same 100 starts in the 1-NN simulator and on the
physics plant; figures are means with their spread over the networks of each simulator learned in.
Last line: one JSON object ``{learned in: {run in: figures}}``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from controllers import mean_over  # noqa: E402

from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.policy_file import read_policy  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.evaluation import EVAL_SEED, evaluate, fixed_starts  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder")
    parser.add_argument("--starts-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    args = parser.parse_args()
    task = TaskSettings()
    from simulator.knn import KnnDynamics
    from simulator.plant import PlantDynamics, load_params
    simulators = {"knn": KnnDynamics.from_files(args.data), "physics": PlantDynamics(load_params())}
    groups: dict[str, list] = {}
    for path in sorted(Path(args.folder).glob("*.json")):
        saved = read_policy(path)
        groups.setdefault(saved.meta.get("learned_in", path.stem), []).append(saved)
    starts = fixed_starts(seed=args.starts_seed, task=task)
    report: dict = {"starts_seed": args.starts_seed}
    for learned, policies in groups.items():
        report[learned] = {"networks": len(policies)}
        for run_in, dynamics in simulators.items():
            rows = [e.as_dict() for e in evaluate([p.weights for p in policies], dynamics, task, starts,
                                                   [p.input_scale for p in policies], policies[0].features)]
            report[learned][run_in] = mean_over(rows)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
