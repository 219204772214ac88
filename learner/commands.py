"""``dcmotor train`` and ``dcmotor evaluate``: the simulated learning run and its greedy test."""

from __future__ import annotations

import argparse
import ast
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from learner.evaluate import evaluate, greedy_episodes, read_policy, save_policy
from learner.figures import plot_run, plot_trajectories
from learner.nfq import LaneResult, NFQSettings, train
from learner.settings import PRESETS
from protocol.golfcart import DEFAULT_DATA_DIR
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics


def parse_overrides(pairs: list[str], settings: NFQSettings) -> NFQSettings:
    """``key=value`` pairs onto NFQSettings; values are Python literals or bare words."""
    changes = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got '{pair}'")
        key, raw = pair.split("=", 1)
        try:
            value = ast.literal_eval(raw)
        except (ValueError, SyntaxError):
            value = raw
        changes[key.strip()] = value
    return settings.replace(**changes)


def add_simulator_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--sim", choices=("auto", "knn", "physics"), default="auto",
                        help="simulator: the paper's 1-NN over recorded data, the identified physics plant, "
                             "or auto (1-NN where the data is present, else physics)")
    parser.add_argument("--data", nargs="+", default=None,
                        help=f"golf-cart .npz files or directories for the 1-NN simulator (default {DEFAULT_DATA_DIR})")
    parser.add_argument("--params", default=None, help="physics plant parameter file (default: the shipped one)")


def make_dynamics(args: argparse.Namespace) -> tuple[Dynamics, str]:
    """The simulator the options ask for, and a one-line description of it."""
    kind = args.sim
    data = args.data if args.data else [DEFAULT_DATA_DIR]
    if kind == "auto":
        kind = "knn" if args.data or DEFAULT_DATA_DIR.exists() else "physics"
    if kind == "knn":
        from simulator.knn import KnnDynamics
        dynamics = KnnDynamics.from_files(data)
        return dynamics, f"1-NN over {len(dynamics)} recorded transitions ({len(dynamics.transitions.sources)} files)"
    from simulator.plant import PlantDynamics, load_params
    params = load_params(args.params)
    return PlantDynamics(params), f"physics plant ({args.params or 'shipped parameters'})"


def summarize(result: LaneResult, wall_s: float, dynamics: Dynamics, task: TaskSettings) -> dict:
    """The figures a run is judged by, as a flat dict."""
    evaluation = evaluate([result.layers], dynamics, task, scales=[result.settings.input_scale],
                          features=result.settings.features)[0]
    return {
        "episodes": result.settings.episodes, "seed": result.settings.seed, "wall_s": round(wall_s, 3),
        "train_successes": result.train_successes, "transitions": result.transitions,
        "epochs": int(sum(entry.epochs for entry in result.log)),
        "act_s": round(sum(entry.act_s for entry in result.log), 3),
        "fit_s": round(sum(entry.fit_s for entry in result.log), 3),
        "greedy_success_rate": evaluation.success_rate, "mean_steps_to_goal": evaluation.mean_steps_to_goal,
        "greedy_mean_cost": evaluation.mean_cost, "greedy_failures": evaluation.failures,
    }


def write_run(out: Path, result: LaneResult, summary: dict, dynamics: Dynamics, task: TaskSettings) -> None:
    """Policy, per-episode log, summary and figures of one run, into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    save_policy(out / "policy.json", result.layers, result.settings.input_scale,
                meta={"settings": dataclasses.asdict(result.settings), "summary": summary}, features=result.settings.features)
    (out / "log.json").write_text(json.dumps([dataclasses.asdict(e) for e in result.log]))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    loss = np.array([e.loss for e in result.log])
    success = np.array([e.success for e in result.log], dtype=float)
    plot_run({"NFQ": {"loss": loss, "success": success}}, out / "training.png",
             title=f"NFQ, {result.settings.parameters} parameters, seed {result.settings.seed}")
    played = greedy_episodes([result.layers], dynamics, task, scales=[result.settings.input_scale],
                             features=result.settings.features)
    positions = np.where(played.live, played.next_states[..., 0], np.nan)
    plot_trajectories(np.arange(1, len(positions) + 1), positions, out / "trajectories.png")


def train_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="dcmotor train", description="NFQ in simulation (the tuned preset by default)")
    add_simulator_options(parser)
    parser.add_argument("--preset", default="tuned", help=f"NFQ settings to start from: {', '.join(PRESETS)} (default tuned)")
    parser.add_argument("--episodes", type=int, default=None, help="episodes (default 300)")
    parser.add_argument("--seed", type=int, default=None, help="seed (default 0)")
    parser.add_argument("--faithful", action="store_true",
                        help="the paper preset with the authors' fit: exactly 150 Rprop epochs per iteration")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="any NFQSettings field, e.g. gamma=0.98")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    parser.add_argument("--out", default="runs/latest", help="folder for policy, log and figures")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    if args.preset not in PRESETS:
        parser.error(f"argument --preset: unknown '{args.preset}'; choose one of {', '.join(PRESETS)}")
    if args.faithful and "--preset" in argv and args.preset != "paper":
        parser.error("argument --faithful: the authors' fit goes with the paper preset, not --preset tuned")
    try:
        settings = NFQSettings.faithful() if args.faithful else NFQSettings.preset(args.preset)
        if args.episodes is not None:
            settings = settings.replace(episodes=args.episodes)
        if args.seed is not None:
            settings = settings.replace(seed=args.seed)
        settings = parse_overrides(args.set, settings)
    except ValueError as error:
        parser.error(str(error))
    task = TaskSettings()
    dynamics, description = make_dynamics(args)
    print(f"simulator: {description}")
    print(f"settings: {settings}")
    started = time.perf_counter()

    def progress(episode: int, results: list[LaneResult]) -> None:
        entry = results[0].log[-1]
        if (episode + 1) % 25 == 0 or episode + 1 == settings.episodes:
            print(f"episode {episode + 1:4d}  {time.perf_counter() - started:7.1f} s  successes {results[0].train_successes:4d}"
                  f"  transitions {entry.transitions:6d}  loss {entry.loss:.5f}  epochs {entry.epochs:3d}", flush=True)

    result = train(settings, dynamics, task, progress)
    wall = time.perf_counter() - started
    summary = summarize(result, wall, dynamics, task)
    write_run(Path(args.out), result, summary, dynamics, task)
    print(json.dumps(summary))
    print(f"wrote {args.out}/policy.json, log.json, summary.json, training.png, trajectories.png")
    return 0


def evaluate_main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="dcmotor evaluate", description="greedy run of a saved policy from the 100 fixed starts")
    parser.add_argument("policy", help="policy.json written by 'dcmotor train'")
    add_simulator_options(parser)
    args = parser.parse_args(argv)
    try:
        saved = read_policy(args.policy)
    except ValueError as error:
        parser.error(str(error))
    dynamics, description = make_dynamics(args)
    result = evaluate([saved.weights], dynamics, scales=[saved.input_scale], features=saved.features)[0]
    print(f"simulator: {description}")
    print(json.dumps(result.as_dict()))
    return 0
