"""``protocol.transport``: the session config from parsed options or from ``NetworkOptions``, the same either way;
no session of ours makes a shared-memory segment that a killed process would leave in /dev/shm."""

from __future__ import annotations

import argparse
import signal
import subprocess
import sys
from pathlib import Path

import msgspec
import pytest
import zenoh

from protocol import transport


def parsed(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    transport.add_options(parser)
    return parser.parse_args(list(argv))


@pytest.mark.parametrize("argv", [(), ("--run", "r1", "--connect", "tcp/127.0.0.1:7000", "tcp/127.0.0.1:7001"),
                                  ("--listen", "tcp/127.0.0.1:0", "--zenoh-config", "deploy/zenoh/insecure/client.json5")])
def test_network_options_give_the_config_the_namespace_gives(argv):
    args = parsed(*argv)
    options = transport.NetworkOptions.from_args(args)
    assert options.run == args.run and options.zenoh_config == args.zenoh_config
    back = msgspec.json.decode(msgspec.json.encode(options), type=transport.NetworkOptions)  # across a process seam
    assert back == options
    for key in ("mode", "connect/endpoints", "listen/endpoints", "scouting/multicast/enabled"):
        assert transport.config_from_options(back).get_json(key) == transport.config_from_options(args).get_json(key)


def test_network_options_are_checked_like_the_flags():
    with pytest.raises(ValueError, match="run name 'a b'"):
        transport.config_from_options(transport.NetworkOptions(run="a b"))
    with pytest.raises(transport.TransportError, match="--zenoh-config /nonexistent.json5: no such file"):
        transport.config_from_options(transport.NetworkOptions(zenoh_config="/nonexistent.json5"))
    with pytest.raises(msgspec.ValidationError, match="connect"):
        msgspec.json.decode(b'{"connect": "tcp/127.0.0.1:1"}', type=transport.NetworkOptions)


ROOT = Path(__file__).resolve().parents[2]
SHM = Path("/dev/shm")
OPEN_AND_WAIT = """
import sys
from protocol import transport
import zenoh
session = zenoh.open(transport.config_from_options(transport.NetworkOptions(listen=("tcp/127.0.0.1:0",)), listens_by_default=True))
session.declare_publisher("dcmotor/test/shm").put(b"x")
print("open", flush=True)
sys.stdin.read()
"""


def zenoh_segments() -> set[str]:
    return {p.name for p in SHM.glob("*.zenoh")}


@pytest.mark.skipif(not SHM.is_dir(), reason="no /dev/shm on this machine")
def test_a_killed_session_of_the_defaults_leaves_no_segment_in_dev_shm():
    """Zenoh 1.x opens a shared-memory segment per session by default; SIGKILL leaves it behind
    (the chaos soak left one per learner kill)."""
    before = zenoh_segments()
    child = subprocess.Popen([sys.executable, "-c", OPEN_AND_WAIT], cwd=ROOT, stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "open"
        assert zenoh_segments() - before == set()
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait(timeout=10)
    assert zenoh_segments() - before == set()


@pytest.mark.parametrize("path", sorted((ROOT / "deploy" / "zenoh").rglob("*.json5")), ids=lambda p: p.name)
def test_every_shipped_zenoh_config_turns_shared_memory_off(path):
    assert zenoh.Config.from_file(str(path)).get_json("transport/shared_memory/enabled") == "false"
    assert transport.local_config([], []).get_json("transport/shared_memory/enabled") == "false"
