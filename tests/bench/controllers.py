"""Every controller on the same 100 starts, in both simulators: the table "a controller that works".

    python tests/bench/controllers.py [--seeds 0 1 ... 7] [--starts-seed S ...] [--sims knn physics]
                                      [--sb3-seeds 0 1] [--cart-starts 20] [--cart-seeds 0 1] [--episodes N] [--data DIR]
                                      [--tuned-set KEY=VALUE ...]

Per simulator and controller: success rate, mean steps to the goal, failures (entered the
forbidden set), mean cost, through ``simulator.evaluation`` (success = in the goal set at step 250).
``oracle`` knows the simulator (exact DP on the 1-NN model, beam search on the plant); ``pid`` and
``bang_bang`` are tuned by search on the physics plant (on starts of their own seed); ``authors_nets``
are the authors' final hardware networks (mean, min and max over the 8 sessions); ``sb3_dqn`` is
Stable-Baselines3 DQN with default settings and 75,000 steps (where installed, means over
``--sb3-seeds``); ``nfq_paper`` and ``nfq_tuned`` (the preset with any ``--tuned-set`` changes) train 300 episodes per seed (lanes of one run, means
and standard deviations over ``--seeds``; training never sees the evaluation's starts). For
``nfq_*`` also the steps ratio to the oracle on the starts both solve, and to bang-bang on the starts
NFQ and bang-bang both solve (``steps_ratio_to_bang_bang``: head to head, where each one's own mean
steps are over the starts it solves, so the one that fails more keeps only its easier starts).
With ``--tuned-set lookahead=D`` the ``nfq_tuned`` rows act through each run's own model, as they were
validated (``learner.core.lookahead``); the cart part and ``--save-networks`` have the networks alone.
``cart`` runs the classical controllers on the virtual cart in real time from the first ``--cart-starts`` starts (0: skip).
``cart``: the classical controllers and the ``nfq_tuned`` networks of ``--cart-seeds`` on the virtual
cart. A real-time run must not be starved of the CPU: with the learning under ``nice``, run the cart
part on its own (``--cart-starts 0 --save-networks DIR``, then ``cart_loop.py DIR``); ``transfer.py
DIR`` runs the saved networks in the other simulator. ``--starts-seed`` (default: the fixed starts and
those of seed 2612, which no tuning or selection has seen) evaluates the same networks and
references from more start sets, under ``other_starts``.
The two simulators' halves run side by side, a process each (on 2 cores or more); the cart part
waits for both, so that its real-time episodes have the CPU.
Last line: one JSON object, keys ``knn``, ``physics`` (controller -> figures), ``cart``, ``seeds``.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from learner.core.loop import played_as_validated, train_lanes  # noqa: E402
from learner.core.settings import NFQSettings, parse_overrides  # noqa: E402
from learner.references.command import authors_networks, oracle_for, tuned_classical  # noqa: E402
from learner.references.sb3_baseline import available as sb3_available  # noqa: E402
from protocol.golfcart import DEFAULT_DATA_DIR  # noqa: E402
from protocol.policy_file import save_policy  # noqa: E402
from protocol.task import TaskSettings  # noqa: E402
from simulator.evaluation import EVAL_SEED, controller_episodes, evaluations_of, fixed_starts, greedy_episodes  # noqa: E402

TASK = TaskSettings()


def figures(played, lanes: int) -> tuple[list[dict], np.ndarray]:
    """Per lane: the evaluation's figures; and steps to goal per (lane, start), NaN where it failed."""
    steps = played.steps_to_goal(TASK.episode_steps, TASK).reshape(lanes, -1)
    return [e.as_dict() for e in evaluations_of(played, lanes, TASK)], steps


def mean_over(rows: list[dict], extra: dict | None = None) -> dict:
    """Means (and spread) of the numeric figures of several runs."""
    out = {}
    for key in ("success_rate", "mean_steps_to_goal", "failures", "mean_cost"):
        values = np.array([r[key] for r in rows], dtype=np.float64)
        finite = values[np.isfinite(values)]
        out[key] = round(float(finite.mean()), 4) if finite.size else None
        out[f"{key}_std"] = round(float(finite.std()), 4) if finite.size else None
    out["per_seed"] = rows
    return {**out, **(extra or {})}


