"""A third party's snapshot client, written from ``protocol/WIRE.md`` alone: it imports nothing of
this project (``test_conformance`` checks that), only msgpack, an Ed25519 implementation and numpy.

It does what WIRE.md's "Signatures" and "Acting" sections say: read the envelope, verify the
signature over the context, the run, a NUL and the body's bytes as received, read the body, and
act greedily on the network.
"""

from __future__ import annotations

import msgpack
import numpy as np

CONTEXT = b"dcmotor-rl snapshot signature v2\x00"
SPKI_ED25519_PREFIX = bytes.fromhex("302a300506032b6570032100")
"""DER of an Ed25519 SubjectPublicKeyInfo before the 32 key bytes (RFC 8410)."""


def raw_public_key(pem: bytes) -> bytes:
    """The 32 bytes of an Ed25519 public key in PEM (what ``dcmotor keys`` writes as snapshot-verify.pub)."""
    import base64

    lines = [line for line in pem.decode().strip().splitlines() if not line.startswith("-----")]
    der = base64.b64decode("".join(lines))
    if len(der) != 44 or not der.startswith(SPKI_ED25519_PREFIX):
        raise ValueError("not an Ed25519 public key")
    return der[len(SPKI_ED25519_PREFIX):]


def envelope(data: bytes) -> dict:
    message = msgpack.unpackb(data, raw=False)
    if message.get("schema") != 2 or message.get("kind") != "snapshot":
        raise ValueError("not a schema-2 snapshot")
    return message


def verify(data: bytes, run: str, public_pem: bytes) -> str:
    """'valid', 'invalid' or 'unsigned': the signature of a snapshot as received, for ``run``."""
    from cryptography.exceptions import InvalidSignature
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey

    message = envelope(data)
    signature, body = message["signature"], message["body"]
    if not signature:
        return "unsigned"
    key = Ed25519PublicKey.from_public_bytes(raw_public_key(public_pem))
    try:
        key.verify(signature, CONTEXT + run.encode("utf-8") + b"\x00" + body)
    except InvalidSignature:
        return "invalid"
    return "valid"


def greedy(data: bytes, states: np.ndarray) -> np.ndarray:
    """Greedy actions for unscaled states in the snapshot's feature order (WIRE.md, "Acting")."""
    body = msgpack.unpackb(envelope(data)["body"], raw=False)
    scaled = np.asarray(states, np.float64) * np.asarray(body["input_scale"], np.float64)
    outputs = []
    for action in (0.0, 1.0):
        h = np.column_stack([scaled, np.full(len(scaled), action)])
        for layer in body["layers"]:
            w = np.frombuffer(layer["weight"], "<f4").reshape(layer["fan_in"], layer["fan_out"])
            b = np.frombuffer(layer["bias"], "<f4")
            h = 1.0 / (1.0 + np.exp(-(h @ w + b)))
        outputs.append(h[:, 0])
    return (outputs[1] < outputs[0]).astype(int)
