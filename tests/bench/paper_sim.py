"""The paper's 300-episode best-settings run in the 1-NN simulator built from all shared sessions.

    python tests/bench/paper_sim.py [--episodes N] [--seed S | --seeds S ...] [--faithful] [--tuned] [--authors DIR] [--data DIR]

Prints progress, then one JSON object as the last line: episodes, wall_s, train_successes,
greedy_success_rate (100 fixed starts), mean_steps_to_goal, transitions, seed, epochs, and the
time split (acting vs fitting). ``--faithful`` also runs the authors' fitting schedule
(exactly 150 Rprop epochs per episode) in the same process, one after the other, and reports
it beside the fast run with the wall-time ratio; ``--tuned`` does the same for the ``tuned`` preset
(README: "A controller that works"). ``--authors DIR`` also runs the authors'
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

import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.commands.train import run_summary  # noqa: E402
from learner.core import fused  # noqa: E402
from learner.core.loop import train  # noqa: E402
from learner.core.settings import NFQSettings  # noqa: E402
from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.knn import KnnDynamics  # noqa: E402


def run(settings: NFQSettings, dynamics: KnnDynamics, task: TaskSettings) -> dict:
    started = time.perf_counter()
    result = train(settings, dynamics, task)
    wall = time.perf_counter() - started
    return run_summary(result, wall, dynamics, task)


def run_authors(directory: Path, data: str, episodes: int, seed: int) -> dict:
    """The authors' NFQ_main.py with the paper's best settings; its last stdout line is JSON."""
    command = [sys.executable, "NFQ_main.py", "--data_dir", data, "--num_params", "91", "--hint_size", "2",
               "--exploration", "linear", "--reset_freq", "50", "--seed", str(seed), "--episodes", str(episodes)]
    completed = subprocess.run(command, cwd=directory, capture_output=True, text=True, timeout=3600, check=True)
    return json.loads(completed.stdout.strip().splitlines()[-1])


def mean_report(reports: list[dict]) -> dict:
    """Means of the numeric fields over seeds (a single seed's report is returned as it is)."""
    if len(reports) == 1:
        return dict(reports[0])
    keys = [k for k, v in reports[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool) and k != "seed"]
    merged = {}
    for k in keys:
        values = np.array([r[k] for r in reports], dtype=np.float64)
        finite = values[np.isfinite(values)]  # steps to goal is NaN for a seed that never succeeded
        merged[k] = round(float(finite.mean()), 4) if finite.size else None
    merged["seeds"] = [r["seed"] for r in reports]
    merged["per_seed"] = reports
    return merged


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seeds", type=int, nargs="+", default=None,
                        help="several seeds, each learner run per seed in turn; figures are means (overrides --seed)")
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    parser.add_argument("--faithful", action="store_true", help="also time the fixed 150-epoch schedule")
    parser.add_argument("--tuned", action="store_true", help="also run the tuned preset, seed by seed beside the paper's")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--authors", default=None, metavar="DIR",
                        help="a runnable copy of the authors' code (see tests/bench/authors_baseline.md)")
    args = parser.parse_args()
    if not Path(args.data).exists():
        print(json.dumps({"skipped": f"no golf-cart data at {args.data}"}))
        return 0
    torch.set_num_threads(args.threads)
    kernel = fused.kernel()  # loaded (built by make setup) before any clock starts
    task = TaskSettings()
    dynamics = KnnDynamics.from_files(args.data)
    seeds = args.seeds or [args.seed]
    runs: dict[str, list[dict]] = {"fast": [], "faithful": [], "tuned": [], "authors": []}
    for seed in seeds:  # per seed, every learner in turn: load drift on the machine hits all alike
        runs["fast"].append(run(NFQSettings(episodes=args.episodes, seed=seed), dynamics, task))
        print(f"fast: {runs['fast'][-1]}", file=sys.stderr)
        if args.faithful:
            runs["faithful"].append(run(NFQSettings.faithful(episodes=args.episodes, seed=seed), dynamics, task))
            print(f"faithful: {runs['faithful'][-1]}", file=sys.stderr)
        if args.tuned:
            runs["tuned"].append(run(NFQSettings.tuned(episodes=args.episodes, seed=seed), dynamics, task))
            print(f"tuned: {runs['tuned'][-1]}", file=sys.stderr)
        if args.authors:
            runs["authors"].append(run_authors(Path(args.authors), args.data, args.episodes, seed))
            print(f"authors: {runs['authors'][-1]}", file=sys.stderr)
    report = mean_report(runs["fast"])
    if args.faithful:
        report["faithful"] = mean_report(runs["faithful"])
        report["faithful_over_fast_wall"] = round(report["faithful"]["wall_s"] / report["wall_s"], 2)
    if args.tuned:
        report["tuned"] = mean_report(runs["tuned"])
        report["tuned_over_fast_wall"] = round(report["tuned"]["wall_s"] / report["wall_s"], 2)
    if args.authors:
        report["authors"] = mean_report(runs["authors"])
        report["authors_over_fast_wall_s"] = round(report["authors"]["wall_s"] / report["wall_s"], 2)
    report["threads"] = args.threads
    report["fit_kernel"] = "fused C" if kernel is not None else "torch"
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
