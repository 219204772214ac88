"""``dcmotor sim-actor``: simulator actors, the same loop and courier on the 1-NN model or the plant.

One actor per process, its courier a thread of it, many wheels stepped together; ``--count N``
starts N such processes (ids ``<id>-0`` .. ``<id>-(N-1)``, seeds one apart) and stops them all on a
signal. The simulator is chosen and loaded as every command chooses it (``simulator.choice``),
before any process starts. Simulators run at niceness 3 by default,
their session's too (``protocol.commandline.lower_priority``): two of them get about as much CPU as
the learner and its fit, whose iterations would otherwise take all of it (at niceness 10, once
autogroups honoured it, a 3-minute ``dcmotor up`` ran 587 sim episodes and its greedy test fell
from 0.89-0.99 to 0.63), and the cart's actor, at real-time priority, is ahead of them all. More than two sims each take a
higher niceness (``sims_niceness``), so that together they weigh as two: eight at niceness 3 left the
fit about 6 % of its CPU (12 iterations in 90 s of ``tests/bench/transport.py``).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import socket
import subprocess
import sys
import time

from actor.commands.running import check_common, common_options, run_actor
from actor.loop import LoopSettings
from protocol import transport
from protocol.commandline import InputError, Parser, fail, lower_priority, settings_from, settings_options, stop_event, whole
from protocol.keys import check_actor
from protocol.task import TaskSettings
from simulator.choice import add_simulator_options, build_simulator, choose_simulator

PROG = "dcmotor sim-actor"
SIM_NICENESS = 3
NICENESS_WEIGHT_RATIO = 1.25
"""The kernel's CPU weight falls by this factor per niceness step (``sched_prio_to_weight``)."""

log = logging.getLogger("dcmotor.actor")


def build_parser() -> Parser:
    parser = Parser(prog=PROG, description="simulator actors: act in the 1-NN simulator or the physics plant and send "
                                           "every transition to the learner")
    parser.add_argument("--count", type=whole(1), default=1, help="actors to start, one process each (default 1)")
    add_simulator_options(parser, default="physics")
    parser.add_argument("--wheels", type=whole(1), default=1, help="wheels per actor, stepped together (default 1)")
    settings_options(parser, LoopSettings, ["pace", "episodes_per_snapshot"])
    parser.add_argument("--nice", type=whole(0, 19), default=None,
                        help=f"scheduling niceness (default {SIM_NICENESS}, with --count N above 2 higher: "
                             "sims_niceness): two sims take about as much CPU as the learner, the cart's actor comes first")
    parser.add_argument("--id", help="actor id (default sim-<host>-0); with --count N the ids are <id>-0 .. <id>-(N-1) "
                                     "(default prefix sim-<host>)")
    common_options(parser)
    return parser


def sims_niceness(count: int) -> int:
    """The niceness each of ``count`` sims runs at so that together they weigh on the CPU as two at
    ``SIM_NICENESS`` (about as much as the learner and its fit); never below ``SIM_NICENESS``."""
    if count < 1:
        raise ValueError(f"sims_niceness: {count} sims; at least 1")
    steps = math.log(max(count, 2) / 2) / math.log(NICENESS_WEIGHT_RATIO)
    return min(SIM_NICENESS + round(steps), 19)


def chosen_niceness(args: argparse.Namespace) -> int:
    """``--nice``, or for ``--count`` sims the niceness that many take (``sims_niceness``)."""
    return sims_niceness(args.count) if args.nice is None else args.nice


def actor_ids(args: argparse.Namespace) -> list[str]:
    if args.count > 1:
        prefix = args.id or f"sim-{_host()}"
        return [f"{prefix}-{index}" for index in range(args.count)]
    return [args.id or f"sim-{_host()}-0"]


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s sim-actor %(levelname)s %(message)s")
    ids = actor_ids(args)
    try:
        for actor in ids:
            check_actor(actor)
        check_common(args)
    except (ValueError, transport.TransportError) as error:
        fail(PROG, error)
    try:
        choice = choose_simulator(args)
        dynamics, description = build_simulator(choice, wheels=args.wheels, seed=args.seed)
    except InputError as error:
        fail(PROG, f"--sim {args.sim}: {error}")
    seed = args.seed if args.seed is not None else 0
    if args.count > 1:
        return supervise([*argv, "--nice", str(chosen_niceness(args))], ids, seed)
    from actor.environments import SimEnvironment

    nice = chosen_niceness(args)
    if nice:
        lower_priority(nice)
    sys.setswitchinterval(0.001)  # the courier thread gets its turn beside a busy loop
    actor = ids[0]
    env = SimEnvironment(dynamics, args.wheels, TaskSettings(), choice.kind, seed=seed)
    settings = settings_from(args, LoopSettings, LoopSettings(block_when_full=True))
    log.info("%s: %d wheel(s) in %s, pace %s", actor, args.wheels, description, settings.pace)
    return run_actor(args, actor, choice.kind, env, settings, seed, courier_in_thread=True)


def supervise(argv: list[str], ids: list[str], seed: int) -> int:
    """Start one single sim actor process per id; stop them all on a signal."""
    children = []
    for index, actor in enumerate(ids):  # later options win: each child gets its own id and seed
        command = [sys.executable, "-m", "actor.commands.sim", *argv, "--count", "1", "--id", actor,
                   "--seed", str(seed + index)]
        children.append(subprocess.Popen(command))
    stop = stop_event(None)
    while not stop.is_set() and any(child.poll() is None for child in children):
        time.sleep(0.2)
    for child in children:
        if child.poll() is None:
            child.send_signal(signal.SIGTERM)
    codes = [child.wait() for child in children]
    return max(codes) if any(codes) else 0


def _host() -> str:
    name = "".join(c if c.isalnum() or c in "_-" else "-" for c in socket.gethostname())[:32]
    return name or "host"


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
