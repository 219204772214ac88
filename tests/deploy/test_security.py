"""Security for separate machines, on loopback with keys made at test time (``dcmotor keys``):
mutual TLS and passwords keep strangers out, access control keeps actors to their own keys,
and signed snapshots keep anyone without the learner's key away from the motor. Access control
and signing are each tested alone: well-formed, genuinely signed messages that only access
control can stop, and forgeries that access control lets through and only the signature stops."""

from __future__ import annotations

import json
import stat
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh

from protocol import wire
from protocol.signing import KeyFileError, SnapshotSigner, SnapshotVerifier
from tests.deploy.test_system_cli import dcmotor
from tests.protocol.test_wire import snapshot, transitions
from tests.system import Processes, Watcher, free_endpoint, stored_sequences

pytestmark = pytest.mark.slow
RUN = "secure"


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("keys")
    router = free_endpoint()
    result = dcmotor("keys", "--out", str(out), "--run", RUN, "--actors", "cart-0", "sim-s-0", "sim-s-1", "--router", router)
    assert result.returncode == 0, result.stderr
    return out


def config(keys: Path, role: str, **changes) -> zenoh.Config:
    document = json.loads((keys / "zenoh" / f"{role}.json5").read_text())
    for path, value in changes.items():
        node = document
        *parents, last = path.split("/")
        for part in parents:
            node = node[part]
        if value is None:
            node.pop(last, None)
        else:
            node[last] = value
    return zenoh.Config.from_json5(json.dumps(document))


def test_keys_are_private_and_refused_where_they_are_wrong(keys, tmp_path):
    for name in ("ca.key", "learner.key", "passwords.txt", "snapshot-signing.key", "zenoh/learner.json5"):
        assert stat.S_IMODE((keys / name).stat().st_mode) == 0o600, name
    again = dcmotor("keys", "--out", str(keys), "--run", RUN, "--actors", "cart-0")
    assert again.returncode == 2 and "already holds keys" in again.stderr
    with pytest.raises(KeyFileError, match="ca.pem: not a PEM public key"):
        SnapshotVerifier(keys / "ca.pem", RUN)                     # a certificate, not a key
    from cryptography import x509
    from cryptography.hazmat.primitives import serialization

    ec_public = tmp_path / "ec.pub"
    ec_public.write_bytes(x509.load_pem_x509_certificate((keys / "ca.pem").read_bytes()).public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo))
    with pytest.raises(KeyFileError, match="not an Ed25519 public key"):
        SnapshotVerifier(ec_public, RUN)                           # a key, of the wrong kind
    with pytest.raises(KeyFileError, match="no such snapshot-signing key file"):
        SnapshotSigner(tmp_path / "missing.key", RUN)
    garbage = tmp_path / "garbage.pub"
    garbage.write_text("not a key")
    bad = dcmotor("sim-actor", "--verify-key", str(garbage), "--run", RUN)
    assert bad.returncode == 2 and "garbage.pub: not a PEM public key" in bad.stderr and "Traceback" not in bad.stderr


def test_signatures_bind_the_weights_the_version_and_the_run(keys):
    signer, verifier = SnapshotSigner(keys / "snapshot-signing.key", RUN), SnapshotVerifier(keys / "snapshot-verify.pub", RUN)
    signed = wire.decode(wire.encode(signer.sign(snapshot(version=5))))
    verifier.check(signed)
    tampered_weights = [(w + np.float32(0.01), b) for w, b in signed.layers]
    for forged in (replace(signed, signature=b""), replace(signed, version=6), replace(signed, layers=tampered_weights),
                   replace(signed, signature=bytes(64))):
        with pytest.raises(wire.InvalidFieldError, match="signature"):
            verifier.check(forged)
    with pytest.raises(wire.InvalidFieldError, match="another run"):
        SnapshotVerifier(keys / "snapshot-verify.pub", "other-run").check(signed)


