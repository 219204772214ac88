"""``dcmotor reproduce``: the paper's Fig. 3 sweeps and its best-settings run, next to its numbers.

Each sweep varies one factor of the best settings (91 parameters, hint 2 %, linear exploration,
reset every 50, exponential curriculum) over five values, five seeds each, 290 training
episodes (as the paper) then a greedy test from the 100 fixed starts. The best-settings run is
300 episodes. The seeds of one configuration train together as lanes of one network pass;
configurations run in parallel worker processes, one torch thread each.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path

import numpy as np

from learner.core.settings import NFQSettings

SWEEPS: dict[str, tuple[str, list]] = {
    "a_parameters": ("parameters", [39, 61, 91, 121, 171]),
    "b_hint": ("hint_percent", [1.0, 2.0, 5.0, 10.0, 20.0]),
    "c_exploration": ("exploration", ["none", "constant_2", "constant_10", "linear", "exponential"]),
    "d_reset": ("reset_every", [0, 1, 10, 50, 100]),
    "e_starts": ("starts", ["gaussian_0.15", "gaussian_0.3", "uniform", "curriculum_linear", "curriculum_exponential"]),
}
PAPER_LOSS = {
    "a_parameters": {91: 0.38}, "b_hint": {2.0: 0.33}, "c_exploration": {"linear": 0.27},
    "d_reset": {50: 0.34}, "e_starts": {"curriculum_exponential": 0.26},
}
"""The per-episode losses the paper quotes for the best value of each sweep."""
PAPER_BEST = {"episodes": 300, "train_successes": 75, "wall_s": 113.0, "final_loss": 0.17}
SWEEP_EPISODES = 290


def _train_group(job: dict) -> dict:
    """Worker: train the seeds of one configuration as lanes, evaluate them greedily."""
    import torch

    torch.set_num_threads(1)
    from simulator.evaluation import evaluate
    from simulator.knn import KnnDynamics

    dynamics = KnnDynamics.from_files(job["data"])
    lanes = [NFQSettings(**settings) for settings in job["lanes"]]
    started = time.perf_counter()
    from learner.core.loop import train_lanes

    results = train_lanes(lanes, dynamics)
    wall = time.perf_counter() - started
    evaluations = evaluate([r.layers for r in results], dynamics, scales=[r.settings.input_scale for r in results])
    return {
        "key": job["key"], "wall_s": wall,
        "loss": [[e.loss for e in r.log] for r in results],
        "success": [[float(e.success) for e in r.log] for r in results],
        "train_successes": [r.train_successes for r in results],
        "greedy_success_rate": [e.success_rate for e in evaluations],
        "mean_steps_to_goal": [e.mean_steps_to_goal for e in evaluations],
    }


def build_jobs(seeds: list[int], data: list[str], sweeps: list[str], best: bool, episodes: int | None,
               base: NFQSettings) -> list[dict]:
    """One job per distinct configuration (the best settings appear in every sweep but run once)."""
    configs: dict[str, NFQSettings] = {}
    for name in sweeps:
        field, values = SWEEPS[name]
        for value in values:
            settings = base.replace(episodes=episodes or SWEEP_EPISODES, **{field: value})
            configs.setdefault(_key(settings), settings)
    if best:
        settings = base.replace(episodes=episodes or PAPER_BEST["episodes"])
        configs.setdefault(_key(settings), settings)
    return [{"key": key, "data": data, "lanes": [asdict(s.replace(seed=seed)) for seed in seeds]}
            for key, s in configs.items()]


def _key(settings: NFQSettings) -> str:
    return json.dumps({k: v for k, v in asdict(settings).items() if k != "seed"}, sort_keys=True)


def _row(result: dict) -> dict:
    loss = np.array(result["loss"])
    return {
        "final_loss": float(loss[:, -10:].mean()),
        "train_successes": float(np.mean(result["train_successes"])),
        "greedy_success_rate": float(np.mean(result["greedy_success_rate"])),
        "greedy_success_sd": float(np.std(result["greedy_success_rate"])),
        "wall_s_per_seed": result["wall_s"] / loss.shape[0],
    }


def report(results: dict[str, dict], sweeps: list[str], best: bool, base: NFQSettings, episodes: int | None,
           out: Path) -> dict:
    """Print the table beside the paper's numbers, draw the figures, return everything as a dict."""
    from learner.commands.figures import plot_run

    table: dict[str, dict] = {}
    for name in sweeps:
        field, values = SWEEPS[name]
        print(f"\n({name[0]}) {field}: mean over seeds; loss = mean of the last 10 episodes")
        print(f"{'value':>24} {'loss':>8} {'paper':>7} {'train succ':>11} {'greedy':>8} {'s/seed':>8}")
        curves = {}
        for value in values:
            key = _key(base.replace(episodes=episodes or SWEEP_EPISODES, **{field: value}))
            row = _row(results[key])
            paper = PAPER_LOSS[name].get(value)
            table.setdefault(name, {})[str(value)] = {**row, "paper_loss": paper}
            print(f"{str(value):>24} {row['final_loss']:8.4f} {paper if paper is not None else '':>7} "
                  f"{row['train_successes']:11.1f} {row['greedy_success_rate']:8.2f} {row['wall_s_per_seed']:8.1f}")
            curves[f"{field}={value}"] = {"loss": np.array(results[key]["loss"]), "success": np.array(results[key]["success"])}
        plot_run(curves, out / f"fig3_{name}.png", title=f"Fig. 3 ({name[0]}): {field}")
    if best:
        key = _key(base.replace(episodes=episodes or PAPER_BEST["episodes"]))
        row = _row(results[key])
        table["best"] = {**row, "paper": PAPER_BEST}
        print(f"\nbest settings, {episodes or PAPER_BEST['episodes']} episodes: train successes {row['train_successes']:.1f} "
              f"(paper {PAPER_BEST['train_successes']}), greedy success {row['greedy_success_rate']:.2f}, "
              f"final loss {row['final_loss']:.4f} (paper {PAPER_BEST['final_loss']}), "
              f"{row['wall_s_per_seed']:.1f} s per seed (paper {PAPER_BEST['wall_s']} s on an M1)")
        plot_run({"best settings": {"loss": np.array(results[key]["loss"]), "success": np.array(results[key]["success"])}},
                 out / "fig2_best.png", title="best settings (Fig. 2 right)")
    (out / "reproduce.json").write_text(json.dumps(table, indent=1))
    return table


