"""Shared fixtures: the real golf-cart recordings (skipped where absent) and synthetic archives.

Modules that run torch set it to one thread at their top (the machine is shared); this file
imports no torch, so suites that never train do not pay for it.
"""

from __future__ import annotations

import gc
import subprocess
import sys
from pathlib import Path
from typing import Callable

import numpy as np
import pytest

from protocol.golfcart import DEFAULT_DATA_DIR

ROOT = Path(__file__).resolve().parents[1]
NO_DATA = f"the shared golf-cart recordings are not at {DEFAULT_DATA_DIR} (protocol.golfcart.DEFAULT_DATA_DIR)"


@pytest.fixture(scope="session", autouse=True)
def no_ring_left_behind():
    """A hardware actor a test kills (SIGKILL) cannot unlink its 9 MB ring in /dev/shm; the next actor's
    start would remove it, but after the suite none comes: the suite removes its dead actors' rings."""
    yield
    from actor.commands.running import remove_stale_rings

    if Path("/dev/shm").is_dir():
        remove_stale_rings(Path("/dev/shm"))


def real_data_files() -> list[Path]:
    """The shared .npz sessions, or [] where the folder is absent (tests then skip)."""
    return sorted(DEFAULT_DATA_DIR.glob("*.npz")) if DEFAULT_DATA_DIR.is_dir() else []


@pytest.fixture(scope="session")
def data_dir() -> Path:
    if not real_data_files():
        pytest.skip(NO_DATA)
    return DEFAULT_DATA_DIR


@pytest.fixture(scope="session")
def real_transitions(data_dir):
    from protocol.golfcart import load_transitions
    return load_transitions(data_dir)


@pytest.fixture(scope="session")
def knn(real_transitions):
    """The paper's 1-NN simulator over every shared recording (built once, ~0.3 s)."""
    from simulator.knn import KnnDynamics
    return KnnDynamics(real_transitions)


def valid_session_arrays(rows: int = 12, seed: int = 0) -> dict[str, np.ndarray]:
    """A small, well-formed session in the shared format (two episodes), for bad-input tests."""
    rng = np.random.default_rng(seed)
    half = rows // 2
    pos = rng.uniform(-0.3, 0.3, rows)
    vel = rng.uniform(-0.01, 0.01, rows)
    voltage = np.round(rng.uniform(-0.5, 0.5, rows), 1)
    return {
        "episode": np.repeat(np.arange(2, dtype=np.int32), [half, rows - half]),
        "step": np.concatenate([np.arange(half), np.arange(rows - half)]).astype(np.int32),
        "pos": pos, "vel": vel, "voltage": voltage,
        "action": (np.arange(rows) % 2).astype(np.int8),
        "cost": np.full(rows, 0.001),
        "next_pos": pos + vel, "next_vel": vel, "next_voltage": voltage,
        "failed": np.zeros(rows, dtype=bool),
    }


@pytest.fixture
def write_session(tmp_path) -> Callable[..., Path]:
    """Write a session .npz into tmp_path: ``write_session(name, drop=(...), **replaced_arrays)``."""

    def write(name: str = "session.npz", drop: tuple[str, ...] = (), **arrays) -> Path:
        content = {**valid_session_arrays(), **arrays}
        for field in drop:
            content.pop(field)
        path = tmp_path / name
        np.savez(path, **content)
        return path

    return write


@pytest.fixture
def sessions():
    """(an actor's Zenoh session, a learner's), joined on loopback: peer mode, multicast scouting off,
    explicit endpoints (``tests.system``)."""
    from tests.system import free_endpoint, loopback_session

    endpoint = free_endpoint()
    learner = loopback_session(listen=[endpoint])
    actor = loopback_session(connect=[endpoint])
    yield actor, learner
    actor.close()
    learner.close()


@pytest.fixture
def quiet_gc():
    """No garbage-collector pauses during a real-time test.

    The virtual cart and the driver share this process (the cart runs in a thread); a full
    collection of what earlier tests left behind can stall both past the firmware's 50 ms
    window, which would be the test's fault, not the code's.
    """
    gc.collect()
    gc.disable()
    yield
    gc.enable()


@pytest.fixture(scope="session")
def short_up_run(tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """One ``dcmotor up --minutes 0.6 --sims 1`` (about 45 s), run once for the tests that read what
    it printed and left: (the finished process, its ``--out`` folder). Tests only read the folder."""
    out = tmp_path_factory.mktemp("up")
    result = subprocess.run([sys.executable, "-m", "deploy.cli", "up", "--minutes", "0.6", "--sims", "1", "--out",
                             str(out)], capture_output=True, text=True, timeout=300, cwd=ROOT)
    return result, out