def steps_ratio(steps: np.ndarray, reference_steps: np.ndarray) -> float | None:
    """Mean steps over the starts both solve, divided by the reference's mean there (pooled over
    lanes): ``steps`` per (lane, start), ``reference_steps`` per start, NaN where one failed."""
    both = np.isfinite(steps) & np.isfinite(reference_steps)[None, :]
    if not both.any():
        return None
    return round(float(steps[both].mean() / np.broadcast_to(reference_steps, steps.shape)[both].mean()), 3)


def train_nfq(settings: NFQSettings, seeds: list[int], dynamics) -> tuple[list, dict]:
    """One lane per seed: the final networks and what training says about them."""
    started = time.perf_counter()
    results = train_lanes([settings.replace(seed=s) for s in seeds], dynamics, TASK)
    return results, {"wall_s_per_seed": round((time.perf_counter() - started) / len(seeds), 1),
                     "parameters": settings.parameter_count}


def nfq(results: list, training: dict, dynamics, starts: np.ndarray, oracle_steps: np.ndarray,
        bang_bang_steps: np.ndarray) -> dict:
    """The trained networks run from ``starts`` as they were validated: greedily, or with ``lookahead``
    through each run's own model."""
    played = played_as_validated(results, dynamics, TASK, starts)
    rows, steps = figures(played, len(results))
    for row, result in zip(rows, results):
        row["train_successes"] = result.train_successes
    return mean_over(rows, {"steps_ratio_to_oracle": steps_ratio(steps, oracle_steps),
                            "steps_ratio_to_bang_bang": steps_ratio(steps, bang_bang_steps), **training})


def tuned_settings(args: argparse.Namespace) -> NFQSettings:
    """The ``nfq_tuned`` row's settings: the preset, ``--tuned-set`` pairs on top."""
    return parse_overrides(args.tuned_set, NFQSettings.tuned(episodes=args.episodes))


def make_simulator(name: str, args: argparse.Namespace):
    if name == "knn":
        from simulator.knn import KnnDynamics
        return KnnDynamics.from_files(args.data)
    from simulator.plant import PlantDynamics, load_params
    return PlantDynamics(load_params())


def simulator(name: str, dynamics, args: argparse.Namespace, classical: dict, start_sets: list[np.ndarray],
              tuned_networks: list) -> dict:
    """Every controller from the first start set; the oracle, the classical controllers and NFQ also
    from the others (``other_starts``: the same trained networks, on starts nobody looked at)."""
    report = {}
    trained = {}
    for key, settings in (("nfq_paper", NFQSettings.paper(episodes=args.episodes)),
                          ("nfq_tuned", tuned_settings(args))):
        trained[key] = train_nfq(settings, args.seeds, dynamics)
    tuned_networks.extend(r.layers for r in trained["nfq_tuned"][0])
    for index, starts in enumerate(start_sets):
        figures_here = {}
        started = time.perf_counter()
        rows, oracle_steps = figures(controller_episodes(oracle_for(dynamics, TASK, args.beam), dynamics, TASK, starts), 1)
        figures_here["oracle"] = {**rows[0], "wall_s": round(time.perf_counter() - started, 1),
                                  "solvable_starts": int(np.isfinite(oracle_steps).sum())}
        oracle_steps = oracle_steps[0]
        classical_steps = {}
        for key, (controller, tuning) in classical.items():
            rows, steps = figures(controller_episodes(controller, dynamics, TASK, starts), 1)
            figures_here[key] = {**rows[0], "steps_ratio_to_oracle": steps_ratio(steps, oracle_steps), **tuning}
            classical_steps[key] = steps[0]
        for key, (results, training) in trained.items():
            figures_here[key] = nfq(results, training, dynamics, starts, oracle_steps, classical_steps["bang_bang"])
            print(f"{name} starts {args.starts_seed[index]} {key}: {figures_here[key]['success_rate']} "
                  f"+- {figures_here[key]['success_rate_std']}, steps x{figures_here[key]['steps_ratio_to_oracle']} "
                  f"(x{figures_here[key]['steps_ratio_to_bang_bang']} bang-bang's on the starts both solve)",
                  file=sys.stderr)
        if index == 0:
            report.update(figures_here)
        else:
            report.setdefault("other_starts", {})[str(args.starts_seed[index])] = figures_here
    starts = start_sets[0]
    networks = authors_networks(args.data)
    rows, _ = figures(greedy_episodes(list(networks.values()), dynamics, TASK, starts), len(networks))
    report["authors_nets"] = {**mean_over(rows), "success_min": min(r["success_rate"] for r in rows),
                              "success_max": max(r["success_rate"] for r in rows)}
    if sb3_available() and args.sb3_seeds:
        from learner.references.sb3_baseline import train_dqn
        started = time.perf_counter()
        runs = [figures(controller_episodes(train_dqn(dynamics, seed, TASK), dynamics, TASK, starts), 1)[0][0]
                for seed in args.sb3_seeds]
        report["sb3_dqn"] = mean_over(runs, {"seeds": args.sb3_seeds,
                                             "wall_s_per_seed": round((time.perf_counter() - started) / len(runs), 1)})
    return report


