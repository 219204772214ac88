"""``dcmotor reference``: the controllers NFQ is measured against, through the same evaluation.

    dcmotor reference oracle|pid|bang_bang|authors_nets|sb3_dqn [--sim auto|knn|physics] [--starts-seed S]

Which simulator runs follows ``simulator.choice`` (``--params`` alone: physics; ``--data``:
1-NN); ``pid`` and ``bang_bang`` are tuned on the ``--params`` plant whatever ``--sim`` is, and
``authors_nets`` reads its networks from ``--data`` whatever ``--sim`` is.

| controller     | what it is                                                                      |
|----------------|----------------------------------------------------------------------------------|
| oracle         | knows the simulator: exact DP on the 1-NN model (``learner.references.oracle``), beam search on copies of the plant (``learner.references.plant_planner``) |
| pid            | position PID quantised to the +-0.1 ramp, gains tuned by search on the physics plant |
| bang_bang      | full command with a braking curve, tuned by search on the physics plant          |
| authors_nets   | the Q networks the authors' hardware runs ended with (``final_net_layers_*`` of each session) |
| sb3_dqn        | Stable-Baselines3 DQN, default settings, 75,000 steps (optional extra)          |

Each policy's ``simulator.evaluation.Evaluation`` fields go to stderr as a JSON line, and one JSON
object with all of them is the last line on stdout. Gains are tuned on starts of their own seed
(``learner.references.controllers.TUNING_SEED``), never on the evaluation's.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

from learner.references.controllers import CONTROLLERS, tune
from protocol.commandline import InputError, Parser, whole
from protocol.golfcart import DEFAULT_DATA_DIR, DataError, load_session, session_files
from protocol.policy import Weights, check_chain
from protocol.task import TaskSettings
from simulator.choice import add_simulator_options, build_simulator, choose_simulator
from simulator.dynamics import Dynamics
from simulator.evaluation import (
    EVAL_SEED,
    Controller,
    evaluate,
    evaluate_controller,
    fixed_starts,
)

REFERENCES = ("oracle", "pid", "bang_bang", "authors_nets", "sb3_dqn")


AUTHORS_LAYERS = (0, 2, 4)
"""torch.nn.Sequential indices of the authors' three Linear layers (sigmoids between them)."""


def authors_networks(data=None) -> dict[str, Weights]:
    """The final hardware Q network of every session file (4-5-5-1 over (pos, vel, voltage, action)).

    A file that is not a session, or holds no ``final_net_layers_*`` arrays, raises InputError naming it."""
    networks = {}
    try:
        files = session_files(data if data else DEFAULT_DATA_DIR)
        for path in files:
            load_session(path)  # a text file, a damaged archive, a pickle: refused by name
    except DataError as error:
        raise InputError(f"--data: {error}") from None
    for path in files:
        names = [f"final_net_layers_{i}_{part}" for i in AUTHORS_LAYERS for part in ("weight", "bias")]
        with np.load(path, allow_pickle=False) as archive:
            missing = [name for name in names if name not in archive.files]
            if missing:
                raise InputError(f"--data: {path}: holds no authors' network (missing {', '.join(missing)})")
            # stored as torch Linear layers: weight (fan_out, fan_in)
            layers = [(archive[f"final_net_layers_{i}_weight"].T.astype(np.float32),
                       archive[f"final_net_layers_{i}_bias"].astype(np.float32)) for i in AUTHORS_LAYERS]
        try:
            check_chain(layers, 3)
        except ValueError as error:
            raise InputError(f"--data: {path}: the authors' network does not chain ({error})") from None
        if not all(np.isfinite(w).all() and np.isfinite(b).all() for w, b in layers):
            raise InputError(f"--data: {path}: the authors' network holds non-finite weights")
        networks[Path(path).stem] = layers
    return networks


