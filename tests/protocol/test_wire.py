"""The wire contract: every message round-trips, every bad one is refused with a named error."""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from protocol import wire
from protocol.keys import RunKeys, actor_source, check_actor, check_run
from protocol.policy import FEATURES


def transitions(n: int = 5, actor: str = "sim-a", first_seq: int = 10, **changes) -> wire.Transitions:
    rng = np.random.default_rng(0)
    arrays = {
        "episode": np.full(n, 3), "step": np.arange(n), "t_monotonic": np.linspace(1.0, 2.0, n),
        "t_wall": np.full(n, 1.7e9), "state": rng.uniform(-0.5, 0.5, (n, 4)), "action": np.arange(n) % 2,
        "command": np.full(n, 0.1), "cost": np.full(n, 0.001), "next_state": rng.uniform(-0.5, 0.5, (n, 4)),
        "end": np.zeros(n), "policy_version": np.full(n, 7), "period_ms": np.full(n, 20.0),
    }
    arrays.update(changes)
    return wire.Transitions(actor, actor_source(actor), "knn", first_seq, arrays)


def snapshot(version: int = 3, sizes=(4, 8, 5, 1), features=("pos", "vel", "voltage")) -> wire.Snapshot:
    rng = np.random.default_rng(version)
    layers = [(rng.uniform(-0.5, 0.5, (i, o)).astype(np.float32), rng.uniform(-0.5, 0.5, o).astype(np.float32))
              for i, o in zip(sizes[:-1], sizes[1:])]
    return wire.Snapshot("learner-x", version, 12, 3000, layers, tuple(features), (1.0,) * len(features), "log",
                         wire.Directions(0.1, "uniform", 0.5))


def raw(message: wire.Message) -> dict:
    """The msgpack map of a message (of a snapshot: its body's map, inside the envelope)."""
    content = msgpack.unpackb(wire.encode(message))
    return msgpack.unpackb(content["body"]) if content["kind"] == "snapshot" else content


def test_every_message_round_trips():
    batch = transitions()
    back = wire.decode(wire.encode(batch), expect="transitions")
    assert back.actor == "sim-a" and back.first_seq == 10 and back.count == 5
    np.testing.assert_array_equal(back.seqs, np.arange(10, 15))
    for name in wire.TRANSITION_ARRAYS:
        np.testing.assert_allclose(back[name], batch[name], rtol=1e-6)
    snap = snapshot()
    back = wire.decode(wire.encode(snap))
    assert (back.version, back.features, back.value_transform, back.directions) == (3, snap.features, "log", snap.directions)
    for (w, b), (w2, b2) in zip(snap.layers, back.layers):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    states = np.random.default_rng(1).uniform(-0.5, 0.5, (1, 20, 3))
    np.testing.assert_array_equal(back.policy()(states), snap.policy()(states))
    episode = wire.Episode("cart-1", 4, 250, 0.2, True, 0.3, 0.29, 0.1, 7, "time_limit", 1000, 1.7e9)
    assert wire.decode(wire.encode(episode)) == episode
    ack = wire.Ack("learner-x", "cart-1", 100, ((120, 130),), 1.7e9)
    assert wire.decode(wire.encode(ack)) == ack
    status = wire.Status("learner", "learner-x", {"iteration": 3.0, "loss": 0.01}, "fitting", 1.7e9)
    assert wire.decode(wire.encode(status)) == status


def test_the_payload_is_plain_msgpack_with_a_version():
    fields = raw(transitions(n=2))
    assert fields["schema"] == wire.SCHEMA and fields["kind"] == "transitions"
    assert np.frombuffer(fields["state"], "<f8").shape == (8,)  # 2 rows x (pos, vel, voltage, pending)
    assert len(FEATURES) == 4


def corrupt(message: wire.Message, **fields) -> bytes:
    """The message with ``fields`` changed (a snapshot's in its body, the envelope kept)."""
    content = msgpack.unpackb(wire.encode(message))
    if content["kind"] == "snapshot":
        return pack_snapshot(dict(msgpack.unpackb(content["body"]), **fields))
    content.update(fields)
    return msgpack.packb(content)


