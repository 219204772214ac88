"""The wire's conformance vectors (``protocol/conformance/``): one msgpack file per message kind and
per way to be wrong, with the verdict a decoder must reach in ``index.json``.

    python -m tests.protocol.conformance          # writes them again (tests check the files are these)

Everything here is deterministic: fixed arrays, fixed times, and an Ed25519 key derived from a fixed
seed (its public half is ``verify.pub``; it signs these vectors only, never a deployment's snapshots).
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np

from protocol import wire
from protocol.keys import RunKeys
from protocol.signing import signed_message
from tests.protocol.test_wire import pack_snapshot, raw, snapshot, transitions

FOLDER = Path(__file__).resolve().parents[2] / "protocol" / "conformance"
RUN = "conformance"
KEYS = RunKeys(RUN)
ACTOR = "sim-c-0"
T_WALL = 1.7e9
ACCEPT = "accept"


def signing_key():
    from cryptography.hazmat.primitives.asymmetric import ed25519

    return ed25519.Ed25519PrivateKey.from_private_bytes(hashlib.sha256(b"dcmotor-rl conformance vectors").digest())


def public_pem() -> bytes:
    from cryptography.hazmat.primitives import serialization

    return signing_key().public_key().public_bytes(serialization.Encoding.PEM,
                                                   serialization.PublicFormat.SubjectPublicKeyInfo)


def base_snapshot() -> wire.Snapshot:
    return replace(snapshot(version=7, sizes=(4, 6, 1)), input_scale=(2.0, 40.0, 1.0), t_wall=T_WALL)


def signed(body: bytes, run: str = RUN) -> bytes:
    return signing_key().sign(signed_message(body, run))


def greedy_check(snap: wire.Snapshot) -> dict:
    """States (unscaled, in the snapshot's feature order) and the greedy action of each, chosen
    where the two outputs differ by more than 1e-4, so that float32 rounding cannot flip them."""
    states = np.random.default_rng(3).uniform([-0.5, -0.03, -1.0], [0.5, 0.03, 1.0], (200, 3)).astype(np.float32)
    q = snap.policy().q_values(states[None])[0]
    clear = np.abs(q[:, 1] - q[:, 0]) > 1e-4
    states = states[clear][:12]
    return {"states": states.astype(float).tolist(), "actions": snap.policy()(states[None])[0].tolist()}


def vectors() -> list[tuple[str, bytes, dict]]:
    """(file name, bytes, index entry without the file name)."""
    batch = transitions(n=3, actor=ACTOR, first_seq=0, t_wall=np.full(3, T_WALL))
    snap = base_snapshot()
    body = wire.snapshot_body(snap)
    batch_map = raw(batch)
    snap_map = raw(snap)
    episode = wire.Episode(ACTOR, 4, 250, 0.2, True, 0.3, 0.29, 0.1, 7, "time_limit", 1000, T_WALL)
    ack = wire.Ack("learner-c", ACTOR, 100, ((120, 130),), T_WALL)
    status = wire.Status("actor", ACTOR, {"next_seq": 3.0, "snapshot_in_use": 7.0}, "physics", T_WALL)
    about = wire.Status("learner", "learner-c", {"upto": 3.0, "held": 3.0}, ACTOR, T_WALL)
    model = wire.Model("learner-c", 2, {"format": "dcmotor-plant/2", "motor": {"speed_per_volt": 4.5, "time_constant_s": 0.06},
                                        "effects": {"latency": {"enabled": True, "steps": 1.0, "fraction": 0.0}}},
                       {"rollout_10": 0.012, "prior_rollout_10": 0.02}, 2500, T_WALL)
    model_map = raw(model)
    T, S, E, A = KEYS.transitions(ACTOR), KEYS.snapshot, KEYS.episodes(ACTOR), KEYS.ack(ACTOR)

    def with_batch(**fields) -> bytes:
        return msgpack.packb(dict(batch_map, **fields))

    def bad_rows(name: str, value) -> bytes:
        return with_batch(**{name: np.ascontiguousarray(value, wire.TRANSITION_ARRAYS[name][0]).tobytes()})

    def envelope(body_bytes: bytes, signature: bytes) -> bytes:
        return msgpack.packb({"schema": wire.SCHEMA, "kind": "snapshot", "body": body_bytes, "signature": signature})

    layer0 = snap_map["layers"][0]
    items = [
        # what a decoder must accept, one per kind
        ("transitions.msgpack", wire.encode(batch), T, ACCEPT, "3 rows, first_seq 0", {"count": 3, "first_seq": 0}),
        ("episode.msgpack", wire.encode(episode), E, ACCEPT, "an episode that reached its step limit on target", {"steps": 250}),
        ("snapshot-unsigned.msgpack", wire.encode(snap), S, ACCEPT, "a valid snapshot, unsigned",
         {"version": 7, "signature": "unsigned", "greedy": greedy_check(snap)}),
        ("snapshot-signed.msgpack", envelope(body, signed(body)), S, ACCEPT, "the same, signed for run 'conformance'",
         {"version": 7, "signature": "valid"}),
        ("snapshot-signed-other-run.msgpack", envelope(body, signed(body, "other")), S, ACCEPT,
         "well formed, signed for another run: a verifier refuses it", {"version": 7, "signature": "invalid"}),
        ("snapshot-signed-tampered.msgpack",
         pack_snapshot(dict(snap_map, layers=[dict(layer0, bias=np.ones(6, "<f4").tobytes()), *snap_map["layers"][1:]]),
                       signed(body)), S, ACCEPT, "well formed, a bias changed after signing: a verifier refuses it",
         {"version": 7, "signature": "invalid"}),
        ("ack.msgpack", wire.encode(ack), A, ACCEPT, "rows below 100 and 120..129 stored", {"upto": 100}),
        ("status-actor.msgpack", wire.encode(status), KEYS.actor_status(ACTOR), ACCEPT, "an actor's heartbeat", {}),
        ("status-learner-about-actor.msgpack", wire.encode(about), KEYS.learner_status_of(ACTOR), ACCEPT,
         "the learner's heartbeat about one actor", {"upto": 3}),
        ("model.msgpack", wire.encode(model), KEYS.model, ACCEPT, "the learner's model of the cart, version 2",
         {"version": 2, "rows": 2500}),
        ("model-infinite.msgpack", msgpack.packb(dict(model_map, motor={"speed_per_volt": float("inf")})), KEYS.model,
         "InvalidFieldError", "a model with an infinite motor value", {}),
        ("model-effect-not-a-map.msgpack", msgpack.packb(dict(model_map, effects={"latency": 1.0})), KEYS.model,
         "MalformedMessageError", "an effect's values not a map", {}),
        # MessageTooLargeError
        ("too-large.msgpack", b"\x81" + b"\x00" * wire.MAX_MESSAGE_BYTES, T, "MessageTooLargeError",
         "8 MiB + 1 byte: refused before it is parsed", {}),
        # MalformedMessageError
        ("not-msgpack.msgpack", b"\xc1\x00garbage", T, "MalformedMessageError", "0xc1 is never used in msgpack", {}),
        ("truncated.msgpack", wire.encode(batch)[:-7], T, "MalformedMessageError", "cut short", {}),
        ("not-a-map.msgpack", msgpack.packb([2, "transitions"]), T, "MalformedMessageError", "an array, not a map", {}),
        ("wrong-type.msgpack", with_batch(first_seq="ten"), T, "MalformedMessageError", "first_seq a string", {}),
        ("negative-seq.msgpack", with_batch(first_seq=-1), T, "MalformedMessageError", "first_seq below 0", {}),
        ("missing-field.msgpack", msgpack.packb({k: v for k, v in batch_map.items() if k != "cost"}), T,
         "MalformedMessageError", "no cost", {}),
        ("unknown-field.msgpack", with_batch(extra=1), T, "MalformedMessageError", "a field schema 2 does not have", {}),
        ("snapshot-body-not-msgpack.msgpack", msgpack.packb({"schema": wire.SCHEMA, "kind": "snapshot", "body": b"\xc1",
                                                            "signature": b""}), S, "MalformedMessageError",
         "a snapshot whose body is not msgpack", {}),
        ("snapshot-body-unknown-field.msgpack", pack_snapshot(dict(snap_map, extra=1)), S, "MalformedMessageError",
         "a snapshot body with a field schema 2 does not have", {}),
        ("status-too-many-values.msgpack", msgpack.packb(dict(raw(status), values={f"v{i}": 1.0 for i in range(257)})),
         KEYS.actor_status(ACTOR), "MalformedMessageError", "257 values (256 at most)", {}),
        ("status-long-name.msgpack", msgpack.packb(dict(raw(status), values={"x" * 65: 1.0})), KEYS.actor_status(ACTOR),
         "MalformedMessageError", "a value name of 65 characters (64 at most)", {}),
        # UnknownSchemaError
        ("schema-1-transitions.msgpack", with_batch(schema=1), T, "UnknownSchemaError", "schema 1: not read by schema 2", {}),
        ("schema-1-snapshot.msgpack", msgpack.packb({"schema": 1, "kind": "snapshot", **snap_map, "signature": b""}), S,
         "UnknownSchemaError", "schema 1's snapshot (its signature inside the map it signed)", {}),
        ("schema-string.msgpack", with_batch(schema="2"), T, "UnknownSchemaError", "schema \"2\", a string", {}),
        ("schema-missing.msgpack", msgpack.packb({k: v for k, v in batch_map.items() if k != "schema"}), T,
         "UnknownSchemaError", "no schema field", {}),
        # UnknownKindError
        ("kind-unknown.msgpack", with_batch(kind="weights"), T, "UnknownKindError", "a kind nobody defined", {}),
        ("kind-wrong-key.msgpack", wire.encode(snap), T, "UnknownKindError", "a snapshot on a transitions key", {}),
        # InvalidFieldError
        ("rows-short.msgpack", with_batch(count=4), T, "InvalidFieldError", "arrays shorter than count says", {}),
        ("rows-nan.msgpack", bad_rows("state", np.full((3, 4), np.nan)), T, "InvalidFieldError", "NaN in state", {}),
        ("rows-action-2.msgpack", bad_rows("action", [0, 1, 2]), T, "InvalidFieldError", "action 2", {}),
        ("rows-end-3.msgpack", bad_rows("end", [0, 0, 3]), T, "InvalidFieldError", "end 3 (0..2)", {}),
        ("rows-command-range.msgpack", bad_rows("command", [0.0, 1.5, 0.0]), T, "InvalidFieldError", "command 1.5", {}),
        ("source-mismatch.msgpack", with_batch(source="real"), T, "InvalidFieldError", "real rows from a sim- actor", {}),
        ("actor-id-bad.msgpack", with_batch(actor="robot-1"), T, "InvalidFieldError", "an id without cart- or sim-", {}),
        ("snapshot-nan-weight.msgpack",
         pack_snapshot(dict(snap_map, layers=[dict(layer0, weight=np.full(24, np.nan, "<f4").tobytes()),
                                              *snap_map["layers"][1:]])), S, "InvalidFieldError", "NaN weights", {}),
        ("snapshot-chain.msgpack", pack_snapshot(dict(snap_map, layers=snap_map["layers"][:1])), S, "InvalidFieldError",
         "layers that do not end in one output", {}),
        ("snapshot-features.msgpack", pack_snapshot(dict(snap_map, features=["pos", "speed", "voltage"])), S,
         "InvalidFieldError", "an unknown feature", {}),
        ("snapshot-signature-length.msgpack", pack_snapshot(snap_map, b"x" * 10), S, "InvalidFieldError",
         "a signature of 10 bytes (0 or 64)", {}),
        ("ack-ranges.msgpack", msgpack.packb(dict(raw(ack), ranges=[[130, 120]])), A, "InvalidFieldError",
         "a range with lo >= hi", {}),
        ("episode-epsilon.msgpack", msgpack.packb(dict(raw(episode), epsilon=1.5)), E, "InvalidFieldError",
         "epsilon 1.5", {}),
        ("status-infinite.msgpack", msgpack.packb(dict(raw(status), values={"x": float("inf")})),
         KEYS.actor_status(ACTOR), "InvalidFieldError", "an infinite value", {}),
    ]
    return [(name, data, {"key": key, "verdict": verdict, "about": about, **({"expect": expect} if expect else {})})
            for name, data, key, verdict, about, expect in items]


def index(entries: list[tuple[str, bytes, dict]]) -> dict:
    return {
        "schema": wire.SCHEMA, "run": RUN, "public_key": "verify.pub",
        "about": "Each file is one message as it arrives on 'key'. verdict: 'accept', or the class of the error a "
                 "decoder must raise (protocol/WIRE.md, Errors). For accepted snapshots, 'signature' says what a "
                 "verifier holding verify.pub must conclude for run 'conformance', and 'greedy' gives states "
                 "(unscaled, in the snapshot's feature order) with the greedy action of each.",
        "vectors": [{"file": name, **entry} for name, _, entry in entries],
    }


def write(folder: Path = FOLDER) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    entries = vectors()
    for old in folder.glob("*.msgpack"):
        old.unlink()
    for name, data, _ in entries:
        (folder / name).write_bytes(data)
    (folder / "index.json").write_text(json.dumps(index(entries), indent=1) + "\n")
    (folder / "verify.pub").write_bytes(public_pem())


if __name__ == "__main__":
    write(Path(sys.argv[1]) if len(sys.argv) > 1 else FOLDER)
    print(f"wrote the conformance vectors to {FOLDER}")
