"""``dcmotor train``: a simulated learning run, its greedy test, and what it writes (``dcmotor evaluate``
runs a saved policy again: ``learner.commands.evaluate``).

Every input (options, settings, the simulator's files, the policy file, the output folder) is
checked before any work, and a refusal is one line naming what is wrong, exit status 2
(``protocol.commandline``). Which simulator runs: ``simulator.choice``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch

from learner.commands.figures import plot_run, plot_trajectories
from learner.core.lookahead import OWN_MODEL_FILE
from learner.core.loop import LaneResult, played_as_validated, train
from learner.core.settings import PRESETS, NFQSettings, parse_overrides
from protocol.commandline import InputError, Parser, output_dir, whole
from protocol.policy_file import save_policy
from protocol.task import TaskSettings
from simulator.choice import (
    SimulatorChoice,
    add_simulator_options,
    build_simulator,
    choose_simulator,
)
from simulator.dynamics import Dynamics
from simulator.evaluation import evaluate, evaluations_of
from simulator.rollout import Episodes


def run_summary(result: LaneResult, wall_s: float, dynamics: Dynamics, task: TaskSettings,
                played: Episodes | None = None) -> dict:
    """The figures a run is judged by, as a flat dict: of the controller as it was validated (with
    ``lookahead``, through the run's own model; ``played``: its episodes from the fixed starts, if
    already run), and of the policy file's network acting alone."""
    scales, features = [result.settings.input_scale], result.settings.features
    played = played_as_validated([result], dynamics, task) if played is None else played
    evaluation = evaluations_of(played, 1, task)[0]
    alone = evaluation if result.model is None else evaluate([result.layers], dynamics, task, scales=scales,
                                                              features=features)[0]
    return {
        "episodes": result.settings.episodes, "seed": result.settings.seed, "wall_s": round(wall_s, 3),
        "train_successes": result.train_successes, "transitions": result.transitions,
        "epochs": int(sum(entry.epochs for entry in result.log)),
        "act_s": round(sum(entry.act_s for entry in result.log), 3),
        "fit_s": round(sum(entry.fit_s for entry in result.log), 3),
        "greedy_success_rate": evaluation.success_rate, "mean_steps_to_goal": evaluation.mean_steps_to_goal,
        "greedy_mean_cost": evaluation.mean_cost, "greedy_failures": evaluation.failures,
        "lookahead": result.settings.lookahead,
        # with greedy_members the validation may have chosen a member that acts on its network alone
        "acts_through_lookahead": result.model is not None,
        # what an actor gets from policy.json (a snapshot carries the network alone); dcmotor evaluate
        # acts through the run's own model, written beside it, as the run was validated
        "network_alone_success_rate": alone.success_rate, "network_alone_mean_steps_to_goal": alone.mean_steps_to_goal,
        "network_alone_failures": alone.failures,
    }


def write_run(out: Path, result: LaneResult, summary: dict, played: Episodes,
              simulator: SimulatorChoice | None = None) -> None:
    """Policy, per-episode log, summary and figures of one run, into ``out`` (``played``: the run's
    episodes from the fixed starts, as it was validated, for the trajectories)."""
    out.mkdir(parents=True, exist_ok=True)
    meta = {"settings": dataclasses.asdict(result.settings), "summary": summary}
    if result.model is not None:   # the controller is the network through this model: dcmotor evaluate uses it
        result.model.save(out / OWN_MODEL_FILE)
        meta["own_model"] = OWN_MODEL_FILE
    else:
        (out / OWN_MODEL_FILE).unlink(missing_ok=True)   # a model left by an earlier run in this folder is not this one's
    save_policy(out / "policy.json", result.layers, result.settings.input_scale, meta=meta,
                features=result.settings.features, simulator=None if simulator is None else simulator.record())
    (out / "log.json").write_text(json.dumps([dataclasses.asdict(e) for e in result.log]))
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    loss = np.array([e.loss for e in result.log])
    success = np.array([e.success for e in result.log], dtype=float)
    plot_run({"NFQ": {"loss": loss, "success": success}}, out / "training.png",
             title=f"NFQ, {result.settings.parameters} parameters, seed {result.settings.seed}")
    positions = np.where(played.live, played.next_states[..., 0], np.nan)
    plot_trajectories(np.arange(1, len(positions) + 1), positions, out / "trajectories.png")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor train", description="NFQ in simulation (the tuned preset by default)")
    add_simulator_options(parser)
    parser.add_argument("--preset", default="tuned", help=f"NFQ settings to start from: {', '.join(PRESETS)} (default tuned)")
    parser.add_argument("--episodes", type=whole(1), default=None, help="episodes (default 300)")
    parser.add_argument("--seed", type=whole(0), default=None, help="seed, a whole number >= 0 (default 0)")
    parser.add_argument("--faithful", action="store_true",
                        help="the paper preset with the authors' fit: exactly 150 Rprop epochs per iteration")
    parser.add_argument("--set", nargs="*", action="extend", default=[], metavar="KEY=VALUE",
                        help="any NFQSettings field, e.g. gamma=0.98 input_scale=(1.0,25.0,1.0) mirror=True")
    parser.add_argument("--threads", type=whole(1), default=1, help="torch threads (default 1)")
    parser.add_argument("--out", default="runs/latest", help="folder for policy, log and figures (checked before training)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
    try:
        choice = choose_simulator(args)
        dynamics, description = build_simulator(choice)
        out = output_dir(args.out)  # last: a refused input leaves no folder behind
    except InputError as error:
        parser.error(str(error))
    torch.set_num_threads(args.threads)
    task = TaskSettings()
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
    played = played_as_validated([result], dynamics, task)
    summary = run_summary(result, wall, dynamics, task, played)
    write_run(out, result, summary, played, choice)
    print(json.dumps(summary))
    print(f"wrote {out}/policy.json, log.json, summary.json, training.png, trajectories.png")
    return 0
