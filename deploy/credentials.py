"""``dcmotor keys``: certificates, passwords, a snapshot-signing key and Zenoh configs for a deployment.

    dcmotor keys --out DIR --run NAME --actors cart-0 sim-a-0 ... [--hosts learner.lan 10.0.0.5 ...]

Makes, in DIR (private files mode 0600):

| file | what |
|---|---|
| ``ca.pem``, ``ca.key`` | a certificate authority of this deployment only (keep ``ca.key`` offline) |
| ``<role>.pem``, ``<role>.key`` | a certificate per role (``learner``, ``router``, ``watcher``: read-only heartbeats, each actor), its common name the role |
| ``passwords.txt`` | ``user:password`` per role, for Zenoh's user-password authentication |
| ``snapshot-signing.key`` | the learner's Ed25519 key; snapshots are signed with it |
| ``snapshot-verify.pub`` | its public half; actors act only on snapshots it verifies |
| ``zenoh/<role>.json5`` | a Zenoh config per role through the router: mutual TLS, user and password, and on the router access control (only the learner may publish snapshots and acks, each actor only its own transitions) |
| ``zenoh/learner-direct.json5``, ``zenoh/<actor>-direct.json5`` | the two-machine set-up: actors connect to the learner, which enforces the same access control |

Copy each role's files to its machine; nothing else is shared.
"""

from __future__ import annotations

import argparse
import datetime
import ipaddress
import json
import os
import secrets
import sys
from pathlib import Path

from protocol.commandline import Parser, output_dir
from protocol.keys import check_actor, check_run

VALID_DAYS = 825
HANDSHAKE_TIMEOUT_MS = 30_000
"""How long a session's handshake may take, opening (a client) or accepting (the router, a learner)."""


def _private(path: Path, data: bytes) -> None:
    path.write_bytes(data)
    os.chmod(path, 0o600)


def _key():
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def _pem_key(key) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())


def make_ca(name: str):
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import NameOID

    key = _key()
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
            .not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True, content_commitment=False,
                                         key_encipherment=False, data_encipherment=False, key_agreement=False,
                                         encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    return key, cert


def make_certificate(ca_key, ca_cert, common_name: str, hosts: list[str]):
    """A certificate for one role, usable both to accept and to make TLS connections."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = _key()
    names: list[x509.GeneralName] = [x509.DNSName(common_name), x509.DNSName("localhost")]
    for host in hosts:
        try:
            names.append(x509.IPAddress(ipaddress.ip_address(host)))
        except ValueError:
            names.append(x509.DNSName(host))
    names.append(x509.IPAddress(ipaddress.ip_address("127.0.0.1")))
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, common_name)]))
            .issuer_name(ca_cert.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=VALID_DAYS))
            .add_extension(x509.SubjectAlternativeName(list(dict.fromkeys(names))), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH, ExtendedKeyUsageOID.CLIENT_AUTH]),
                           critical=False)
            .sign(ca_key, hashes.SHA256()))
    return key, cert


def make_signing_key() -> tuple[bytes, bytes]:
    """(private PEM, public PEM) of an Ed25519 snapshot-signing key."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import ed25519

    key = ed25519.Ed25519PrivateKey.generate()
    public = key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    return _pem_key(key), public