def pack_snapshot(body: dict, signature: bytes = b"", **envelope) -> bytes:
    """A snapshot envelope around ``body`` (a map), as any client would make it."""
    return msgpack.packb({"schema": wire.SCHEMA, "kind": "snapshot", "body": msgpack.packb(body), "signature": signature,
                          **envelope})


@pytest.mark.parametrize("data, error, words", [
    (b"\x00\x01\x02garbage", wire.MalformedMessageError, "not a msgpack map"),
    (wire.encode(transitions())[:-7], wire.MalformedMessageError, "not a msgpack map"),
    (msgpack.packb([1, 2, 3]), wire.MalformedMessageError, "not a msgpack map"),
    (corrupt(transitions(), schema=3), wire.UnknownSchemaError, "schema version 3 not understood"),
    (corrupt(transitions(), schema="2"), wire.UnknownSchemaError, "schema version '2'"),
    (corrupt(transitions(), kind="weights"), wire.UnknownKindError, "unknown message kind 'weights'"),
    (corrupt(transitions(), first_seq="ten"), wire.MalformedMessageError, "first_seq"),
    (corrupt(transitions(), first_seq=-1), wire.MalformedMessageError, "first_seq"),
    (corrupt(transitions(), extra=1), wire.MalformedMessageError, "unknown field `extra`"),
    (corrupt(transitions(n=5), count=6), wire.InvalidFieldError, "transitions.episode: 40 bytes, expected 48"),
    (wire.encode(transitions()).replace(b"sim-a", b"cart1"), wire.InvalidFieldError, "actor"),
    (corrupt(transitions(), source="real"), wire.InvalidFieldError, "does not match actor 'sim-a'"),
    (corrupt(snapshot(), version=0), wire.MalformedMessageError, "version"),
    (corrupt(snapshot(), features=["pos", "speed", "voltage"]), wire.InvalidFieldError, "snapshot.features"),
    (corrupt(snapshot(), value_transform="cube"), wire.InvalidFieldError, "value_transform"),
    (b"\x81" + b"\x00" * (wire.MAX_MESSAGE_BYTES + 1), wire.MessageTooLargeError, "not parsed"),
])
def test_bad_messages_are_refused_by_name(data, error, words):
    with pytest.raises(error, match=words):
        wire.decode(data)


@pytest.mark.parametrize("name, value, words", [
    ("state", np.array([[math.nan, 0, 0, 0]] * 5), "holds NaN"),
    ("cost", np.array([math.inf] * 5), "holds NaN or infinite"),
    ("action", np.array([0, 1, 2, 0, 1]), "transitions.action: values 0..2 outside"),
    ("end", np.array([0, 0, 0, 0, 9]), "transitions.end"),
    ("end", np.array([0, 0, 0, 0, 3]), "transitions.end: values 0..3 outside \\[0, 2\\]"),   # WIRE.md: 0..2
    ("command", np.full(5, 1.5), "transitions.command"),
    ("state", np.array([[0.1, 0.0, 2.0, 0.0]] * 5), "commands"),
    ("step", np.array([0, 1, -2, 3, 4]), "transitions.step"),
])
def test_bad_transition_values_are_named(name, value, words):
    with pytest.raises(wire.InvalidFieldError, match=words):
        wire.decode(wire.ENCODER.encode(wire._to_wire(transitions(**{name: value}))))
    with pytest.raises(wire.InvalidFieldError, match=words):
        wire.encode(transitions(**{name: value}))  # nothing bad ever leaves either


