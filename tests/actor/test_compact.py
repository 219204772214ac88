"""The snapshot's compact form between courier and loop: the loop acts exactly as the snapshot says,
and refuses by name what is not whole or not newer, keeping the policy it has."""

from __future__ import annotations

import struct
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from actor import compact
from actor.environments import SimEnvironment
from actor.loop import ActorLoop, LoopSettings
from actor.ring import IN_USE, REFUSED, SWITCH_LATENCY_US, SWITCHES, PolicySlot, SharedBlock
from protocol import wire
from protocol.task import TaskSettings
from tests.protocol.test_wire import snapshot

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("features", [("pos", "vel", "voltage"), ("vel", "pos", "pending", "voltage")])
def test_the_compact_form_acts_exactly_as_the_snapshot(features):
    snap = replace(snapshot(version=77, sizes=(len(features) + 1, 6, 3, 1), features=features),
                   input_scale=tuple(np.linspace(0.5, 3.0, len(features))),
                   directions=wire.Directions(0.25, "gaussian", 0.4), t_wall=1.7e9)
    checked = wire.decode(wire.encode(snap), expect="snapshot")      # what the courier packs
    taken = compact.unpack(compact.pack(checked), newer_than=76)
    assert (taken.version, taken.directions, taken.t_wall) == (77, checked.directions, 1.7e9)
    expected = checked.policy()
    assert taken.policy.features == expected.features
    states = np.random.default_rng(3).uniform(-0.6, 0.6, (1, 200, 4))
    np.testing.assert_array_equal(taken.policy.q_values(states[:, :, taken.policy.columns]),
                                  expected.q_values(states[:, :, expected.columns]))


def test_what_is_not_whole_or_not_newer_is_refused_by_name():
    good = compact.pack(snapshot(version=5))
    header = struct.calcsize("<4sqdddBBBB")
    broken = {
        "not newer than 5": (good, 5),
        "magic": (b"XXXX" + good[4:], 0),
        "shorter than": (good[:10], 0),
        "end before the arrays": (good[:-5], 0),
        "expected from its header": (good + b"\0\0\0\0", 0),
        "do not chain": (good[:header + 24] + struct.pack("<I", 9) + good[header + 28:], 0),
        "feature index": (good[:header] + struct.pack("<I", 7) + good[header + 4:], 0),
    }
    for words, (payload, version) in broken.items():
        with pytest.raises(compact.CompactFormError, match=words):
            compact.unpack(payload, newer_than=version)


def test_the_loop_takes_a_newer_snapshot_from_its_slot_and_refuses_the_rest():
    from simulator.plant import PlantDynamics, load_params

    block = SharedBlock(64)
    loop = ActorLoop(SimEnvironment(PlantDynamics(load_params()), 2, TaskSettings(), "physics", seed=0), block,
                     settings=LoopSettings(pace="free"), seed=0)
    courier_side = PolicySlot(block)
    courier_side.publish(compact.pack(replace(snapshot(version=8), t_wall=time.time() - 0.05)))
    assert loop.poll_snapshot() and loop.version == 8 and block.header[IN_USE] == 8
    assert block.header[SWITCHES] == 1 and 50_000 <= block.header[SWITCH_LATENCY_US] < 5_000_000
    assert loop.poll_snapshot() is False                      # nothing new
    for payload in (compact.pack(snapshot(version=8)), b"\x00garbage"):
        courier_side.publish(payload)
        assert loop.poll_snapshot() is False
    assert loop.refused == 2 and block.header[REFUSED] == 2 and loop.version == 8
    actions = loop.act(np.zeros((2, 4)))
    assert actions.shape == (2,)


def test_the_loop_reads_its_slot_without_msgpack():
    code = ("import sys; import actor.loop, actor.compact; print(any(m.startswith(('msgpack', 'actor.courier', 'zenoh')) "
            "for m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.stdout.strip() == "False", result.stderr