def simulator_half(name: str, args: argparse.Namespace, classical: dict, start_sets: list[np.ndarray]) -> tuple[dict, list]:
    """One simulator's figures and its ``nfq_tuned`` networks, in a process of its own."""
    torch.set_num_threads(1)
    networks: list = []
    return simulator(name, make_simulator(name, args), args, classical, start_sets, networks), networks


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(8)))
    parser.add_argument("--starts-seed", type=int, nargs="+", default=[EVAL_SEED, 2612],
                        help="evaluation start sets: the first gives the main figures, the others other_starts")
    parser.add_argument("--sims", nargs="+", default=["knn", "physics"], choices=["knn", "physics"])
    parser.add_argument("--sb3-seeds", type=int, nargs="*", default=[0, 1])
    parser.add_argument("--cart-starts", type=int, default=20)
    parser.add_argument("--cart-seeds", type=int, nargs="*", default=[0, 1], help="nfq_tuned seeds run on the cart")
    parser.add_argument("--episodes", type=int, default=300, help="NFQ training episodes (300: the issue's budget)")
    parser.add_argument("--save-networks", metavar="DIR", help="write the nfq_tuned networks as policy files here "
                        "(for tests/bench/cart_loop.py, which runs them on the cart at normal priority)")
    parser.add_argument("--tuned-set", nargs="*", default=[], metavar="KEY=VALUE",
                        help="changes to the tuned preset for the nfq_tuned row (e.g. goal_margin=0.1)")
    parser.add_argument("--beam", type=int, default=256)
    parser.add_argument("--data", default=str(DEFAULT_DATA_DIR))
    args = parser.parse_args()
    try:
        tuned_settings(args)
    except ValueError as error:
        parser.error(f"--tuned-set: {error}")
    if "knn" in args.sims and not Path(args.data).exists():
        print(f"no golf-cart data at {args.data}: the 1-NN simulator is left out", file=sys.stderr)
        args.sims = [s for s in args.sims if s != "knn"]
    torch.set_num_threads(1)
    start_sets = [fixed_starts(seed=seed, task=TASK) for seed in args.starts_seed]
    classical = {name: tuned_classical(name, TASK) for name in ("pid", "bang_bang")}
    report: dict = {"seeds": args.seeds, "starts_seed": args.starts_seed, "episodes": args.episodes}
    tuned = {}
    # the two simulators' halves are independent single-threaded jobs: one process each, side by side
    # on a machine of two cores or more (the cart part, which runs in real time, waits for both)
    workers = max(1, min(len(args.sims), os.cpu_count() or 1))
    with ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn")) as pool:
        halves = {name: pool.submit(simulator_half, name, args, classical, start_sets) for name in args.sims}
        for name, half in halves.items():
            report[name], tuned[name] = half.result()
    settings = tuned_settings(args)
    if args.save_networks:
        folder = Path(args.save_networks)
        folder.mkdir(parents=True, exist_ok=True)
        for learned, networks in tuned.items():
            for seed, network in zip(args.seeds, networks):
                save_policy(folder / f"tuned_{learned}_seed{seed}.json", network, settings.input_scale,
                            {"learned_in": learned, "seed": seed}, settings.features)
    if args.cart_starts:
        from cart_loop import cart_report
        report["cart"] = cart_report(classical, {learned: [tuned[learned][args.seeds.index(s)] for s in args.cart_seeds]
                                                 for learned in args.sims}, start_sets[0][:args.cart_starts], settings)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
