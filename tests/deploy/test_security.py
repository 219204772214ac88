"""Security for separate machines, on loopback with keys made at test time (``dcmotor keys``):
mutual TLS and passwords keep strangers out, access control keeps actors to their own keys,
and signed snapshots keep anyone without the learner's key away from the motor."""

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
from tests.system import Processes, Watcher, free_endpoint
from tests.deploy.test_system_cli import dcmotor
from tests.protocol.test_wire import snapshot

pytestmark = pytest.mark.slow
RUN = "secure"


@pytest.fixture(scope="module")
def keys(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("keys")
    router = free_endpoint()
    result = dcmotor("keys", "--out", str(out), "--run", RUN, "--actors", "cart-0", "sim-s-0", "--router", router)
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


def test_only_the_learner_can_publish_snapshots_and_forgeries_never_move_the_motor(keys, tmp_path):
    """Through the secured router: an authenticated actor publishing a snapshot is stopped by
    access control; on a second, wrongly configured network (plain loopback, anyone may publish)
    forged, tampered and replayed snapshots reach the actor, which refuses and counts them and
    keeps its policy."""
    processes = Processes(tmp_path / "logs")
    watcher = None
    try:
        processes.start("router", "router", "--zenoh-config", str(keys / "zenoh" / "router.json5"))
        time.sleep(1.0)
        processes.start("learner", "learner", "--run", RUN, "--zenoh-config", str(keys / "zenoh" / "learner.json5"),
                        "--state-dir", str(tmp_path / "learner"), "--signing-key", str(keys / "snapshot-signing.key"))
        processes.start("sim-s-0", "sim-actor", "--run", RUN, "--zenoh-config", str(keys / "zenoh" / "sim-s-0.json5"),
                        "--id", "sim-s-0", "--sim", "physics", "--pace", "free", "--state-dir", str(tmp_path / "sim"),
                        "--verify-key", str(keys / "snapshot-verify.pub"))
        with zenoh.open(config(keys, "cart-0")) as intruder:   # authenticated, but not the learner
            deadline = time.monotonic() + 90
            forged = wire.encode(snapshot(version=2**62))
            while time.monotonic() < deadline:
                intruder.put(f"dcmotor/{RUN}/learner/snapshot", forged)
                intruder.put(f"dcmotor/{RUN}/actor/sim-s-0/transitions", b"spoofed")
                time.sleep(0.2)
                if (tmp_path / "sim" / "snapshot_version.json").exists():
                    break
            time.sleep(3)
        version = json.loads((tmp_path / "sim" / "snapshot_version.json").read_text())["version"]
        assert 0 < version < 2**62, "the actor took only the learner's signed snapshots"
        learner_log = processes.log("learner")
        assert "refused" not in learner_log or "another actor's key" not in learner_log  # spoofs never even arrived
    finally:
        processes.stop_all()
    # the same actor on a network with no protection at all: only its key check stands
    processes = Processes(tmp_path / "logs2")
    endpoint = free_endpoint()
    try:
        watcher = Watcher("open", endpoint)
        processes.start("learner", "learner", "--run", "open", "--listen", endpoint, "--state-dir", str(tmp_path / "l2"),
                        "--signing-key", str(keys / "snapshot-signing.key"))
        processes.start("sim-o-0", "sim-actor", "--run", "open", "--connect", endpoint, "--id", "sim-o-0", "--sim",
                        "physics", "--pace", "free", "--state-dir", str(tmp_path / "sim2"),
                        "--verify-key", str(keys / "snapshot-verify.pub"))
        watcher.wait(lambda w: w.get("sim-o-0", "snapshot_in_use") > 0, 90, "the actor acting on signed snapshots")
        genuine_signer = SnapshotSigner(keys / "snapshot-signing.key", "open")
        old = genuine_signer.sign(snapshot(version=3))                     # genuine, but long superseded: a replay
        other_key = tmp_path / "other.key"
        from deploy.credentials import make_signing_key

        other_key.write_bytes(make_signing_key()[0])
        forged = SnapshotSigner(other_key, "open").sign(snapshot(version=2**62))          # the wrong key
        envelope = msgpack.unpackb(wire.encode(genuine_signer.sign(snapshot(version=2**62))))
        body = msgpack.unpackb(envelope["body"])
        body["layers"][0]["bias"] = np.ones(8, "<f4").tobytes()                           # tampered after signing
        tampered = msgpack.packb(dict(envelope, body=msgpack.packb(body)))
        unsigned = wire.encode(snapshot(version=2**62))
        # snapshots are taken latest-wins: one the learner's next overwrites before the actor reads
        # it is simply never seen, so each is sent until the actor has counted it
        for payload, counter in ((wire.encode(old), "stale_snapshots"), (wire.encode(forged), "forged_snapshots"),
                                 (tampered, "forged_snapshots"), (unsigned, "forged_snapshots")):
            watcher.poll()
            before = watcher.get("sim-o-0", counter)
            deadline = time.monotonic() + 30
            while watcher.get("sim-o-0", counter) <= before and time.monotonic() < deadline:
                watcher.session.put("dcmotor/open/learner/snapshot", payload)
                time.sleep(0.3)
                watcher.poll()
            assert watcher.get("sim-o-0", counter) > before, f"{counter} did not count it"
        episodes = watcher.get("sim-o-0", "episodes")
        watcher.wait(lambda w: w.get("sim-o-0", "episodes") > episodes, 30, "the actor still acting")
        assert max(watcher.in_use["sim-o-0"]) < 2**62 and watcher.in_use["sim-o-0"] == sorted(watcher.in_use["sim-o-0"])
    finally:
        if watcher is not None:
            watcher.close()
        processes.stop_all()
