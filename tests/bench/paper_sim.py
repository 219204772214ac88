"""The paper's 300-episode best-settings run in the 1-NN simulator built from all shared sessions.

    python tests/bench/paper_sim.py [--episodes N] [--seed S] [--faithful] [--data DIR]

Prints progress, then one JSON object as the last line: episodes, wall_s, train_successes,
greedy_success_rate (100 fixed starts), mean_steps_to_goal, transitions, seed, epochs, and the
time split (acting vs fitting). ``--faithful`` also runs the authors' fitting schedule
(exactly 150 Rprop epochs per episode) in the same process, one after the other, and reports
it beside the fast run with the wall-time ratio. ``--authors DIR`` also runs the authors'
published code, rebuilt outside the repository as ``tests/bench/authors_baseline.md`` says, as a
subprocess in the same run (same seed, same data), and reports its figures and the ratios.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import torch  # noqa: E402

from learner.commands import summarize  # noqa: E402
from learner.nfq import NFQSettings, train  # noqa: E402
from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.knn import KnnDynamics  # noqa: E402


def run(settings: NFQSettings, dynamics: KnnDynamics, task: TaskSettings) -> dict:
    started = time.perf_counter()
    result = train(settings, dynamics, task)
    wall = time.perf_counter() - started
    return summarize(result, wall, dynamics, task)


def run_authors(directory: Path, data: str, episodes: int, seed: int) -> dict:
    """The authors' NFQ_main.py with the paper's best settings; its last stdout line is JSON."""
    command = [sys.executable, "NFQ_main.py", "--data_dir", data, "--num_params", "91", "--hint_size", "2",
               "--exploration", "linear", "--reset_freq", "50", "--seed", str(seed), "--episodes", str(episodes)]
    completed = subprocess.run(command, cwd=directory, capture_output=True, text=True, timeout=3600, check=True)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    parser.add_argument("--faithful", action="store_true", help="also time the fixed 150-epoch schedule")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--authors", default=None, metavar="DIR",
                        help="a runnable copy of the authors' code (see tests/bench/authors_baseline.md)")
    args = parser.parse_args()
    if not Path(args.data).exists():
        print(json.dumps({"skipped": f"no golf-cart data at {args.data}"}))
        return 0
    torch.set_num_threads(args.threads)
    task = TaskSettings()
    dynamics = KnnDynamics.from_files(args.data)
    fast = NFQSettings(episodes=args.episodes, seed=args.seed)
    report = run(fast, dynamics, task)
    print(f"fast: {report}", file=sys.stderr)
    if args.faithful:
        faithful = run(NFQSettings.faithful(episodes=args.episodes, seed=args.seed), dynamics, task)
        print(f"faithful: {faithful}", file=sys.stderr)
        report["faithful"] = faithful
        report["faithful_over_fast_wall"] = round(faithful["wall_s"] / report["wall_s"], 2)
    if args.authors:
        report["authors"] = run_authors(Path(args.authors), args.data, args.episodes, args.seed)
        for key in ("wall_s",):
            report[f"authors_over_fast_{key}"] = round(report["authors"][key] / report["wall_s"], 2)
    report["threads"] = args.threads
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
