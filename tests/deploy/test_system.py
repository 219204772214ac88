"""The actor-learner system as real processes over Zenoh on TCP loopback (explicit endpoints).

Each test starts its own learner and actors (``tests.system.Processes``) in temporary state
folders and stops all of them at the end; a ``Watcher`` session reads their heartbeats.
"""

from __future__ import annotations

import time

import msgpack
import numpy as np
import pytest

from protocol import wire
from tests.protocol.test_wire import pack_snapshot, raw, snapshot
from tests.system import Processes, Watcher, free_endpoint, journalled_rows, stored_sequences

pytestmark = pytest.mark.slow
SIM = ("--sim", "physics", "--wheels", "2")


@pytest.fixture
def system(tmp_path):
    processes = Processes(tmp_path / "logs")
    endpoint = free_endpoint()
    run = f"t{time.time_ns() % 10**9}"
    watcher = Watcher(run, endpoint)
    yield processes, watcher, run, endpoint, tmp_path
    watcher.close()
    processes.stop_all()


def learner(processes, run, endpoint, state, *extra):
    return processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(state), *extra)


def sim_actor(processes, name, run, endpoint, state, *extra):
    return processes.start(name, "sim-actor", "--run", run, "--connect", endpoint, "--id", name, *SIM,
                           "--state-dir", str(state), *extra)


def everything_stored(watcher: Watcher, actors: list[str]) -> bool:
    return all(watcher.get(a, "next_seq") > 0 and watcher.get("learner", f"upto/{a}") == watcher.get(a, "next_seq")
               for a in actors)


def test_sim_actors_feed_a_learner_that_sends_snapshots_back(system):
    processes, watcher, run, endpoint, tmp = system
    learner(processes, run, endpoint, tmp / "learner", "--rerun-save", str(tmp / "rerun" / "learner.rrd"))
    actors = ["sim-a-0", "sim-a-1"]
    for index, name in enumerate(actors):
        sim_actor(processes, name, run, endpoint, tmp / name, "--pace", "free", "--seed", str(index),
                  "--rerun-save", str(tmp / "rerun" / f"{name}.rrd"))
    watcher.wait(lambda w: all(w.get(a, "snapshots_taken") >= 3 and w.get(a, "episodes") > 3 for a in actors)
                 and w.get("learner", "iteration") >= 3, 150, "actors acting on learned snapshots (3 distinct each)")
    for name in actors:
        assert processes.stop(name) == 0
    watcher.wait(lambda w: everything_stored(w, actors), 30, "every transition acknowledged")
    sent = {a: int(watcher.get(a, "next_seq")) for a in actors}
    assert processes.stop("learner") == 0
    stored = stored_sequences(tmp / "learner" / "dataset.log")
    for actor in actors:   # every sequence number an actor sent is in the dataset, once
        np.testing.assert_array_equal(np.sort(stored[actor]), np.arange(sent[actor]))
    assert watcher.versions == sorted(watcher.versions) and len(set(watcher.versions)) == len(watcher.versions)
    for actor in actors:   # an actor's policy version never goes backwards
        assert watcher.in_use[actor] == sorted(watcher.in_use[actor])
    from rerun.chunk import RrdReader

    from protocol.telemetry import merge_recordings

    merged = merge_recordings(sorted((tmp / "rerun").glob("*.rrd")), tmp / "recording.rrd")
    entities = {str(chunk.entity_path) for chunk in RrdReader(merged).stream()}
    assert {"/learner/loss", "/learner/snapshot_version", "/actor/sim-a-0/success", "/actor/sim-a-1/episode_cost",
            "/learner/rows/sim-a-0"} <= entities, sorted(entities)


def test_a_learner_killed_and_restarted_loses_nothing(system):
    processes, watcher, run, endpoint, tmp = system
    learner(processes, run, endpoint, tmp / "learner")
    sim_actor(processes, "sim-k-0", run, endpoint, tmp / "sim", "--pace", "free")
    watcher.wait(lambda w: w.get("learner", "iteration") > 10 and w.get("sim-k-0", "snapshots_taken") >= 3, 120,
                 "learning under way")
    before = max(watcher.versions)
    processes.kill("learner")                                   # SIGKILL: no chance to tidy up
    seq_at_kill = watcher.get("sim-k-0", "next_seq")
    watcher.wait(lambda w: w.get("sim-k-0", "next_seq") > seq_at_kill + 2000, 30, "the actor acting on alone")
    learner(processes, run, endpoint, tmp / "learner")
    watcher.wait(lambda w: w.versions[-1] > before if w.versions else False, 60, "snapshots from the restarted learner")
    assert processes.stop("sim-k-0") == 0
    watcher.wait(lambda w: everything_stored(w, ["sim-k-0"]), 40, "the actor's backlog stored")
    sent = int(watcher.get("sim-k-0", "next_seq"))
    assert processes.stop("learner") == 0
    stored = stored_sequences(tmp / "learner" / "dataset.log")["sim-k-0"]
    np.testing.assert_array_equal(np.sort(stored), np.arange(sent))   # none lost, none twice
    after_restart = [v for v in watcher.versions if v > before]
    assert after_restart and min(after_restart) > before            # versions go on increasing
    assert watcher.in_use["sim-k-0"] == sorted(watcher.in_use["sim-k-0"])
    assert "resumed:" in processes.log("learner") and "stored transitions" in processes.log("learner")