def oracle_for(dynamics: Dynamics, task: TaskSettings = TaskSettings(), beam: int = 256) -> Controller:
    """The planner that knows ``dynamics``: DP for the 1-NN model, beam search for the plant."""
    from simulator.knn import KnnDynamics
    from simulator.plant import PlantDynamics

    if isinstance(dynamics, KnnDynamics):
        from learner.references.oracle import KnnOracle
        return KnnOracle(dynamics, task)
    if isinstance(dynamics, PlantDynamics):
        from learner.references.plant_planner import PlantPlanner
        return PlantPlanner(dynamics.params, task, beam=beam)
    raise ValueError(f"no oracle for {type(dynamics).__name__}")


def tuned_classical(name: str, task: TaskSettings = TaskSettings(), params_path: str | None = None) -> tuple[Controller, dict]:
    """A classical controller with gains tuned by search on the physics plant (the issue's rule)."""
    from simulator.plant import PlantDynamics, load_params

    gains, score = tune(name, PlantDynamics(load_params(params_path)), task)
    return CONTROLLERS[name](**gains), {"gains": gains, "tuning": score}


def build_parser() -> Parser:
    parser = Parser(prog="dcmotor reference", description=__doc__.splitlines()[0])
    parser.add_argument("controller", help=f"one of {', '.join(REFERENCES)}")
    add_simulator_options(parser)
    parser.add_argument("--starts-seed", type=whole(0), default=EVAL_SEED,
                        help=f"evaluate on 100 uniform starts from this seed (default {EVAL_SEED}, the fixed evaluation)")
    parser.add_argument("--seeds", type=whole(0), nargs="+", default=[0], help="training seeds (sb3_dqn)")
    parser.add_argument("--beam", type=whole(1), default=256, help="beam width of the plant's planner (oracle on physics)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.controller not in REFERENCES:
        parser.error(f"argument controller: unknown '{args.controller}'; choose one of {', '.join(REFERENCES)}")
    if args.controller == "sb3_dqn":
        from learner.references.sb3_baseline import available
        if not available():
            parser.error("sb3_dqn needs stable-baselines3, an optional extra: pip install -e '.[bench]'")
    task = TaskSettings()
    tuned = args.controller in CONTROLLERS  # their gains are tuned on the --params plant, whatever --sim is
    try:
        choice = choose_simulator(args, data_used_otherwise=args.controller == "authors_nets",
                                  params_used_otherwise=tuned)
        dynamics, description = build_simulator(choice)
        networks = authors_networks(args.data) if args.controller == "authors_nets" else {}
        if tuned and args.params:
            from simulator.plant import ParamsError, load_params
            try:
                load_params(args.params)
            except ParamsError as error:
                raise InputError(f"--params: {error}") from None
    except InputError as error:
        parser.error(str(error))
    starts = fixed_starts(seed=args.starts_seed, task=task)
    print(f"simulator: {description}; starts seed {args.starts_seed}", file=sys.stderr)
    report = {"controller": args.controller, "starts_seed": args.starts_seed, "results": {}}
    started = time.perf_counter()
    if args.controller == "oracle":
        report["results"]["oracle"] = evaluate_controller(oracle_for(dynamics, task, args.beam), dynamics, task, starts).as_dict()
    elif tuned:
        controller, tuning = tuned_classical(args.controller, task, args.params)
        report["results"][args.controller] = {**evaluate_controller(controller, dynamics, task, starts).as_dict(), **tuning}
    elif args.controller == "authors_nets":
        for name, result in zip(networks, evaluate(list(networks.values()), dynamics, task, starts)):
            report["results"][name] = result.as_dict()
    else:
        from learner.references.sb3_baseline import train_dqn
        for seed in args.seeds:
            report["results"][f"seed_{seed}"] = evaluate_controller(train_dqn(dynamics, seed, task), dynamics, task, starts).as_dict()
    for name, result in report["results"].items():
        print(json.dumps({"name": name, **result}), file=sys.stderr)
    report["wall_s"] = round(time.perf_counter() - started, 2)
    print(json.dumps(report))
    return 0
