"""What the courier's part tests share: ring rows as a loop writes them, an identity in a temporary
state folder, a ring holding rows (the ``sessions`` fixture, a learner-side and an actor-side Zenoh
session joined on loopback, is in ``tests/conftest.py``)."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from actor.courier import CourierIdentity
from actor.ring import ROW, RingWriter, SharedBlock
from protocol import wire

RUN = "parts"


def settle(seconds: float = 0.5) -> None:
    """Let declarations reach the other session (Zenoh propagates them asynchronously)."""
    time.sleep(seconds)


def identity(state_dir: Path, actor: str = "sim-p-0", verify_key: str | None = None) -> CourierIdentity:
    return CourierIdentity(RUN, actor, "cart" if actor.startswith("cart-") else "physics", state_dir, verify_key)


def ring_rows(n: int, episode: int = 0, end: int = 0, goal: bool = False, policy_version: int = 0) -> np.ndarray:
    """``n`` rows of one episode as the loop writes them; the last ends it with ``end`` (0: runs on)."""
    rows = np.zeros(n, ROW)
    rows["episode"] = episode
    rows["step"] = np.arange(n)
    rows["t_monotonic"] = time.monotonic()
    rows["t_wall"] = time.time()
    rows["state"][:, 0] = np.linspace(0.3, 0.1, n)
    rows["next_state"][:, 0] = 0.0 if goal else 0.2
    rows["cost"] = 0.01
    rows["policy_version"] = policy_version
    rows["period_ms"] = 20.0
    rows["reply_ms"] = np.linspace(0.1, 1.0, n)
    rows["epsilon"] = 0.1
    rows["start_requested"] = 0.3
    rows["end"][-1] = end
    return rows


def block_with(*batches: np.ndarray, capacity: int = 1 << 12) -> SharedBlock:
    block = SharedBlock(capacity)
    writer = RingWriter(block)
    for rows in batches:
        writer.write(rows)
    return block


def decoded(samples: list, kind: str) -> list:
    return [wire.decode(sample.payload.to_bytes(), expect=kind) for sample in samples]