def build_parser() -> argparse.ArgumentParser:
    from protocol.commandline import Parser, whole
    from protocol.golfcart import DEFAULT_DATA_DIR

    parser = Parser(prog="dcmotor reproduce", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sweeps", nargs="*", default=list(SWEEPS), choices=list(SWEEPS), help="which sweeps")
    parser.add_argument("--no-best", action="store_true", help="skip the 300-episode best-settings run")
    parser.add_argument("--seeds", type=whole(1), default=5, help="seeds per configuration (default 5)")
    parser.add_argument("--episodes", type=whole(1), default=None, help="override episodes (for a quick look)")
    parser.add_argument("--workers", type=whole(1), default=min(2, os.cpu_count() or 1), help="parallel processes")
    parser.add_argument("--data", nargs="+", default=[str(DEFAULT_DATA_DIR)], help="golf-cart sessions for the 1-NN simulator")
    parser.add_argument("--out", default="runs/reproduce", help="folder for reproduce.json and the figures (checked first)")
    return parser


def main(argv: list[str] | None = None) -> int:
    from protocol.commandline import InputError, output_dir
    from protocol.golfcart import DataError, load_transitions, session_files

    parser = build_parser()
    args = parser.parse_args(argv)
    if not args.sweeps and args.no_best:
        parser.error("nothing to run: --sweeps is empty and --no-best skips the best-settings run")
    try:
        data = [str(path) for path in session_files(args.data)]
        load_transitions(data)  # refused here, by name, rather than in every worker
    except DataError as error:
        parser.error(f"--data: {error}")
    try:
        out = output_dir(args.out)
    except InputError as error:
        parser.error(str(error))
    base = NFQSettings()
    jobs = build_jobs(list(range(args.seeds)), data, args.sweeps, not args.no_best, args.episodes, base)
    print(f"{len(jobs)} configurations x {args.seeds} seeds on {args.workers} worker(s)")
    started = time.perf_counter()
    results = {}
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        for result in pool.map(_train_group, jobs):
            results[result["key"]] = result
            print(f"  done {len(results)}/{len(jobs)} ({time.perf_counter() - started:.0f} s)", flush=True)
    report(results, args.sweeps, not args.no_best, base, args.episodes, out)
    print(f"\nwrote {out}/reproduce.json and figures; total {time.perf_counter() - started:.0f} s")
    return 0
