"""``dcmotor router``: a Zenoh session in router mode, for set-ups where peers cannot reach each
other directly (actors and the learner on different networks, many sim actors on other
machines). No zenohd binary ships on PyPI or in Debian; where a user has zenohd, it does the
same job with the router config ``dcmotor keys`` writes (``deploy/zenoh/README.md``).
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from protocol import transport
from protocol.commandline import Parser, number, stop_event

log = logging.getLogger("dcmotor.router")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor router", description="a Zenoh router that actors and learners connect to (client or "
                                                       "peer mode)")
    parser.add_argument("--seconds", type=number(0, above=True), help="stop after this long (default: until interrupted)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser, listens_by_default=True)
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level, format="%(asctime)s router %(levelname)s %(message)s")
    try:
        config = transport.config_from_options(args, listens_by_default=True, mode="router")
    except transport.TransportError as error:
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 2
    stop = stop_event(args.seconds)
    try:
        with transport.open_session(config, "router") as session:
            endpoints = json.loads(config.get_json("listen/endpoints"))
            print(f"dcmotor router: listening on {', '.join(endpoints) if isinstance(endpoints, list) else endpoints}",
                  flush=True)
            stop.wait()
            log.info("router %s stopping", session.zid())
    except transport.TransportError as error:
        print(f"{parser.prog}: {error}", file=sys.stderr)
        return 2
    return 0