def test_an_actor_acts_without_a_learner_and_catches_up(system):
    """Rows made while no learner exists are kept, and once one comes every row the actor ever
    made is in its dataset, once."""
    processes, watcher, run, endpoint, tmp = system
    sim_actor(processes, "sim-w-0", run, endpoint, tmp / "sim", "--pace", "free", "--seconds", "90")
    deadline = time.monotonic() + 60      # no learner, so no heartbeat reaches us: the journal on disk tells
    while journalled_rows(tmp / "sim" / "journal") < 2000 and time.monotonic() < deadline:
        time.sleep(0.5)
    made_alone = journalled_rows(tmp / "sim" / "journal")
    assert made_alone >= 2000, "rows made and kept with no learner anywhere"
    learner(processes, run, endpoint, tmp / "learner")
    watcher.wait(lambda w: w.get("learner", "iteration") > 0 and w.get("learner", "upto/sim-w-0") >= made_alone,
                 90, "the learner up, holding what was made before it came")
    assert processes.stop("sim-w-0") == 0
    watcher.wait(lambda w: everything_stored(w, ["sim-w-0"]), 40, "the backlog of the time without a learner")
    sent = int(watcher.get("sim-w-0", "next_seq"))
    assert processes.stop("learner") == 0
    stored = stored_sequences(tmp / "learner" / "dataset.log")["sim-w-0"]
    np.testing.assert_array_equal(np.sort(stored), np.arange(sent))   # the rows made alone among them, none twice
    assert sent > made_alone


def test_hostile_messages_are_refused_and_nothing_stops(system):
    processes, watcher, run, endpoint, tmp = system
    learner(processes, run, endpoint, tmp / "learner")
    sim_actor(processes, "sim-h-0", run, endpoint, tmp / "sim", "--pace", "free")
    watcher.wait(lambda w: w.get("sim-h-0", "snapshots_taken") >= 1, 60, "a policy in use")
    keys, session = watcher.keys, watcher.session
    good = wire.encode(snapshot(version=2**62))                  # valid, and far newer: accepted
    wide = raw(snapshot(version=2**62 + 1, sizes=(5, 6, 1), features=("pos", "vel", "voltage", "pending")))
    hostile = [b"\x00garbage", good[:-9], msgpack.packb(dict(msgpack.unpackb(good), schema=7)),
               pack_snapshot(dict(wide, features=["pos", "vel", "voltage"], input_scale=[1.0] * 3)),  # wrong shape
               pack_snapshot(dict(raw(snapshot(version=2**62)), version="new"))]
    for payload in hostile:  # spaced out: an actor takes snapshots latest-wins, so a burst would be one
        session.put(keys.snapshot, payload)
        session.put(keys.transitions("sim-h-0"), payload)           # and the learner gets them too
        time.sleep(0.3)
    session.put(keys.ack("sim-h-0"), b"\xc1")
    # the learner sees every one (a FIFO); an actor takes snapshots latest-wins, so a hostile one may
    # be overwritten by the learner's next before it is read: refused or never read, never used
    watcher.wait(lambda w: w.get("sim-h-0", "refused_messages") >= 3
                 and w.get("learner", "refused_messages") >= len(hostile), 30, "hostile messages refused")
    assert max(watcher.in_use["sim-h-0"]) < 2**62

    def good_taken(w) -> bool:  # latest-wins: the learner's next snapshot (13 a second) may replace it unread
        session.put(keys.snapshot, good)
        return w.get("sim-h-0", "snapshot_in_use") >= 2**62

    watcher.wait(good_taken, 30, "the valid newer snapshot taken")
    session.put(keys.snapshot, wire.encode(snapshot(version=5)))   # a replayed old one: ignored
    time.sleep(1.0)
    watcher.wait(lambda w: w.get("sim-h-0", "snapshot_in_use") >= 2**62, 5, "the newer policy kept")
    assert all(p.poll() is None for p in processes.running.values()), "a process died"


