"""``protocol.transport``: the session config from parsed options or from ``NetworkOptions``, the same either way."""

from __future__ import annotations

import argparse

import msgspec
import pytest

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
