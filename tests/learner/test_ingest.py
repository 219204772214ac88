"""The learner's intake (``learner.service.ingest``) on real Zenoh sessions and a real dataset:
the cart's batches go before a flood of simulators' already waiting, and the latency figures
cost no Python work per row."""

from __future__ import annotations

import time

import numpy as np
import zenoh

from learner.service.ingest import Ingest, Latencies
from learner.service.store import DatasetStore
from protocol import wire
from protocol.keys import RunKeys
from protocol.recordlog import RecordLog
from tests.protocol.test_wire import transitions

RUN = "intake"


def test_the_carts_batches_are_stored_before_a_flood_of_simulator_batches_already_waiting(sessions, tmp_path):
    actor_session, learner_session = sessions
    keys = RunKeys(RUN)
    store = DatasetStore(tmp_path)
    ingest = Ingest(learner_session, keys, store, "learner-test")
    flood, rows = 300, 1024
    bulk = actor_session.declare_publisher(keys.transitions("sim-flood-0"), priority=zenoh.Priority.DATA_LOW,
                                           congestion_control=zenoh.CongestionControl.BLOCK)
    cart = actor_session.declare_publisher(keys.transitions("cart-0"), priority=zenoh.Priority.INTERACTIVE_HIGH)
    time.sleep(0.5)  # the sessions see each other's subscriptions
    for index in range(flood):
        bulk.put(wire.encode(transitions(n=rows, actor="sim-flood-0", first_seq=index * rows)))
    cart.put(wire.encode(transitions(n=1, actor="cart-0", first_seq=0)))
    deadline = time.monotonic() + 30
    while len(ingest._urgent) + len(ingest._bulk) < flood + 1 and time.monotonic() < deadline:
        ingest._sort_arrivals()  # everything is waiting before the receiver starts
        time.sleep(0.01)
    assert len(ingest._urgent) == 1 and len(ingest._bulk) == flood
    ingest.start()
    deadline = time.monotonic() + 60
    while store.rows < flood * rows + 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    ingest.stop()
    store.close()
    with RecordLog(tmp_path / "dataset.log", read_only=True) as log:
        order = [wire.decode(payload).actor for payload in log.records()]
    assert order[0] == "cart-0" and order.count("sim-flood-0") == flood
    assert ingest.actor_figures()["cart-0"]["transition_latency_p99_ms"] >= 0


def test_a_receiver_waiting_with_nothing_to_do_stores_a_batch_as_it_comes_and_stops_at_once(sessions, tmp_path):
    actor_session, learner_session = sessions
    keys = RunKeys(RUN)
    store = DatasetStore(tmp_path)
    ingest = Ingest(learner_session, keys, store, "learner-test")
    cart = actor_session.declare_publisher(keys.transitions("cart-0"), priority=zenoh.Priority.INTERACTIVE_HIGH)
    ingest.start()
    time.sleep(0.5)  # the sessions see each other's subscriptions; the receiver waits in Zenoh's channel
    sent = time.monotonic()
    cart.put(wire.encode(transitions(n=1, actor="cart-0", first_seq=0)))
    while store.rows < 1 and time.monotonic() - sent < 5:
        time.sleep(0.001)
    stored_after = time.monotonic() - sent
    time.sleep(0.3)  # waiting again, nothing coming
    began = time.monotonic()
    ingest.stop()
    stopped_after = time.monotonic() - began
    store.close()
    assert store.rows == 1 and stored_after < 0.5
    assert not any(thread.is_alive() for thread in ingest._threads) and stopped_after < 2.0  # (a join waits 5 s)
    assert ingest.rejections.total == 0  # the stop's own wake-up is not taken for a batch


def test_latencies_keep_a_cart_batch_whole_and_sample_a_simulator_batch_with_its_extremes():
    latencies = Latencies(window_s=60, size=1000)
    for value in (1.0, 2.0, 3.0):
        latencies.extend("cart-0", [value])
    latencies.extend("sim-a-0", np.linspace(10.0, 500.0, 5000))  # one thousand-row batch: sampled
    figures = latencies.summary("x")
    assert figures["x_p99_ms/cart-0"] == np.percentile([1.0, 2.0, 3.0], 99)
    assert figures["x_max_ms"] == 500.0
    ring = latencies._rings["sim-a-0"]
    assert ring[3] == Latencies.PER_BATCH and ring[1][0] == 10.0
    for _ in range(40):  # a full ring wraps: the newest stay
        latencies.extend("cart-0", np.full(100, 7.0))
    assert latencies.summary("x")["x_p99_ms/cart-0"] == 7.0


def test_latencies_forget_what_is_older_than_their_window():
    latencies = Latencies(window_s=0.2)
    latencies.extend("cart-0", [100.0])
    time.sleep(0.3)
    latencies.extend("cart-0", [1.0])
    assert latencies.summary("x")["x_max_ms"] == 1.0