def test_the_learners_heartbeats_reach_every_receiver_whatever_the_number_of_actors_and_their_id_lengths(system):
    """66 actors with ids of 64 characters (the longest legal): the learner's status about each
    (learner/status/<id>) and its own heartbeat decode at every receiver; none is refused."""
    from tests.protocol.test_wire import transitions

    processes, watcher, run, endpoint, tmp = system
    learner(processes, run, endpoint, tmp / "learner")
    actors = [f"sim-{index:02d}-" + "x" * 57 for index in range(66)]
    assert {len(a) for a in actors} == {64}
    watcher.wait(lambda w: w.get("learner", "stored_rows", -1) == 0, 60, "the learner's first heartbeat")
    for actor in actors:
        watcher.session.put(watcher.keys.transitions(actor), wire.encode(transitions(n=5, actor=actor, first_seq=0)))
    watcher.wait(lambda w: all(w.get("learner", f"upto/{a}") == 5 for a in actors) and w.get("learner", "actors") == 66,
                 60, "the learner's status about every actor")
    assert watcher.refused == 0 and watcher.get("learner", "stored_rows") == 5 * 66
    assert processes.stop("learner") == 0


def start_virtual_cart(processes, tmp, *faults) -> str:
    processes.start("cart", "virtual-cart", "--seed", "2", "--realtime", "--record", str(tmp / "cart.jsonl"), *faults)
    return processes.port_of("cart")


def test_the_hardware_actor_drives_a_virtual_cart_and_leaves_the_motor_at_zero(system):
    from simulator.virtual_cart import read_records

    processes, watcher, run, endpoint, tmp = system
    port = start_virtual_cart(processes, tmp)
    learner(processes, run, endpoint, tmp / "learner")
    actor = processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint,
                            "--state-dir", str(tmp / "cart"), "--episodes", "3")
    assert actor.wait(120) == 0, processes.log("actor")[-3000:]
    watcher.wait(lambda w: everything_stored(w, ["cart-0"]), 30, "the cart's transitions stored")
    assert processes.stop("learner") == 0
    processes.stop("cart")
    records = read_records(tmp / "cart.jsonl")
    commands = [r for r in records if r["event"] == "command"]
    assert commands[-1]["byte"] in (0x00, 0x80), "the last command must stop the motor"
    statuses = [r for r in records if r["event"] == "status" and r["error"] is None]
    stored = stored_sequences(tmp / "learner" / "dataset.log")["cart-0"]
    np.testing.assert_array_equal(np.sort(stored), np.arange(int(watcher.get("cart-0", "next_seq"))))
    # the device answered every stored step and the moves between episodes (an episode that enters
    # the forbidden set ends before its 250 steps, so the count of steps is not fixed)
    assert len(statuses) > len(stored) >= 3
    assert "SCHED_FIFO" in processes.log("actor") or "not permitted" in processes.log("actor")


def test_a_100_ms_device_stall_loses_the_device_commands_0_and_acting_resumes(system):
    """README: no status within 100 ms is a lost device: the episode is aborted, the motor
    commanded 0 (the device's own record: the first command it takes after the stall is 0) and
    the actor reconnects and acts again."""
    from simulator.virtual_cart import read_records

    processes, watcher, run, endpoint, tmp = system
    port = start_virtual_cart(processes, tmp, "--stall-at", "10", "--stall-ms", "100")
    learner(processes, run, endpoint, tmp / "learner")
    processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint, "--state-dir", str(tmp / "cart"))
    watcher.wait(lambda w: "device lost" in processes.log("actor") and w.get("cart-0", "rows") > 600, 90,
                 "the stall noticed and acting resumed")
    assert processes.running["actor"].poll() is None
    assert processes.stop("actor") == 0
    assert "recovering" in processes.log("actor")
    processes.stop("cart")
    records = read_records(tmp / "cart.jsonl")
    stall = next(r for r in records if r["event"] == "fault" and r.get("kind") == "stall")
    taken = [r for r in records if r["event"] == "command" and not r["discarded"] and r["t_ns"] > stall["t_ns"]]
    assert taken and taken[0]["byte"] in (0x00, 0x80), taken[:3]      # 0, or the acknowledgement (which is 0)
    assert any(r["byte"] not in (0x00, 0x80) for r in taken[1:]), "acting resumed after the stall"


def test_a_learner_starts_from_recorded_data_before_any_actor(system, data_dir):
    processes, watcher, run, endpoint, tmp = system
    learner(processes, run, endpoint, tmp / "learner", "--data", str(data_dir))
    watcher.wait(lambda w: w.get("learner", "iteration") >= 3 and w.versions, 120, "snapshots from recorded data alone")
    assert watcher.get("learner", "real_rows") > 80_000 and watcher.get("learner", "stored_rows") == 0
