"""``dcmotor reference``: the controllers NFQ is measured against, through the same evaluation.

    dcmotor reference oracle|pid|bang_bang|authors_nets|sb3_dqn [--sim auto|knn|physics] [--starts-seed S]

| controller     | what it is                                                                      |
|----------------|----------------------------------------------------------------------------------|
| oracle         | knows the simulator: exact DP on the 1-NN model (``learner.oracle``), beam search on copies of the plant (``learner.plant_planner``) |
| pid            | position PID quantised to the +-0.1 ramp, gains tuned by search on the physics plant |
| bang_bang      | full command with a braking curve, tuned by search on the physics plant          |
| authors_nets   | the Q networks the authors' hardware runs ended with (``final_net_layers_*`` of each session) |
| sb3_dqn        | Stable-Baselines3 DQN, default settings, 75,000 steps (optional extra)          |

Each policy's ``learner.evaluate.Evaluation`` fields go to stderr as a JSON line, and one JSON
object with all of them is the last line on stdout. Gains are tuned on starts of their own seed
(``learner.controllers.TUNING_SEED``), never on the evaluation's.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from learner.commands import add_simulator_options, make_dynamics
from learner.controllers import CONTROLLERS, tune
from learner.evaluate import EVAL_SEED, Controller, evaluate, evaluate_controller, fixed_starts
from protocol.golfcart import DEFAULT_DATA_DIR, session_files
from protocol.policy import Weights
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics

REFERENCES = ("oracle", "pid", "bang_bang", "authors_nets", "sb3_dqn")


def authors_networks(data=None) -> dict[str, Weights]:
    """The final hardware Q network of every session file (4-5-5-1 over (pos, vel, voltage, action))."""
    networks = {}
    for path in session_files(data if data else DEFAULT_DATA_DIR):
        with np.load(path, allow_pickle=False) as archive:
            # stored as torch Linear layers: weight (fan_out, fan_in)
            networks[Path(path).stem] = [(archive[f"final_net_layers_{i}_weight"].T.astype(np.float32),
                                          archive[f"final_net_layers_{i}_bias"].astype(np.float32)) for i in (0, 2, 4)]
    return networks


def oracle_for(dynamics: Dynamics, task: TaskSettings = TaskSettings(), beam: int = 256) -> Controller:
    """The planner that knows ``dynamics``: DP for the 1-NN model, beam search for the plant."""
    from simulator.knn import KnnDynamics
    from simulator.plant import PlantDynamics

    if isinstance(dynamics, KnnDynamics):
        from learner.oracle import KnnOracle
        return KnnOracle(dynamics, task)
    if isinstance(dynamics, PlantDynamics):
        from learner.plant_planner import PlantPlanner
        return PlantPlanner(dynamics.params, task, beam=beam)
    raise ValueError(f"no oracle for {type(dynamics).__name__}")


def tuned_classical(name: str, task: TaskSettings = TaskSettings(), params_path: str | None = None) -> tuple[Controller, dict]:
    """A classical controller with gains tuned by search on the physics plant (the issue's rule)."""
    from simulator.plant import PlantDynamics, load_params

    gains, score = tune(name, PlantDynamics(load_params(params_path)), task)
    return CONTROLLERS[name](**gains), {"gains": gains, "tuning": score}


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="dcmotor reference", description=__doc__.splitlines()[0])
    parser.add_argument("controller", help=f"one of {', '.join(REFERENCES)}")
    add_simulator_options(parser)
    parser.add_argument("--starts-seed", type=int, default=EVAL_SEED,
                        help=f"evaluate on 100 uniform starts from this seed (default {EVAL_SEED}, the fixed evaluation)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (sb3_dqn)")
    parser.add_argument("--beam", type=int, default=256, help="beam width of the plant's planner (oracle on physics)")
    args = parser.parse_args(argv)
    if args.controller not in REFERENCES:
        parser.error(f"argument controller: unknown '{args.controller}'; choose one of {', '.join(REFERENCES)}")
    if args.beam < 1:
        parser.error(f"argument --beam: must be >= 1, got {args.beam}")
    if args.controller == "sb3_dqn":
        from learner.sb3_baseline import available
        if not available():
            parser.error("sb3_dqn needs stable-baselines3, an optional extra: pip install -e '.[bench]'")
    task = TaskSettings()
    try:
        dynamics, description = make_dynamics(args)
    except (ValueError, OSError) as error:
        parser.error(str(error))
    starts = fixed_starts(seed=args.starts_seed, task=task)
    print(f"simulator: {description}; starts seed {args.starts_seed}", file=sys.stderr)
    report = {"controller": args.controller, "starts_seed": args.starts_seed, "results": {}}
    started = time.perf_counter()
    if args.controller == "oracle":
        report["results"]["oracle"] = evaluate_controller(oracle_for(dynamics, task, args.beam), dynamics, task, starts).as_dict()
    elif args.controller in CONTROLLERS:
        controller, tuning = tuned_classical(args.controller, task, args.params)
        report["results"][args.controller] = {**evaluate_controller(controller, dynamics, task, starts).as_dict(), **tuning}
    elif args.controller == "authors_nets":
        networks = authors_networks(args.data)
        for name, result in zip(networks, evaluate(list(networks.values()), dynamics, task, starts)):
            report["results"][name] = result.as_dict()
    else:
        from learner.sb3_baseline import train_dqn
        for seed in args.seeds:
            report["results"][f"seed_{seed}"] = evaluate_controller(train_dqn(dynamics, seed, task), dynamics, task, starts).as_dict()
    for name, result in report["results"].items():
        print(json.dumps({"name": name, **result}), file=sys.stderr)
    report["wall_s"] = round(time.perf_counter() - started, 2)
    print(json.dumps(report))
    return 0
