"""Opening a Zenoh session for one role of the system, from a config file or the defaults.

The defaults are the one-machine set-up: peer mode over TCP on loopback, multicast scouting
off (it does not work on loopback here), Zenoh's shared-memory transport off (every payload is
a few kB of msgpack bytes, and a process killed with a segment open leaves it in /dev/shm), the
learner listening on ``DEFAULT_ENDPOINT`` and every other role connecting to it (``local_config``). ``--zenoh-config FILE`` (JSON5, Zenoh's own format; see
``deploy/zenoh/``) replaces the defaults; ``--connect`` and ``--listen`` override its endpoints.

``NetworkOptions`` is those four options as one typed value: what a command's parsed arguments
give (``NetworkOptions.from_args``) and what a process started by another carries across (the
hardware actor's courier: ``actor.courier.launch``). ``config_from_options`` takes either.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import time
from pathlib import Path
from typing import Callable

import msgspec
import zenoh

from protocol.keys import check_run

log = logging.getLogger("dcmotor.transport")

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


def local_config(listen: list[str], connect: list[str], mode: str = "peer") -> zenoh.Config:
    """The one-machine defaults with these endpoints: multicast scouting and shared memory off."""
    config = zenoh.Config()
    for key, value in (("mode", mode), ("scouting/multicast/enabled", False),
                       ("transport/shared_memory/enabled", False),
                       ("listen/endpoints", list(listen)), ("connect/endpoints", list(connect))):
        config.insert_json5(key, json.dumps(value))
    return config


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
            if mode is not None:
                config.insert_json5("mode", json.dumps(mode))
        except (zenoh.ZError, ValueError) as error:
            raise TransportError(f"--zenoh-config {path}: not a valid Zenoh configuration: {error}") from None
    else:
        listen = [DEFAULT_ENDPOINT] if listens_by_default else ["tcp/127.0.0.1:0"]
        config = local_config(listen, [] if listens_by_default else [DEFAULT_ENDPOINT], mode or "peer")
    try:
        if options.connect is not None:
            config.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
        if options.listen is not None:
            config.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    except (zenoh.ZError, ValueError) as error:
        raise TransportError(f"--connect/--listen: {error}") from None
    return config


RETRY_FIRST_S, RETRY_MAX_S = 0.5, 8.0
"""A session that cannot reach its endpoints is tried again after 0.5 s, then twice as long each
time, never more than 8 s apart."""


def open_session(config: zenoh.Config, what: str = "session", should_stop: Callable[[], bool] | None = None,
                 patience_s: float | None = None) -> zenoh.Session:
    """``zenoh.open``, tried again while its endpoints cannot be reached, with a log line saying why.

    A Zenoh client makes one attempt (``connect/timeout_ms`` is 0 for clients, and the attempt is
    bounded by ``transport/unicast/open_timeout``): a router or learner not up yet, or a TLS and
    authentication handshake that does not finish in time on a busy machine, failed the role at
    once. So this tries again, after ``RETRY_FIRST_S`` doubling up to ``RETRY_MAX_S``, until the
    session opens, ``should_stop()`` (a stop signal) or ``patience_s`` (None: no limit) passes;
    then TransportError says what could not be opened."""
    began, attempt = time.monotonic(), 0
    wait = RETRY_FIRST_S
    while True:
        attempt += 1
        try:
            return zenoh.open(config)
        except zenoh.ZError as error:
            endpoints = {k: config.get_json(f"{k}/endpoints") for k in ("listen", "connect")}
            connect = _endpoint_list(endpoints["connect"])
            reason = str(error).split(" at /", 1)[0].strip()
            elapsed = time.monotonic() - began
            unreachable = "Unable to connect" in reason
            if not unreachable or (patience_s is not None and elapsed + wait > patience_s) or \
                    (should_stop is not None and should_stop()):
                raise TransportError(f"cannot open the Zenoh {what} (endpoints {endpoints}): {reason}"
                                     + (f" (after {attempt} attempts in {elapsed:.0f} s)" if attempt > 1 else "")) from None
            log.warning("%s: cannot reach %s yet (attempt %d, %.0f s so far): %s; trying again in %.1f s", what,
                        connect, attempt, elapsed, reason, wait)
        deadline = time.monotonic() + wait
        while time.monotonic() < deadline:
            if should_stop is not None and should_stop():
                raise TransportError(f"cannot open the Zenoh {what}: stopped while waiting to reach {connect}")
            time.sleep(min(0.1, max(deadline - time.monotonic(), 0.0)))
        wait = min(wait * 2, RETRY_MAX_S)


def _endpoint_list(endpoints_json: str) -> str:
    """The connect endpoints of a config (JSON, a list or one per mode) as one line."""
    try:
        endpoints = json.loads(endpoints_json)
    except ValueError:
        return endpoints_json
    if isinstance(endpoints, dict):
        endpoints = sorted({e for values in endpoints.values() for e in values})
    return ", ".join(endpoints) if endpoints else "no endpoint"
