"""``dcmotor virtual-cart``: serve the physics plant on a pseudo-terminal until told to stop."""

from __future__ import annotations

import sys

from protocol.commandline import Parser, number, stop_event, whole
from simulator.virtual_cart.faults import FaultPlan


def build_parser() -> Parser:
    parser = Parser(
        prog="dcmotor virtual-cart",
        description="A virtual Arduino on a pseudo-terminal: prints the port path (first line of stdout), then "
                    "sends a 4-byte status every 20 ms and answers the firmware's protocol, driving the physics plant.")
    parser.add_argument("--params", metavar="FILE", help="plant parameter file (default: the one identified from the golf-cart data)")
    parser.add_argument("--effects-off", metavar="NAME", nargs="+", default=[], help="plant effects to switch off")
    parser.add_argument("--seed", type=whole(0), default=0, help="seed of the encoder noise and the injected faults")
    parser.add_argument("--start-position", type=number(-10.0, 10.0), default=0.0, metavar="REV", help="wheel position at power-up, rev")
    parser.add_argument("--duration", type=number(0.0, above=True), metavar="S", help="stop after S seconds (default: run until interrupted)")
    parser.add_argument("--record", metavar="FILE", help="write what the device did as JSON lines")
    parser.add_argument("--realtime", type=whole(0, 99), nargs="?", const=60, default=0, metavar="PRIORITY",
                        help="run the device loop at SCHED_FIFO priority (default 60 when given): a microcontroller "
                             "is never descheduled, so the PC's load must not make the virtual one late")
    parser.add_argument("--socket", metavar="PATH",
                        help="serve on a UNIX socket at PATH instead of a pty (prints unix://PATH: the actor's --port); "
                             "no kernel worker between device and PC, as with a microcontroller's UART")
    faults = parser.add_argument_group("injected faults")
    faults.add_argument("--drop-rate", type=number(0.0, 1.0), default=0.0, help="probability that a status byte is not sent")
    faults.add_argument("--corrupt-rate", type=number(0.0, 1.0), default=0.0, help="probability that a status byte gets a bit flipped")
    faults.add_argument("--stall-ms", type=number(0.0), default=0.0, metavar="N", help="freeze the device N ms (with --stall-at)")
    faults.add_argument("--stall-at", type=number(0.0), metavar="S", help="when to freeze, seconds after start")
    faults.add_argument("--unplug-at", type=number(0.0), metavar="S", help="close the port S seconds after start")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from simulator.plant import EFFECTS, ParamsError, load_params
    from simulator.virtual_cart.device import VirtualCart

    unknown = [name for name in args.effects_off if name not in EFFECTS]
    if unknown:
        parser.error(f"--effects-off: unknown effect(s) {', '.join(unknown)}; known: {', '.join(EFFECTS)}")
    try:
        load_params(args.params)
    except ParamsError as error:
        parser.error(f"--params: {error}")
    try:
        plan = FaultPlan(drop_rate=args.drop_rate, corrupt_rate=args.corrupt_rate, stall_ms=args.stall_ms,
                         stall_at_s=args.stall_at, unplug_at_s=args.unplug_at)
        cart = VirtualCart(params_path=args.params, effects_off=args.effects_off, seed=args.seed,
                           start_position=args.start_position, faults=plan, record_path=args.record,
                           duration_s=args.duration, keep_records=False, realtime_priority=args.realtime,
                           socket_path=args.socket)
    except (ParamsError, ValueError) as error:
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 2
    try:
        port = cart.open()
    except ValueError as error:  # a --socket path that cannot be served
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 2
    print(port, flush=True)
    sys.setswitchinterval(0.0005)  # the device loop gets the GIL back within 0.5 ms of the recorder's writes

    stop = stop_event()
    cart.start()
    while not cart.wait(0.2) and not stop.is_set():
        pass
    cart.stop()
    if cart.failure is not None:
        print(f"dcmotor virtual-cart: the device loop failed: {cart.failure!r}", file=sys.stderr)
        return 1
    print(f"dcmotor virtual-cart: ended ({cart.end_reason})", file=sys.stderr)
    return 0