def test_snapshot_weights_and_shapes_are_checked():
    snap = raw(snapshot())
    nan_layer = dict(snap["layers"][0], weight=np.full(32, np.nan, "<f4").tobytes())
    with pytest.raises(wire.InvalidFieldError, match=r"layers\[0\].weight: holds NaN"):
        wire.decode(pack_snapshot(dict(snap, layers=[nan_layer] + snap["layers"][1:])))
    with pytest.raises(wire.InvalidFieldError, match=r"layers\[1\].weight: 160 bytes, expected 96 \(float32 x \(8, 3\)\)"):
        wire.decode(pack_snapshot(dict(snap, layers=[snap["layers"][0], dict(snap["layers"][1], fan_out=3)] + snap["layers"][2:])))
    wide = snapshot(sizes=(5, 6, 1))  # a network over four features offered as a three-feature one
    with pytest.raises(wire.InvalidFieldError, match="layer 0 has weight .*features: pos, vel, voltage"):
        wire.decode(corrupt(wide, features=["pos", "vel", "voltage"], input_scale=[1.0] * 3))
    assert wire.decode(wire.encode(snapshot(sizes=(5, 6, 1), features=FEATURES))).features == FEATURES
    with pytest.raises(wire.InvalidFieldError, match="directions"):
        wire.decode(corrupt(snapshot(), directions={"epsilon": 1.5, "start_rule": "uniform", "start_width": 0.5}))


def test_a_message_on_the_wrong_key_is_refused():
    with pytest.raises(wire.UnknownKindError, match="a 'snapshot' message on a key that carries 'transitions'"):
        wire.decode(wire.encode(snapshot()), expect="transitions")


def test_a_receiver_counts_refusals_and_keeps_going(caplog):
    rejections = wire.Rejections("test")
    assert rejections.decode(b"junk", "dcmotor/r/learner/snapshot") is None
    assert rejections.decode(corrupt(transitions(), schema=9), "k") is None
    assert rejections.decode(wire.encode(snapshot()), "k").version == 3
    assert rejections.total == 2
    assert rejections.by_kind == {"MalformedMessageError": 1, "UnknownSchemaError": 1}
    assert "refused a message on dcmotor/r/learner/snapshot" in caplog.text


@pytest.mark.parametrize("run", ["", "a/b", "x*", "has space", "a" * 65, "$x", ".."])
def test_run_names_zenoh_cannot_hold_are_refused(run):
    with pytest.raises(ValueError, match="run name"):
        RunKeys(run)


def test_keys_and_actor_ids():
    keys = RunKeys(check_run("exp-1"))
    assert keys.transitions("cart-0") == "dcmotor/exp-1/actor/cart-0/transitions"
    assert keys.ack("sim-h-3") == "dcmotor/exp-1/learner/ack/sim-h-3"
    assert keys.transitions() == "dcmotor/exp-1/actor/*/transitions"
    assert keys.actor_of("dcmotor/exp-1/actor/sim-h-3/episodes") == "sim-h-3"
    assert keys.actor_of("dcmotor/other/actor/sim-h-3/episodes") is None
    assert actor_source("cart-left") == "real" and actor_source("sim-7") == "sim"
    for bad in ("robot-1", "cart-", "sim-a/b", "sim-*"):
        with pytest.raises(ValueError, match="actor id"):
            check_actor(bad)


def test_version_1_messages_are_refused_by_name_as_an_unknown_version():
    old_batch = msgpack.packb(dict(raw(transitions()), schema=1))
    old_snapshot = msgpack.packb(dict(raw(snapshot()), schema=1, kind="snapshot", signature=b""))  # schema 1's flat map
    for data, kind in ((old_batch, "transitions"), (old_snapshot, "snapshot")):
        with pytest.raises(wire.UnknownSchemaError, match="schema version 1 not understood \\(this build reads 2\\)"):
            wire.decode(data, expect=kind)


def test_a_snapshot_travels_as_its_body_bytes_and_a_signature():
    snap = snapshot()
    envelope = msgpack.unpackb(wire.encode(snap))
    assert set(envelope) == {"schema", "kind", "body", "signature"} and envelope["signature"] == b""
    assert raw(snap)["version"] == 3 and "signature" not in raw(snap)
    back = wire.decode(wire.encode(snap))
    assert back.body == envelope["body"]                       # the bytes as received, for a verifier
    with pytest.raises(wire.InvalidFieldError, match="snapshot.signature: 10 bytes, expected 0 \\(unsigned\\) or 64"):
        wire.decode(msgpack.packb(dict(envelope, signature=b"x" * 10)))
    with pytest.raises(wire.MalformedMessageError, match="snapshot.body: .*unknown field `extra`"):
        wire.decode(pack_snapshot(dict(raw(snap), extra=1)))


