"""What a courier is started with: one typed value, JSON across the process seam, checked as it is
decoded; and the courier process itself (``python -m actor.courier``) started on a shared ring."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import pytest
import zenoh

from actor.courier import CourierIdentity, CourierLaunch, LaunchError, preset
from actor.ring import LOOP_PID, STOPPED, RingWriter, SharedBlock
from protocol import transport
from protocol.keys import RunKeys
from tests.actor.courier_parts import RUN, decoded, ring_rows, settle
from tests.system import free_endpoint, loopback_session, received

ROOT = Path(__file__).resolve().parents[2]


def launch(state_dir: Path, actor: str = "cart-0", **changes) -> CourierLaunch:
    identity = CourierIdentity(RUN, actor, "cart", state_dir, None)
    return CourierLaunch(identity, dataclasses.replace(preset(actor, gathers=False), drain_seconds=0.5), **changes)


def test_a_launch_round_trips_and_gives_the_network_options(tmp_path):
    sent = launch(tmp_path, connect=("tcp/127.0.0.1:7000",), rerun_save=str(tmp_path / "x.rrd"))
    back = CourierLaunch.decode(sent.encode())
    assert back == sent and isinstance(back.identity.state_dir, Path)
    assert back.network == transport.NetworkOptions(RUN, None, ("tcp/127.0.0.1:7000",), None)
    assert back.settings.drain_seconds == 0.5 and back.settings.max_unacked_rows == 0    # the cart never waits


@pytest.mark.parametrize("change, words", [
    (lambda t: t.replace('"actor":"cart-0"', '"actor":"robot"'), "actor id 'robot'"),
    (lambda t: t.replace(f'"run":"{RUN}"', '"run":"a b"'), "run name 'a b'"),
    (lambda t: t.replace('"tick_s":0.01', '"tick_s":"fast"'), "Expected `float`, got `str` - at `$.settings.tick_s`"),
    (lambda t: t.replace('"rerun_connect":null', '"rerun_connect":null,"colour":1'), "unknown field `colour`"),
    (lambda t: t[:20], "truncated"),
    (lambda t: "{}", "missing required field `identity`"),
])
def test_bad_launch_settings_are_named(tmp_path, change, words):
    with pytest.raises(LaunchError, match="courier launch settings") as error:
        CourierLaunch.decode(change(launch(tmp_path).encode()))
    assert words in str(error.value)


def courier_process(*argv: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "actor.courier", *argv], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)


def test_the_courier_process_refuses_a_bad_launch_in_one_line(tmp_path):
    block = SharedBlock(8, tmp_path / "ring")
    for argv, words in (((str(block.path), "8", "{}"), "missing required field `identity`"),
                        ((str(block.path), "9", launch(tmp_path).encode()), "expected"),
                        (("only-one",), "expected RING CAPACITY LAUNCH")):
        process = courier_process(*argv)
        out, _ = process.communicate(timeout=60)
        assert process.returncode == 2 and words in out and "Traceback" not in out, out


def test_the_courier_process_sends_the_ring_s_rows_and_stops_after_its_loop(tmp_path):
    endpoint = free_endpoint()
    keys = RunKeys(RUN)
    with loopback_session(listen=[endpoint]) as learner:
        subscriber = learner.declare_subscriber(keys.transitions("cart-0"), zenoh.handlers.FifoChannel(64))
        block = SharedBlock(64, tmp_path / "ring")
        block.header[LOOP_PID] = os.getpid()
        RingWriter(block).write(ring_rows(20))
        process = courier_process(str(block.path), "64", launch(tmp_path / "cart", connect=(endpoint,)).encode())
        batches = decoded(received(subscriber, 1, timeout_s=30), "transitions")
        assert [(b.actor, b.first_seq, b.count) for b in batches] == [("cart-0", 0, 20)]
        process.send_signal(2)                                   # SIGINT is ignored: the loop stops it
        settle(0.5)
        assert process.poll() is None
        block.header[STOPPED] = 1
        out, _ = process.communicate(timeout=30)
        assert process.returncode == 0, out
    assert (tmp_path / "cart" / "journal").is_dir()