def test_without_a_certificate_or_the_password_nobody_gets_in(keys):
    router_endpoint = json.loads((keys / "zenoh" / "router.json5").read_text())["listen"]["endpoints"][0]
    with zenoh.open(config(keys, "router")):
        time.sleep(0.5)
        with zenoh.open(config(keys, "sim-s-0")):      # the right certificate and password: in
            pass
        no_certificate = {"transport/link/tls/connect_certificate": None, "transport/link/tls/connect_private_key": None}
        wrong_password = {"transport/auth/usrpwd/password": "guessed"}
        stranger_ca = {"transport/link/tls/root_ca_certificate": str(keys / "sim-s-0.pem")}  # trusts nothing valid
        for changes in (no_certificate, wrong_password, stranger_ca):
            with pytest.raises(zenoh.ZError, match="Unable to connect"):
                zenoh.open(config(keys, "sim-s-0", **changes))
        plain = zenoh.Config()
        plain.insert_json5("mode", '"client"')
        plain.insert_json5("connect/endpoints", json.dumps([router_endpoint.replace("tls/", "tcp/")]))
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(plain)                            # no TLS at all


def secured_system(keys: Path, tmp_path: Path, with_cart: bool = False) -> tuple[Processes, Watcher]:
    """Router, learner (signing) and sim-s-0 (verifying) through the secured router, and with
    ``with_cart`` the hardware actor cart-0 on a virtual cart; a watcher with the watcher's role."""
    processes = Processes(tmp_path / "logs")
    processes.start("router", "router", "--zenoh-config", str(keys / "zenoh" / "router.json5"))
    time.sleep(1.0)
    processes.start("learner", "learner", "--run", RUN, "--zenoh-config", str(keys / "zenoh" / "learner.json5"),
                    "--state-dir", str(tmp_path / "learner"), "--signing-key", str(keys / "snapshot-signing.key"))
    verify = ("--verify-key", str(keys / "snapshot-verify.pub"))
    processes.start("sim-s-0", "sim-actor", "--run", RUN, "--zenoh-config", str(keys / "zenoh" / "sim-s-0.json5"),
                    "--id", "sim-s-0", "--sim", "physics", "--pace", "free", "--state-dir", str(tmp_path / "sim"), *verify)
    if with_cart:
        processes.start("cart", "virtual-cart", "--seed", "3", "--realtime")
        processes.start("cart-0", "actor", "--port", processes.port_of("cart"), "--run", RUN, "--zenoh-config",
                        str(keys / "zenoh" / "cart-0.json5"), "--state-dir", str(tmp_path / "cart"), *verify)
    router = json.loads((keys / "zenoh" / "router.json5").read_text())["listen"]["endpoints"][0]
    return processes, Watcher(RUN, router, keys / "zenoh" / "watcher.json5")


def test_access_control_alone_stops_well_formed_signed_messages_a_peer_may_not_publish(keys, tmp_path):
    """An authenticated actor (sim-s-1) publishes, on keys its ACL forbids, messages every receiver
    would take: a snapshot genuinely signed with the learner's key and far newer, a valid batch on
    sim-s-0's key, an ack that would make sim-s-0 forget its journal. None is delivered: the
    receivers' refusal counters stay 0 and nothing changes; what it may publish (its own status)
    arrives, so its session was up."""
    processes, watcher = secured_system(keys, tmp_path)
    try:
        watcher.wait(lambda w: w.get("sim-s-0", "snapshots_taken") >= 1 and w.get("learner", "upto/sim-s-0") > 0, 120,
                     "learning through the secured router")
        genuine = wire.encode(SnapshotSigner(keys / "snapshot-signing.key", RUN).sign(snapshot(version=2**62)))
        spoofed_batch = wire.encode(transitions(n=5, actor="sim-s-0", first_seq=10**9))
        forged_ack = wire.encode(wire.Ack("learner-intruder", "sim-s-0", upto=10**12))
        own_status = wire.encode(wire.Status("actor", "sim-s-1", {"probe": 1.0}))
        keys_of = watcher.keys
        with zenoh.open(config(keys, "sim-s-1")) as intruder:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                intruder.put(keys_of.snapshot, genuine)
                intruder.put(keys_of.transitions("sim-s-0"), spoofed_batch)
                intruder.put(keys_of.ack("sim-s-0"), forged_ack)
                intruder.put(keys_of.actor_status("sim-s-1"), own_status)
                time.sleep(0.2)
        time.sleep(3)                      # two heartbeats after the last put
        watcher.poll()
        assert watcher.get("sim-s-1", "probe") == 1.0, "the intruder's session was up: its own status arrived"
        for actor in ("sim-s-0", "learner"):
            assert watcher.get(actor, "refused_messages", -1) == 0, f"{actor} was sent what access control forbids"
        assert watcher.get("sim-s-0", "forged_snapshots") == 0 and max(watcher.in_use["sim-s-0"]) < 2**62
        assert processes.stop("sim-s-0") == 0
        watcher.wait(lambda w: w.get("learner", "upto/sim-s-0") == w.get("sim-s-0", "next_seq") > 0, 30, "every row stored")
        sent = int(watcher.get("sim-s-0", "next_seq"))
        assert processes.stop("learner") == 0
        stored = stored_sequences(tmp_path / "learner" / "dataset.log")["sim-s-0"]
        np.testing.assert_array_equal(np.sort(stored), np.arange(sent))      # no spoofed rows among them
        assert json.loads((tmp_path / "sim" / "journal" / "acked.json").read_text())["upto"] <= sent
    finally:
        watcher.close()
        processes.stop_all()


