"""The wire's conformance vectors (``protocol/conformance/``): the files are what the generator makes,
the reference decoder reaches every verdict, every error class WIRE.md names and every kind is
covered, and a client written from WIRE.md alone verifies signatures and acts as the actors do."""

from __future__ import annotations

import ast
import json
import re
from pathlib import Path

import numpy as np
import pytest

from protocol import wire
from protocol.signing import SnapshotSigner, SnapshotVerifier
from tests.protocol import conformance, independent_client
from tests.protocol.test_wire import snapshot

FOLDER = conformance.FOLDER
INDEX = json.loads((FOLDER / "index.json").read_text())
WIRE_MD = (Path(wire.__file__).parent / "WIRE.md").read_text()


def kind_of_key(key: str) -> str:
    """The kind a key carries, as WIRE.md's key table says (what a client in another language does)."""
    parts = key.split("/")
    if parts[2] == "actor":
        return {"transitions": "transitions", "episodes": "episode", "status": "status"}[parts[4]]
    return {"snapshot": "snapshot", "ack": "ack", "status": "status", "model": "model"}[parts[3]]


def test_the_vectors_are_the_ones_the_generator_makes(tmp_path):
    conformance.write(tmp_path)
    made = sorted(p.name for p in tmp_path.iterdir())
    assert made == sorted(p.name for p in FOLDER.iterdir())
    for name in made:
        assert (tmp_path / name).read_bytes() == (FOLDER / name).read_bytes(), f"{name}: run python -m tests.protocol.conformance"


@pytest.mark.parametrize("vector", INDEX["vectors"], ids=[v["file"] for v in INDEX["vectors"]])
def test_the_reference_decoder_reaches_every_verdict(vector):
    data = (FOLDER / vector["file"]).read_bytes()
    expect = kind_of_key(vector["key"])
    if vector["verdict"] != "accept":
        with pytest.raises(getattr(wire, vector["verdict"])):
            wire.decode(data, expect=expect)
        return
    message = wire.decode(data, expect=expect)
    for name, value in vector.get("expect", {}).items():
        if name == "signature":
            verifier = SnapshotVerifier(FOLDER / INDEX["public_key"], INDEX["run"])
            if value == "valid":
                verifier.check(message)
            else:
                with pytest.raises(wire.InvalidFieldError, match="unsigned" if value == "unsigned" else "does not verify"):
                    verifier.check(message)
        elif name == "greedy":
            states = np.array(value["states"], np.float32)
            assert message.policy()(states[None])[0].tolist() == value["actions"]
        elif isinstance(message, wire.Status):
            assert message.values[name] == value
        else:
            assert getattr(message, name) == value


def test_every_error_class_wire_md_names_and_every_kind_is_covered():
    errors_section = WIRE_MD.split("## Errors", 1)[1]
    named = set(re.findall(r"`(\w+Error)`", errors_section))
    assert named == {"MessageTooLargeError", "MalformedMessageError", "UnknownSchemaError", "UnknownKindError",
                     "InvalidFieldError"}
    verdicts = {v["verdict"] for v in INDEX["vectors"]}
    assert verdicts == named | {"accept"}
    accepted = {kind_of_key(v["key"]) for v in INDEX["vectors"] if v["verdict"] == "accept"}
    assert accepted == set(wire.KINDS)
    signatures = {v["expect"]["signature"] for v in INDEX["vectors"] if "signature" in v.get("expect", {})}
    assert signatures == {"valid", "invalid", "unsigned"}


def test_the_independent_client_imports_nothing_of_the_project():
    tree = ast.parse(Path(independent_client.__file__).read_text())
    imported = {alias.name.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.Import) for alias in node.names}
    imported |= {node.module.split(".")[0] for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module}
    assert imported <= {"__future__", "base64", "msgpack", "numpy", "cryptography"}, imported


def test_a_client_written_from_wire_md_verifies_signatures_and_acts_alike(tmp_path):
    public = (FOLDER / INDEX["public_key"]).read_bytes()
    for vector in INDEX["vectors"]:
        verdict = vector.get("expect", {}).get("signature")
        if verdict is not None:
            assert independent_client.verify((FOLDER / vector["file"]).read_bytes(), INDEX["run"], public) == verdict
        if "greedy" in vector.get("expect", {}):
            greedy = vector["expect"]["greedy"]
            actions = independent_client.greedy((FOLDER / vector["file"]).read_bytes(), np.array(greedy["states"]))
            assert actions.tolist() == greedy["actions"]
    # and a snapshot the learner signs now, with a key made as a deployment makes it (dcmotor keys)
    from deploy.credentials import make_signing_key

    private, public = make_signing_key()
    (tmp_path / "signing.key").write_bytes(private)
    data = wire.encode(SnapshotSigner(tmp_path / "signing.key", "cart").sign(snapshot(version=9)))
    assert independent_client.verify(data, "cart", public) == "valid"
    assert independent_client.verify(data, "other", public) == "invalid"
