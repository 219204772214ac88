"""``dcmotor evaluate``: a saved policy run greedily, on a simulator or on a device.

| where          | how                                                                             |
|----------------|---------------------------------------------------------------------------------|
| a simulator    | from the 100 fixed starts, on the simulator the policy was trained on (recorded |
|                | in the policy file) unless ``--sim``, ``--data`` or ``--params`` say otherwise    |
| ``--port PATH``| on the device itself (a cart, or anything speaking the firmware's protocol):    |
|                | ``--starts`` of the fixed starts, the wheel driven to each and settled first    |
| how it acts    | as ``dcmotor train`` validated it: through the run's own model with the run's   |
|                | lookahead where the policy file names one (``own_model.npz`` beside it), else   |
|                | greedily; ``--network-alone`` (and the device test) runs the network by itself  |

One JSON line of figures (``simulator.evaluation.Evaluation`` or ``actor.device_test.DeviceEvaluation``).
It sits with the application because the device test needs the actor's driver and the simulator
test the simulator; neither needs the learner.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from protocol.commandline import InputError, Parser, fail, whole
from protocol.policy import QNetwork
from protocol.policy_file import PolicyError, SavedPolicy, read_policy
from protocol.task import TaskSettings
from simulator.choice import add_simulator_options, build_simulator, choose_simulator
from simulator.evaluation import Chooser, evaluations_of, fixed_starts, greedy_episodes

TASK = TaskSettings()


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor evaluate", description="greedy run of a saved policy: from the 100 fixed starts on "
                                                         "the simulator it was trained on, or on a device (--port)")
    parser.add_argument("policy", help="policy.json written by 'dcmotor train' or 'dcmotor up'")
    add_simulator_options(parser, recorded=True)
    parser.add_argument("--port", help="run on this device instead (a serial port, or the path 'dcmotor virtual-cart' "
                                       "prints); the wheel is driven to each start first")
    parser.add_argument("--starts", type=whole(1, 100), default=None,
                        help="with --port: how many of the fixed starts (default 20)")
    parser.add_argument("--priority", type=whole(0, 99), default=50,
                        help="with --port: SCHED_FIFO priority of the loop where permitted (0: none; default 50)")
    parser.add_argument("--network-alone", action="store_true",
                        help="run the network greedily, without the lookahead through the run's own model the "
                             "policy file names (what an actor acting on a snapshot gets)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        saved = read_policy(args.policy)
        if args.port:
            if args.sim or args.data or args.params:
                raise InputError("--port runs the policy on a device; --sim, --data and --params name a simulator")
            if not Path(args.port).exists() and "://" not in args.port:
                raise InputError(f"--port {args.port}: no such serial device")
            return _on_device(saved, args)
        if args.starts is not None:
            raise InputError("--starts goes with --port (the simulator test runs the 100 fixed starts)")
        if saved.simulator is None and args.sim is None and not args.data and not args.params:
            print(f"{args.policy} does not record its simulator (written before policies kept it); using --sim auto")
        choice = choose_simulator(args, saved.simulator, args.policy)
        chooser, acting = (None, "greedily") if args.network_alone else _as_validated(saved, args.policy)
        dynamics, description = build_simulator(choice)
    except (PolicyError, InputError) as error:
        fail(parser.prog, error)
    played = greedy_episodes([saved.weights], dynamics, TASK, None, [saved.input_scale], saved.features, chooser)
    print(f"simulator: {description}; the network acting {acting}")
    print(json.dumps(evaluations_of(played, 1, TASK)[0].as_dict()))
    return 0


def _as_validated(saved: SavedPolicy, path: str) -> tuple[Chooser | None, str]:
    """How the policy acts as its run validated it: through the model its file names, else greedily."""
    from learner.core.lookahead import OwnModel, lookahead_chooser   # torch: only for a policy that looks ahead

    name = saved.meta.get("own_model")
    if name is None:
        return None, "greedily"
    settings = saved.meta.get("settings") if isinstance(saved.meta.get("settings"), dict) else {}
    depth, transform = settings.get("lookahead"), settings.get("value_transform")
    bare_name = isinstance(name, str) and name not in ("", ".", "..") and Path(name).name == name
    if not bare_name or not isinstance(depth, int) or depth < 1 or not isinstance(transform, str):
        raise InputError(f"{path}: meta 'own_model' needs the name of a file beside it and the run's settings "
                         f"(lookahead >= 1, value_transform); got own_model={name!r}, lookahead={depth!r}")
    model_path = Path(path).parent / name
    if not model_path.is_file():
        raise InputError(f"{path} acts through its run's own model {model_path}, which is missing "
                         f"(--network-alone runs the network by itself)")
    try:
        model = OwnModel.load(model_path, TASK)
    except ValueError as error:
        raise InputError(str(error)) from None
    return lookahead_chooser([model], depth, TASK, transform), \
        f"through a {depth}-step lookahead in the run's own model ({model.rows} transitions, {model_path})"


def _on_device(saved, args: argparse.Namespace) -> int:
    from actor.device_test import DEVICE_STARTS, greedy_on_device

    if saved.meta.get("own_model") and not args.network_alone:
        print("the device test runs the network alone (an actor carries no model of the run's transitions)")
    network = QNetwork(saved.weights, tuple(float(v) for v in saved.input_scale), saved.features)
    result = greedy_on_device(args.port, network, fixed_starts(args.starts or DEVICE_STARTS), priority=args.priority)
    print(f"device: {args.port}, {result.starts} episodes in {result.seconds:.0f} s")
    print(json.dumps(result.as_dict()))
    return 1 if result.lost else 0