def test_signing_alone_keeps_forgeries_from_the_motor_where_access_control_lets_them_through(keys, tmp_path):
    """A session with the learner's own certificate and password (the ACL lets its snapshots
    through) but not its signing key: replayed, wrongly signed, tampered and unsigned snapshots
    reach the sim actor and the cart's actor, which count and refuse them and keep acting on the
    learner's; then a genuinely signed one from the same session is taken, so the refusals were
    the signature's (and the version's) alone."""
    processes, watcher = secured_system(keys, tmp_path, with_cart=True)
    actors = ("sim-s-0", "cart-0")
    try:
        watcher.wait(lambda w: all(w.get(a, "snapshots_taken") >= 1 for a in actors), 150, "both actors acting")
        genuine_signer = SnapshotSigner(keys / "snapshot-signing.key", RUN)
        old = wire.encode(genuine_signer.sign(snapshot(version=3)))               # genuine, long superseded: a replay
        other_key = tmp_path / "other.key"
        from deploy.credentials import make_signing_key

        other_key.write_bytes(make_signing_key()[0])
        wrong_key = wire.encode(SnapshotSigner(other_key, RUN).sign(snapshot(version=2**62)))
        envelope = msgpack.unpackb(wire.encode(genuine_signer.sign(snapshot(version=2**62))))
        body = msgpack.unpackb(envelope["body"])
        body["layers"][0]["bias"] = np.ones(8, "<f4").tobytes()                   # tampered after signing
        tampered = msgpack.packb(dict(envelope, body=msgpack.packb(body)))
        unsigned = wire.encode(snapshot(version=2**62))
        with zenoh.open(config(keys, "learner")) as forger:
            # snapshots are taken latest-wins: one the learner's next overwrites before an actor reads
            # it is never seen, so each is sent until every actor has counted it
            for payload, counter in ((old, "stale_snapshots"), (wrong_key, "forged_snapshots"),
                                     (tampered, "forged_snapshots"), (unsigned, "forged_snapshots")):
                watcher.poll()
                before = {a: watcher.get(a, counter) for a in actors}
                deadline = time.monotonic() + 40
                while any(watcher.get(a, counter) <= before[a] for a in actors) and time.monotonic() < deadline:
                    forger.put(watcher.keys.snapshot, payload)
                    time.sleep(0.3)
                    watcher.poll()
                for actor in actors:
                    assert watcher.get(actor, counter) > before[actor], f"{actor}: {counter} did not count it"
            for actor in actors:
                assert max(watcher.in_use[actor]) < 2**62 and watcher.in_use[actor] == sorted(watcher.in_use[actor])
            episodes = watcher.get("cart-0", "episodes") + watcher.get("sim-s-0", "episodes")
            watcher.wait(lambda w: w.get("cart-0", "episodes") + w.get("sim-s-0", "episodes") > episodes, 60,
                         "the actors still acting")
            genuine = wire.encode(genuine_signer.sign(snapshot(version=2**62)))
            deadline = time.monotonic() + 30
            while watcher.get("sim-s-0", "snapshot_in_use") < 2**62 and time.monotonic() < deadline:
                forger.put(watcher.keys.snapshot, genuine)
                time.sleep(0.3)
                watcher.poll()
            assert watcher.get("sim-s-0", "snapshot_in_use") == 2**62, "access control let this session's snapshots through"
    finally:
        watcher.close()
        processes.stop_all()