@pytest.mark.parametrize("values, words", [
    ({f"v{i}": 1.0 for i in range(257)}, "length <= 256"),
    ({"transition_latency_p99_ms/" + "sim-" + "a" * 35: 1.0}, "length <= 64"),   # 65 characters
])
def test_a_status_beyond_the_limits_never_leaves(values, words):
    with pytest.raises(wire.MalformedMessageError, match=words):
        wire.encode(wire.Status("learner", "learner-x", values))
    legal = {name[:64]: value for name, value in list(values.items())[:256]}
    assert wire.decode(wire.encode(wire.Status("learner", "learner-x", legal))).values == legal


def model_message(version: int = 2, **motor) -> wire.Model:
    from simulator.plant import load_params

    document = load_params().to_dict()
    document["motor"].update(motor)
    return wire.Model("learner-t", version, {k: document[k] for k in ("format", "motor", "effects")},
                      {"rollout_10": 0.01}, 1234)


def test_a_model_of_the_cart_round_trips_with_its_plant_document():
    model = model_message(speed_per_volt=3.5)
    back = wire.decode(wire.encode(model), expect="model")
    assert back.version == 2 and back.rows == 1234 and back.figures == {"rollout_10": 0.01}
    assert back.params["motor"]["speed_per_volt"] == 3.5
    assert back.params["effects"]["coulomb_friction"]["enabled"] is True
    assert RunKeys("r").model == "dcmotor/r/learner/model"


def test_a_model_with_a_non_finite_value_never_leaves():
    with pytest.raises(wire.InvalidFieldError, match="model: not a finite number"):
        wire.encode(model_message(speed_per_volt=math.inf))


def test_sim_actors_follow_their_own_directions_and_the_cart_its_own():
    base = snapshot()
    both = wire.Snapshot(base.learner, base.version, base.iteration, base.dataset_rows, base.layers, base.features,
                         base.input_scale, base.value_transform, wire.Directions(0.05), sim_directions=wire.Directions(0.4))
    back = wire.decode(wire.encode(both), expect="snapshot")
    assert back.directions_for("real").epsilon == 0.05 and back.directions_for("sim").epsilon == 0.4
    assert wire.decode(wire.encode(base)).directions_for("sim") == base.directions  # none given: the same


def test_a_stored_batchs_header_is_read_without_its_arrays_and_says_what_decode_says():
    ends = np.array([0, 2, 0, 1, 0])  # a time limit and a forbidden state: two episodes ended
    batch = transitions(n=5, actor="cart-0", first_seq=40, end=ends)
    header = wire.peek_transitions(wire.encode(batch))
    decoded = wire.decode(wire.encode(batch))
    assert (header.actor, header.source, header.first_seq, header.count) == (
        decoded.actor, decoded.source, decoded.first_seq, decoded.count) == ("cart-0", "real", 40, 5)
    assert header.episodes_ended == 2
    with pytest.raises(wire.UnknownSchemaError, match="schema version 3 not understood"):
        wire.peek_transitions(corrupt(transitions(), schema=3))
    with pytest.raises(wire.UnknownKindError, match="a 'ack' message where 'transitions' are stored"):
        wire.peek_transitions(wire.encode(wire.Ack("learner-x", "cart-0", 3, [], 1.7e9)))


def test_a_stored_record_skips_the_value_checks_but_not_the_shapes():
    far = corrupt(transitions(), cost=np.full(5, 5e3).tobytes())  # out of range: refused on arrival, not on replay
    with pytest.raises(wire.InvalidFieldError, match="transitions.cost"):
        wire.decode(far)
    assert wire.decode(far, stored=True).count == 5
    short = corrupt(transitions(), count=6)
    with pytest.raises(wire.InvalidFieldError, match="expected"):
        wire.decode(short, stored=True)