def access_control(run: str, actors: list[str]) -> dict:
    """Zenoh access control for a run, enforced where everything meets (the router, or the learner
    that actors connect to directly): deny by default; the learner alone may publish snapshots
    and acknowledgements; each actor may publish only its own transitions, episodes and status.

    Each rule names the direction as seen from the enforcing node: *ingress* is what a remote
    may send it, *egress* what it may pass on to that remote (data, and the declarations that
    let the remote know someone listens)."""
    base = f"dcmotor/{run}"
    learner_keys, alive = f"{base}/learner/**", f"{base}/alive/**"
    rules = [
        {"id": "from-learner", "permission": "allow", "flows": ["ingress"],
         "messages": ["put", "delete", "declare_queryable", "reply", "liveliness_token"],
         "key_exprs": [learner_keys, f"{base}/alive/learner"]},
        {"id": "learner-listens", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [f"{base}/actor/**", alive]},
        {"id": "to-learner", "permission": "allow", "flows": ["egress"],
         "messages": ["put", "delete", "query", "liveliness_token", "declare_subscriber", "declare_liveliness_subscriber"],
         "key_exprs": [f"{base}/actor/**", alive, learner_keys]},
    ]
    subjects = [{"id": "learner", "cert_common_names": ["learner"], "usernames": ["learner"]}]
    policies = [{"rules": ["from-learner", "learner-listens", "to-learner"], "subjects": ["learner"]}]
    for actor in actors:
        own, ack = f"{base}/actor/{actor}/**", f"{base}/learner/ack/{actor}"
        snapshot, token = f"{base}/learner/snapshot", f"{base}/alive/actor/{actor}"
        rules += [
            {"id": f"from-{actor}", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "delete", "liveliness_token"], "key_exprs": [own, token]},
            {"id": f"{actor}-listens", "permission": "allow", "flows": ["ingress"],
             "messages": ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"],
             "key_exprs": [snapshot, ack, f"{base}/alive/learner"]},
            {"id": f"to-{actor}", "permission": "allow", "flows": ["egress"],
             "messages": ["put", "reply", "liveliness_token", "declare_subscriber", "declare_queryable"],
             "key_exprs": [snapshot, ack, f"{base}/alive/learner", own]},
            # the learner's subscriptions span every actor (actor/*/transitions): an actor must hear
            # of them, or its publishers (which send only where someone listens) send nothing
            {"id": f"{actor}-hears-subscribers", "permission": "allow", "flows": ["egress"],
             "messages": ["declare_subscriber"], "key_exprs": [f"{base}/actor/**"]},
        ]
        subjects.append({"id": actor, "cert_common_names": [actor], "usernames": [actor]})
        policies.append({"rules": [f"from-{actor}", f"{actor}-listens", f"to-{actor}", f"{actor}-hears-subscribers"],
                         "subjects": [actor]})
    watched = [f"{base}/actor/*/status", f"{base}/actor/*/episodes", f"{base}/learner/status", f"{base}/learner/status/*",
               f"{base}/learner/snapshot"]
    rules += [
        {"id": "watcher-listens", "permission": "allow", "flows": ["ingress"],
         "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"],
         "key_exprs": [*watched, alive]},
        {"id": "to-watcher", "permission": "allow", "flows": ["egress"], "messages": ["put", "liveliness_token"],
         "key_exprs": [*watched, alive]},
    ]
    subjects.append({"id": "watcher", "cert_common_names": ["watcher"], "usernames": ["watcher"]})
    policies.append({"rules": ["watcher-listens", "to-watcher"], "subjects": ["watcher"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def zenoh_config(role: str, directory: Path, mode: str, listen: list[str], connect: list[str], password: str,
                 acl: dict | None) -> dict:
    config = {
        "mode": mode,
        "listen": {"endpoints": listen},
        "connect": {"endpoints": connect},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {
            # the TLS and password handshake of a session on a busy machine may take seconds: a
            # slow one is waited for (Zenoh's default is 10 s), and one that fails is tried again
            # (protocol.transport.open_session)
            "unicast": {"open_timeout": HANDSHAKE_TIMEOUT_MS, "accept_timeout": HANDSHAKE_TIMEOUT_MS},
            # msgpack bytes only: a killed process would leave its segment in /dev/shm
            "shared_memory": {"enabled": False},
            "link": {"tls": {
                "root_ca_certificate": str(directory / "ca.pem"),
                "listen_private_key": str(directory / f"{role}.key"),
                "listen_certificate": str(directory / f"{role}.pem"),
                "connect_private_key": str(directory / f"{role}.key"),
                "connect_certificate": str(directory / f"{role}.pem"),
                "enable_mtls": True,
                "verify_name_on_connect": False,
            }},
            "auth": {"usrpwd": {"user": role, "password": password,
                                **({"dictionary_file": str(directory / "passwords.txt")} if acl is not None else {})}},
        },
    }
    if acl is not None:
        config["access_control"] = acl
    return config


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor keys", description="certificates, passwords, the snapshot-signing "
                                     "key and Zenoh configs for a deployment (see the module doc)")
    parser.add_argument("--out", required=True, help="folder to write them to (created; must not hold keys already)")
    parser.add_argument("--run", required=True, help="the run name the access control is written for")
    parser.add_argument("--actors", nargs="+", required=True, metavar="ID", help="actor ids (cart-..., sim-...)")
    parser.add_argument("--hosts", nargs="*", default=[], help="host names or addresses the certificates must name")
    parser.add_argument("--router", default="tcp/127.0.0.1:7448", metavar="HOST:PORT",
                        help="where the router listens (tls/ replaces tcp/ in the configs; default 127.0.0.1:7448)")
    parser.add_argument("--learner-listen", default="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                        help="where the learner listens for direct (two-machine) connections")
    parser.add_argument("--key-dir", metavar="DIR", help="where the key files will be on the machines, as the configs "
                                                          "name them (default: --out)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    out = Path(args.out)
    try:
        check_run(args.run)
        for actor in args.actors:
            check_actor(actor)
        if len(set(args.actors)) != len(args.actors):
            raise ValueError("--actors: an id is named twice")
        if out.exists() and any(out.glob("*.key")):
            raise ValueError(f"--out {out}: already holds keys; refusing to overwrite them")
        output_dir(out / "zenoh", "--out")  # the folder and its zenoh/ (proved writable)
    except (ValueError, OSError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    from cryptography.hazmat.primitives import serialization

    directory = Path(args.key_dir) if args.key_dir else out.resolve()
    ca_key, ca_cert = make_ca(f"dcmotor-rl {args.run} CA")
    _private(out / "ca.key", _pem_key(ca_key))
    (out / "ca.pem").write_bytes(ca_cert.public_bytes(serialization.Encoding.PEM))
    roles = ["learner", "router", "watcher", *args.actors]
    passwords = {role: secrets.token_urlsafe(24) for role in roles}
    for role in roles:
        key, cert = make_certificate(ca_key, ca_cert, role, args.hosts)
        _private(out / f"{role}.key", _pem_key(key))
        (out / f"{role}.pem").write_bytes(cert.public_bytes(serialization.Encoding.PEM))
    _private(out / "passwords.txt", "".join(f"{role}:{passwords[role]}\n" for role in roles).encode())
    private, public = make_signing_key()
    _private(out / "snapshot-signing.key", private)
    (out / "snapshot-verify.pub").write_bytes(public)
    router = args.router.replace("tcp/", "tls/", 1)
    learner_listen = args.learner_listen.replace("tcp/", "tls/", 1)
    acl = access_control(args.run, args.actors)
    configs = {
        "router": zenoh_config("router", directory, "router", [router], [], passwords["router"], acl),
        "learner": zenoh_config("learner", directory, "client", [], [router], passwords["learner"], None),
        "watcher": zenoh_config("watcher", directory, "client", [], [router], passwords["watcher"], None),
        "learner-direct": zenoh_config("learner", directory, "peer", [learner_listen], [], passwords["learner"], acl),
        **{f"{actor}-direct": zenoh_config(actor, directory, "client", [], [learner_listen], passwords[actor], None)
           for actor in args.actors},
        **{actor: zenoh_config(actor, directory, "client", [], [router], passwords[actor], None) for actor in args.actors},
    }
    for role, config in configs.items():
        path = out / "zenoh" / f"{role}.json5"
        _private(path, json.dumps(config, indent=2).encode())
    print(f"dcmotor keys: wrote certificates, passwords, the snapshot key and Zenoh configs for "
          f"{', '.join(roles)} in {out}")
    print(f"  learner: --zenoh-config {out}/zenoh/learner.json5 --signing-key {out}/snapshot-signing.key")
    print(f"  actors:  --zenoh-config {out}/zenoh/<id>.json5 --verify-key {out}/snapshot-verify.pub")
    return 0
