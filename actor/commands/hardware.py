"""``dcmotor actor``: the hardware actor, driving the cart over its serial port at the Arduino's 50 Hz.

Two processes: the control loop (this one: real-time priority where permitted, the serial port,
the policy in numpy, no torch) and its courier (``python -m actor.courier``: Zenoh, the journal,
Rerun), joined by a shared block in /dev/shm, so that no Python work of the network side ever
competes with the loop for the GIL. It meets the learner only on the wire.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from actor.commands.running import check_common, common_options, log_off_the_loop, run_actor
from actor.loop import LoopSettings
from actor.partition import Partition, check_request
from actor.realtime import DEFAULT_PRIORITY
from protocol import transport
from protocol.commandline import Parser, fail, whole
from protocol.keys import check_actor
from protocol.task import TaskSettings

PROG = "dcmotor actor"


def build_parser() -> Parser:
    parser = Parser(prog=PROG, description="the hardware actor: drive the cart over its serial port at the Arduino's "
                                           "50 Hz and send every transition to the learner")
    parser.add_argument("--port", required=True, help="serial device speaking the firmware's protocol (an Arduino, or "
                                                      "the path 'dcmotor virtual-cart' prints)")
    parser.add_argument("--id", default="cart-0", help="actor id, cart-... (default cart-0)")
    parser.add_argument("--priority", type=whole(), default=DEFAULT_PRIORITY,
                        help=f"SCHED_FIFO priority of the loop (0: none; default {DEFAULT_PRIORITY})")
    parser.add_argument("--partition", default="auto", metavar="auto|off|CPUS",
                        help="the control loop on a core of its own, its courier on the others, and (as root) the "
                             "threads of the kernel's unbound workqueue, which deliver the serial bytes, above normal "
                             "work; all put back at exit (default auto: the highest-numbered CPU; off: none; or a CPU "
                             "list)")
    common_options(parser)
    return parser


def check(args: argparse.Namespace) -> None:
    """Everything the flags name, before the device is touched; one line and exit 2 otherwise."""
    try:
        check_actor(args.id)
        if not args.id.startswith("cart-"):
            raise ValueError(f"--id {args.id!r}: a hardware actor's id starts with 'cart-'")
        check_common(args)
        check_request(args.partition)
    except (ValueError, transport.TransportError) as error:
        fail(PROG, error)
    path = args.port[len("unix://"):] if args.port.startswith("unix://") else args.port
    if "://" not in path and not Path(path).exists():
        fail(PROG, f"--port {args.port}: no such serial device")


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    log_off_the_loop(args.log_level, "%(asctime)s actor %(levelname)s %(message)s")
    check(args)
    from actor.driver import SerialCart
    from actor.environments import CartEnvironment

    env = CartEnvironment(SerialCart(args.port), TaskSettings())
    try:
        with Partition(args.partition, who=PROG, port=args.port) as partition:
            return run_actor(args, args.id, "cart", env, LoopSettings(pace="free", block_when_full=False), args.seed,
                             courier_in_thread=False, priority=args.priority, partition=partition)
    finally:
        env.stop()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
