"""Signed snapshots: an actor acts only on weights the learner's key signed.

Transport security (mutual TLS, passwords, access control: ``dcmotor keys``) keeps strangers
off the network; signing keeps them away from the motor even on a network configured wrongly.
The learner signs each snapshot with its Ed25519 key; an actor given the public key refuses
any snapshot without a valid signature (forged, tampered, or for another run). Replays are
refused by version: an actor takes only versions above the one it acts on, and remembers it
across its restarts.

The signature is Ed25519 (RFC 8032) over ``CONTEXT``, the run name in UTF-8, one NUL byte, and
the snapshot's ``body`` bytes exactly as they travel (``protocol/WIRE.md``, "Signatures"): a
verifier needs the message as received and the public key, nothing re-encoded. Keys are PEM:
the private one PKCS#8, the public one SubjectPublicKeyInfo (RFC 8410; its last 32 bytes of DER
are the raw key).
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path

from protocol import wire

CONTEXT = b"dcmotor-rl snapshot signature v2\x00"


class KeyFileError(ValueError):
    """A key file that is missing, unreadable or not the kind of key it should be."""


def signed_message(body: bytes, run: str) -> bytes:
    """What the signature covers: ``CONTEXT``, the run (UTF-8), NUL, the body's bytes as sent."""
    return CONTEXT + run.encode() + b"\x00" + bytes(body)


def _read(path: str | os.PathLike, what: str) -> bytes:
    path = Path(path)
    try:
        return path.read_bytes()
    except FileNotFoundError:
        raise KeyFileError(f"{path}: no such {what} file") from None
    except OSError as error:
        raise KeyFileError(f"{path}: cannot read the {what} ({error})") from None


class SnapshotSigner:
    """The learner's side."""

    def __init__(self, key_file: str | os.PathLike, run: str):
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519

        data = _read(key_file, "snapshot-signing key")
        try:
            key = serialization.load_pem_private_key(data, password=None)
        except (ValueError, TypeError) as error:
            raise KeyFileError(f"{key_file}: not a PEM private key without a password ({error})") from None
        if not isinstance(key, ed25519.Ed25519PrivateKey):
            raise KeyFileError(f"{key_file}: not an Ed25519 key (made by 'dcmotor keys': snapshot-signing.key)")
        self._key, self.run = key, run

    def sign(self, snapshot: wire.Snapshot) -> wire.Snapshot:
        """The snapshot, signed: it carries the body bytes the signature covers, and is encoded with them."""
        body = wire.snapshot_body(snapshot)
        return wire.with_body(replace(snapshot, signature=self._key.sign(signed_message(body, self.run))), body)


class SnapshotVerifier:
    """An actor's side: ``verify`` says whether a snapshot is the learner's."""

    def __init__(self, key_file: str | os.PathLike, run: str):
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519

        data = _read(key_file, "snapshot-verify key")
        try:
            key = serialization.load_pem_public_key(data)
        except (ValueError, TypeError) as error:
            raise KeyFileError(f"{key_file}: not a PEM public key ({error})") from None
        if not isinstance(key, ed25519.Ed25519PublicKey):
            raise KeyFileError(f"{key_file}: not an Ed25519 public key (made by 'dcmotor keys': snapshot-verify.pub)")
        self._key, self.run = key, run

    def check(self, snapshot: wire.Snapshot) -> None:
        """Raise ``wire.InvalidFieldError`` unless the learner's key signed this snapshot for this run."""
        from cryptography.exceptions import InvalidSignature

        if not snapshot.signature:
            raise wire.InvalidFieldError("snapshot.signature: unsigned, and this actor acts only on signed snapshots")
        body = snapshot.body or wire.snapshot_body(snapshot)  # as received; a snapshot made here: its encoding
        try:
            self._key.verify(snapshot.signature, signed_message(body, self.run))
        except InvalidSignature:
            raise wire.InvalidFieldError("snapshot.signature: does not verify (forged, tampered or for another run)") from None
