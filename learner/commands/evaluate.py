"""``dcmotor evaluate``: a saved policy run greedily from the 100 fixed starts, on the simulator it was
trained on (recorded in the policy file) unless told otherwise; one JSON line of figures."""

from __future__ import annotations

import argparse
import json

from protocol.commandline import InputError, Parser, fail
from protocol.policy_file import PolicyError, read_policy
from simulator.choice import add_simulator_options, build_simulator, choose_simulator
from simulator.evaluation import evaluate


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor evaluate", description="greedy run of a saved policy from the 100 fixed starts, on the "
                                                         "simulator it was trained on unless told otherwise")
    parser.add_argument("policy", help="policy.json written by 'dcmotor train'")
    add_simulator_options(parser, recorded=True)
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        saved = read_policy(args.policy)
        if saved.simulator is None and args.sim is None and not args.data and not args.params:
            print(f"{args.policy} does not record its simulator (written before policies kept it); using --sim auto")
        choice = choose_simulator(args, saved.simulator, args.policy)
        dynamics, description = build_simulator(choice)
    except (PolicyError, InputError) as error:
        fail(parser.prog, error)
    result = evaluate([saved.weights], dynamics, scales=[saved.input_scale], features=saved.features)[0]
    print(f"simulator: {description}")
    print(json.dumps(result.as_dict()))
    return 0
