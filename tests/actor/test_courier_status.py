"""The courier's heartbeat and telemetry alone: the values gathered from the parts and the ring's
header, published as a Status; the cart's signals and the episodes written into a Rerun recording."""

from __future__ import annotations

import numpy as np
import zenoh

from actor.courier.publisher import Publisher, PutFailures
from actor.courier.status import CART_SIGNALS, Heartbeat, TelemetryLog
from actor.ring import IN_USE, OVERRUNS, REFUSED, SWITCH_LATENCY_US, SWITCHES, SharedBlock
from protocol.keys import RunKeys
from protocol.telemetry import Telemetry
from tests.actor.courier_parts import RUN, decoded, ring_rows, settle
from tests.system import received

KEYS = RunKeys(RUN)


def test_the_heartbeat_gathers_the_parts_and_the_loop_s_figures(sessions):
    actor_session, learner = sessions
    subscriber = learner.declare_subscriber(KEYS.actor_status("cart-0"), zenoh.handlers.FifoChannel(8))
    block = SharedBlock(4)
    block.header[IN_USE], block.header[REFUSED], block.header[OVERRUNS] = 42, 1, 3
    heartbeat = Heartbeat("cart-0", "cart", block, Publisher(actor_session, KEYS.actor_status("cart-0"), "cart-0",
                                                             PutFailures()),
                          [lambda: {"rows": 10, "episodes": 2}, lambda: {"put_errors": 0}])
    settle()
    values = heartbeat.values()
    assert values == {"rows": 10, "episodes": 2, "put_errors": 0, "snapshot_in_use": 42, "snapshots_taken": 0,
                      "refused_by_loop": 1, "ring_overruns": 3}         # no replies, no switches yet
    heartbeat.note_replies(ring_rows(101))                              # 0.1 .. 1.0 ms
    for latency_us in (5_000, 15_000, 40_000):                          # three switches, each sampled once
        block.header[SWITCH_LATENCY_US] = latency_us
        block.header[SWITCHES] += 1
        heartbeat.note_switch()
        heartbeat.note_switch()
    values = heartbeat.values()
    assert values["snapshots_taken"] == 3 and values["snapshot_in_use"] == 42   # a count, and a version
    assert abs(values["reply_p99_ms"] - 0.991) < 1e-3 and abs(values["reply_max_ms"] - 1.0) < 1e-6
    assert (values["snapshot_latency_p50_ms"], values["snapshot_latency_max_ms"]) == (15.0, 40.0)
    assert 15.0 < values["snapshot_latency_p99_ms"] < 40.0
    heartbeat.publish()
    (status,) = decoded(received(subscriber, 1), "status")
    assert (status.role, status.id, status.text) == ("actor", "cart-0", "cart") and status.values["snapshot_in_use"] == 42


def test_telemetry_writes_the_cart_s_signals_and_the_episodes(tmp_path):
    from rerun.chunk import RrdReader

    recording = tmp_path / "cart-0.rrd"
    log = TelemetryLog("cart-0", Telemetry(RUN, str(recording)))
    rows = ring_rows(50)
    log.note_batch(rows, np.arange(100, 150))
    log.log([(3, 1.0, 0.5), (4, 0.0, 1.0)], late_steps=2, episode_count=2)
    log.close()
    entities = {str(chunk.entity_path) for chunk in RrdReader(recording).stream()}
    expected = {f"/actor/cart-0/{name}" for name in (*CART_SIGNALS, "late_steps", "success", "episode_cost", "episodes")}
    assert expected <= entities, sorted(entities)


def test_without_a_sink_telemetry_keeps_nothing():
    log = TelemetryLog("sim-p-0", Telemetry(RUN))
    log.note_batch(ring_rows(5), np.arange(5))
    log.log([(0, 1.0, 0.1)], late_steps=0, episode_count=1)
    assert log._rows == [] and not log.telemetry.enabled
    log.close()
