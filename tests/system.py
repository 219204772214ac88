"""Helpers for tests that stand the system up as real processes over real Zenoh sessions on TCP.

``Processes`` starts ``dcmotor`` roles with their output in log files and stops every one of
them at the end of the test, whatever happened; ``Watcher`` is a Zenoh session of its own that
collects the heartbeats and snapshots of a run. Endpoints are explicit and scouting is off.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING, Callable, NoReturn

import numpy as np
import pytest
import zenoh

from protocol import transport, wire
from protocol.keys import RunKeys
from protocol.recordlog import RecordLog

if TYPE_CHECKING:
    from actor.partition import Partition


CI_VARIABLE = "DCMOTOR_CI"
"""Set to 1 by ``.ci/run``: what CI must be able to run is never skipped there."""


def cannot_run_here(reason: str) -> NoReturn:
    """Skip, saying why; under CI (``DCMOTOR_CI=1``) fail instead: a test CI must run (root on
    Linux makes network namespaces) is never skipped quietly there."""
    if os.environ.get(CI_VARIABLE) == "1":
        pytest.fail(f"{reason} ({CI_VARIABLE}=1: CI must run this test)", pytrace=False)
    pytest.skip(reason)


def veth_namespace(namespace: str, host_if: str, guest_if: str, host_ip: str, guest_ip: str, prefix: int = 24) -> None:
    """A network namespace joined to this one by a veth pair (root only; ``ip netns del`` undoes it,
    the pair with it). Raises CalledProcessError or OSError where it cannot be made."""
    def ip(*args: str) -> None:
        subprocess.run(["ip", *args], check=True, capture_output=True, text=True, timeout=10)

    ip("netns", "add", namespace)
    ip("link", "add", host_if, "type", "veth", "peer", "name", guest_if)
    ip("link", "set", guest_if, "netns", namespace)
    ip("addr", "add", f"{host_ip}/{prefix}", "dev", host_if)
    ip("link", "set", host_if, "up")
    ip("-n", namespace, "addr", "add", f"{guest_ip}/{prefix}", "dev", guest_if)
    ip("-n", namespace, "link", "set", guest_if, "up")
    ip("-n", namespace, "link", "set", "lo", "up")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def loopback_session(connect: list[str] = (), listen: list[str] = ("tcp/127.0.0.1:0",)) -> zenoh.Session:
    """A peer session on loopback: multicast scouting off, explicit endpoints."""
    return zenoh.open(transport.local_config(list(listen), list(connect)))


def received(subscriber, count: int = 1, timeout_s: float = 5.0) -> list:
    """At least ``count`` samples from a FIFO subscriber (fewer if ``timeout_s`` passes first)."""
    samples, deadline = [], time.monotonic() + timeout_s
    while len(samples) < count and time.monotonic() < deadline:
        sample = subscriber.try_recv()
        if sample is None:
            time.sleep(0.01)
        else:
            samples.append(sample)
    return samples


class Processes:
    """Started roles, each with its log; ``stop_all`` ends them (SIGTERM, then SIGKILL)."""

    def __init__(self, logs: Path, partition: "Partition | None" = None):
        self.logs = logs
        self.partition = partition
        """Where given, ``start(..., side=...)`` puts a process on the control core or the rest
        (``actor.partition``), as ``dcmotor up`` does."""
        self.running: dict[str, subprocess.Popen] = {}

    def start(self, name: str, *args: str, prefix: tuple[str, ...] = (), side: str | None = None) -> subprocess.Popen:
        self.logs.mkdir(parents=True, exist_ok=True)
        handle = open(self.logs / f"{name}.log", "a")
        command = [*prefix, sys.executable, "-m", "deploy.cli", *args]
        process = subprocess.Popen(command, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                   cwd=Path(__file__).resolve().parents[1], start_new_session=True)
        if self.partition is not None and side is not None:
            self.partition.place(process.pid, side, name.rstrip("0123456789-"))
        self.running[name] = process
        return process

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text() if path.exists() else ""

    def stop(self, name: str, timeout_s: float = 20.0) -> int:
        process = self.running.pop(name)
        if process.poll() is None:
            process.send_signal(signal.SIGTERM)
        try:
            return process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            raise AssertionError(f"{name} did not stop within {timeout_s} s of SIGTERM:\n{self.log(name)[-2000:]}")

    def port_of(self, name: str, timeout_s: float = 20.0) -> str:
        """The port a ``dcmotor virtual-cart`` process prints first (a pty's path, or ``unix://PATH``
        with ``--socket``); AssertionError if it does not."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            first = self.log(name).splitlines()[:1]
            if first and first[0].startswith(("/dev/", "unix://")):
                return first[0].strip()
            time.sleep(0.05)
        raise AssertionError(f"the virtual cart printed no port: {self.log(name)}")

    def kill(self, name: str) -> None:
        process = self.running.pop(name)
        process.kill()
        process.wait()

    def stop_all(self) -> None:
        for name in list(self.running):
            process = self.running.pop(name)
            if process.poll() is None:
                try:
                    os.killpg(process.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                process.wait()


class Watcher:
    """A session that keeps the newest heartbeat per role and every snapshot version seen; the
    learner's heartbeats about each actor (``learner/status/<id>``) join its own as ``<name>/<id>``."""

    def __init__(self, run: str, endpoint: str, config_file: Path | None = None):
        if config_file is not None:  # e.g. the watcher role of a secured deployment (dcmotor keys)
            config = zenoh.Config.from_file(str(config_file))
            config.insert_json5("connect/endpoints", json.dumps([endpoint]))
            self.session = zenoh.open(config)
        else:
            self.session = loopback_session(connect=[endpoint])
        self.keys = RunKeys(run)
        self._statuses = [self.session.declare_subscriber(key, zenoh.handlers.FifoChannel(4096))
                          for key in (self.keys.actor_status(), self.keys.learner_status, self.keys.learner_status_of())]
        self._snapshots = self.session.declare_subscriber(self.keys.snapshot, zenoh.handlers.FifoChannel(4096))
        self.status: dict[str, dict[str, float]] = {}
        self.versions: list[int] = []
        self.in_use: dict[str, list[int]] = {}
        self.refused = 0
        self.heard: dict[str, float] = {}
        """When (time.monotonic) each role's newest heartbeat came."""

    def poll(self) -> None:
        for subscriber in self._statuses:
            while (sample := subscriber.try_recv()) is not None:
                try:
                    status = wire.decode(sample.payload.to_bytes(), expect="status")
                except wire.WireError:
                    self.refused += 1  # a hostile message on a status key: a watcher shrugs too
                    continue
                about = self.keys.actor_of(str(sample.key_expr))
                if status.role == "learner":
                    values = status.values if about is None else {f"{k}/{about}": v for k, v in status.values.items()}
                    self.status.setdefault("learner", {}).update(values)
                    if about is None:
                        self.heard["learner"] = time.monotonic()
                    continue
                if about not in (None, status.id):
                    self.refused += 1
                    continue
                self.status[status.id] = status.values
                self.heard[status.id] = time.monotonic()
                if status.role == "actor" and "snapshot_in_use" in status.values:
                    self.in_use.setdefault(status.id, []).append(int(status.values["snapshot_in_use"]))
        while (sample := self._snapshots.try_recv()) is not None:
            try:
                self.versions.append(wire.decode(sample.payload.to_bytes()).version)
            except wire.WireError:
                pass

    def wait(self, condition: Callable[["Watcher"], bool], timeout_s: float, what: str) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.poll()
            if condition(self):
                return
            time.sleep(0.1)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; last heartbeats: {self.status}")

    def get(self, role: str, name: str, default: float = 0.0) -> float:
        return self.status.get(role, {}).get(name, default)

    def wait_all_stored(self, actors: list[str], timeout_s: float) -> bool:
        """Wait until the learner holds every row each actor says it sent; False (and why, on
        stderr) if that does not happen within ``timeout_s``: for benchmarks, which report it."""
        try:
            self.wait(lambda w: all(w.get("learner", f"upto/{a}") == w.get(a, "next_seq") > 0 for a in actors),
                      timeout_s, "every actor's transitions stored")
            return True
        except AssertionError as error:
            print(error, file=sys.stderr)
            return False

    def close(self) -> None:
        self.session.close()


def journalled_rows(journal: Path) -> int:
    """Rows an actor has numbered and kept in its journal on disk (read while it runs), 0 if none."""
    from protocol.recordlog import LogCorruptError

    rows = 0
    for segment in sorted(journal.glob("journal-*.log")):
        try:
            with RecordLog(segment, read_only=True) as log:
                for payload in log.records():
                    batch = wire.decode(payload, expect="transitions")
                    rows = max(rows, batch.first_seq + batch.count)
        except (LogCorruptError, FileNotFoundError):  # a segment being made (no header yet) or just deleted
            continue
    return rows


def stored_sequences(dataset: Path) -> dict[str, np.ndarray]:
    """Every sequence number the learner's dataset holds, per actor, in stored order."""
    seqs: dict[str, list[np.ndarray]] = {}
    with RecordLog(dataset, read_only=True) as log:
        for payload in log.records():
            batch = wire.decode(payload)
            seqs.setdefault(batch.actor, []).append(batch.seqs)
    return {actor: np.concatenate(parts) for actor, parts in seqs.items()}


def remove_run_folder(out: Path, keep: bool) -> None:
    """A benchmark's run folder (datasets, journals, logs: about 1 GB for ``transport.py``) goes once its
    figures are read, unless ``keep``; one line on stderr says which."""
    if keep or not out.exists():
        return
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    shutil.rmtree(out, ignore_errors=True)
    print(f"removed {out} ({size / 1e9:.2f} GB; --keep keeps it)", file=sys.stderr)


def lost_and_duplicates(sent: dict[str, int], stored: dict[str, np.ndarray]) -> tuple[int, int]:
    """Of the sequence numbers 0..sent[actor]-1 each actor numbered: how many the dataset lacks, and
    how many extra copies of a number it holds (``stored``: ``stored_sequences``)."""
    lost = duplicates = 0
    for actor, count in sent.items():
        seqs = stored.get(actor, np.array([], np.int64))
        duplicates += len(seqs) - len(np.unique(seqs))
        lost += count - int(np.isin(np.arange(count), seqs).sum())
    return lost, duplicates
