"""The courier's snapshot intake alone: decoded, signature-checked and version-checked once, then
into the loop's slot; the newest version taken survives a restart, so a replay is refused."""

from __future__ import annotations

import json
import time

import pytest

from actor import compact
from actor.courier.snapshots import SnapshotIntake
from actor.ring import PolicySlot, SharedBlock
from protocol import wire
from protocol.keys import RunKeys
from protocol.signing import SnapshotSigner
from tests.actor.courier_parts import RUN, identity, settle
from tests.protocol.test_wire import snapshot

KEYS = RunKeys(RUN)


def in_slot(slot: PolicySlot) -> int | None:
    """The version of what the loop would find in its slot (None: nothing new)."""
    payload = slot.poll()
    return None if payload is None else compact.unpack(payload, newer_than=0).version


@pytest.fixture
def signing(tmp_path):
    from deploy.credentials import make_signing_key

    private, public = make_signing_key()
    (tmp_path / "signing.key").write_bytes(private)
    (tmp_path / "verify.pub").write_bytes(public)
    return SnapshotSigner(tmp_path / "signing.key", RUN), str(tmp_path / "verify.pub")


def test_newer_valid_snapshots_go_to_the_slot_and_the_rest_are_counted(sessions, tmp_path):
    actor_session, _ = sessions
    slot = PolicySlot(SharedBlock(4))
    reader = PolicySlot(slot.block)
    intake = SnapshotIntake(identity(tmp_path), actor_session, slot, wire.Rejections("sim-p-0"))
    assert intake.offer("k", wire.encode(snapshot(version=5)))
    assert in_slot(reader) == 5
    assert not intake.offer("k", wire.encode(snapshot(version=5)))      # not newer: the loop keeps its own
    assert not intake.offer("k", wire.encode(snapshot(version=4)))
    assert not intake.offer("k", b"\x00garbage")
    assert not intake.offer("k", wire.encode(wire.Status("actor", "x", {})))   # a status on the snapshot key
    assert in_slot(reader) is None
    figures = intake.figures()
    age = figures.pop("snapshot_age_s")                                 # made at snapshot()'s default t_wall
    assert figures == {"snapshots_forwarded": 1, "forged_snapshots": 0, "stale_snapshots": 2} and 0 <= age < 5
    assert intake.rejections.total == 2
    intake.persist()
    assert json.loads((tmp_path / "snapshot_version.json").read_text()) == {"version": 5}
    intake.close()
    again = SnapshotIntake(identity(tmp_path), actor_session, PolicySlot(SharedBlock(4)), wire.Rejections("sim-p-0"))
    assert not again.offer("k", wire.encode(snapshot(version=5)))       # a replay after a restart: refused too
    assert again.offer("k", wire.encode(snapshot(version=6)))
    again.close()


def test_with_a_verify_key_only_signed_snapshots_are_taken(sessions, tmp_path, signing):
    actor_session, _ = sessions
    signer, verify_key = signing
    slot = PolicySlot(SharedBlock(4))
    intake = SnapshotIntake(identity(tmp_path, verify_key=verify_key), actor_session, slot, wire.Rejections("sim-p-0"))
    assert not intake.offer("k", wire.encode(snapshot(version=9)))                 # unsigned
    forged = SnapshotSigner(tmp_path / "signing.key", "another-run").sign(snapshot(version=9))
    assert not intake.offer("k", wire.encode(forged))                              # signed for another run
    assert intake.forged == 2 and intake.best_version == 0
    assert intake.offer("k", wire.encode(signer.sign(snapshot(version=9))))
    assert in_slot(PolicySlot(slot.block)) == 9
    intake.close()


def test_snapshots_come_from_the_learner_s_key_and_its_answer_at_start(sessions, tmp_path):
    actor_session, learner = sessions
    newest = wire.encode(snapshot(version=11))
    queryable = learner.declare_queryable(KEYS.snapshot, lambda query: query.reply(KEYS.snapshot, newest))
    settle()
    slot = PolicySlot(SharedBlock(4))
    reader = PolicySlot(slot.block)
    intake = SnapshotIntake(identity(tmp_path), actor_session, slot, wire.Rejections("sim-p-0"))
    settle()
    deadline = time.monotonic() + 5
    while intake.forwarded < 1 and time.monotonic() < deadline:
        intake.take()
        time.sleep(0.01)
    assert in_slot(reader) == 11                                    # the query at start-up
    learner.put(KEYS.snapshot, wire.encode(snapshot(version=12)))
    while intake.forwarded < 2 and time.monotonic() < deadline + 5:
        intake.take()
        time.sleep(0.01)
    assert in_slot(reader) == 12                                    # then the subscription
    queryable.undeclare()
    intake.close()
