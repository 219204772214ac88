"""Opening a Zenoh session for one role of the system, from a config file or the defaults.

The defaults are the one-machine set-up: peer mode over TCP on loopback, multicast scouting
off (it does not work on loopback here), the learner listening on ``DEFAULT_ENDPOINT`` and
every other role connecting to it. ``--zenoh-config FILE`` (JSON5, Zenoh's own format; see
``deploy/zenoh/``) replaces the defaults; ``--connect`` and ``--listen`` override its endpoints.

``NetworkOptions`` is those four options as one typed value: what a command's parsed arguments
give (``NetworkOptions.from_args``) and what a process started by another carries across (the
hardware actor's courier: ``actor.courier.launch``). ``config_from_options`` takes either.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

import msgspec
import zenoh

from protocol.keys import check_run

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
DEFAULT_RUN = "default"


class TransportError(RuntimeError):
    """A Zenoh configuration that cannot be read or a session that cannot be opened."""


class NetworkOptions(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Where a role's session goes: the run's key space, a Zenoh configuration file, endpoints."""

    run: str = DEFAULT_RUN
    zenoh_config: str | None = None
    """A Zenoh JSON5 configuration file (None: the one-machine defaults)."""
    connect: tuple[str, ...] | None = None
    """Endpoints to connect to, replacing the configuration's (None: keep them)."""
    listen: tuple[str, ...] | None = None
    """Endpoints to listen on, replacing the configuration's (None: keep them)."""

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "NetworkOptions":
        """The options ``add_options`` added, as parsed."""
        return cls(args.run, args.zenoh_config, None if args.connect is None else tuple(args.connect),
                   None if args.listen is None else tuple(args.listen))


def add_options(parser: argparse.ArgumentParser, listens_by_default: bool = False) -> None:
    """--run, --zenoh-config, --connect, --listen (every role takes them)."""
    group = parser.add_argument_group("network (Zenoh)")
    group.add_argument("--run", default=DEFAULT_RUN, help=f"run name: the key space all roles of one run share "
                                                           f"(default '{DEFAULT_RUN}')")
    group.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 configuration (see deploy/zenoh/); "
                                                              "default: peer mode on loopback")
    where = "listens on" if listens_by_default else "connects to"
    group.add_argument("--connect", nargs="+", metavar="ENDPOINT", default=None,
                       help=f"endpoints to connect to (default: {DEFAULT_ENDPOINT} unless a config file says otherwise)"
                       if not listens_by_default else "endpoints to connect to (default: none)")
    group.add_argument("--listen", nargs="+", metavar="ENDPOINT", default=None,
                       help=f"endpoints to listen on (default: {DEFAULT_ENDPOINT if listens_by_default else 'tcp/127.0.0.1:0'})"
                       f"; this role {where} {DEFAULT_ENDPOINT} by default")


def config_from_options(args: argparse.Namespace | NetworkOptions, listens_by_default: bool = False,
                        mode: str | None = None) -> zenoh.Config:
    """The session config the options ask for (parsed arguments or ``NetworkOptions``); errors name
    the file or the option."""
    options = args if isinstance(args, NetworkOptions) else NetworkOptions.from_args(args)
    check_run(options.run)
    if options.zenoh_config:
        path = Path(options.zenoh_config)
        if not path.is_file():
            raise TransportError(f"--zenoh-config {path}: no such file")
        try:
            config = zenoh.Config.from_file(os.fspath(path))
        except (zenoh.ZError, ValueError) as error:
            raise TransportError(f"--zenoh-config {path}: not a valid Zenoh configuration: {error}") from None
        defaults = False
    else:
        config = zenoh.Config()
        defaults = True
    try:
        if defaults:
            config.insert_json5("mode", json.dumps(mode or "peer"))
            config.insert_json5("scouting/multicast/enabled", "false")
            listen = [DEFAULT_ENDPOINT] if listens_by_default else ["tcp/127.0.0.1:0"]
            connect = [] if listens_by_default else [DEFAULT_ENDPOINT]
            config.insert_json5("listen/endpoints", json.dumps(listen))
            config.insert_json5("connect/endpoints", json.dumps(connect))
        elif mode is not None:
            config.insert_json5("mode", json.dumps(mode))
        if options.connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
        if options.listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    except (zenoh.ZError, ValueError) as error:
        raise TransportError(f"--connect/--listen: {error}") from None
    return config


def open_session(config: zenoh.Config, what: str = "session") -> zenoh.Session:
    """``zenoh.open`` with a message that says what could not be opened."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as error:
        endpoints = {k: config.get_json(f"{k}/endpoints") for k in ("listen", "connect")}
        raise TransportError(f"cannot open the Zenoh {what} (endpoints {endpoints}): {error}") from None
