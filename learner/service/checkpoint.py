"""The learner's checkpoint and its snapshot-version reservation, each replaced atomically.

A checkpoint holds the network and Rprop state and the counters (iteration, episodes
received) as a NumPy archive (no pickle). Snapshot versions are reserved in blocks on disk
before they are used, so a learner killed at any moment and started again publishes versions
above every one it ever published.
"""

from __future__ import annotations

import io
import json
import logging
import os
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from protocol.recordlog import atomic_write

log = logging.getLogger(__name__)

VERSION_BLOCK = 600_000
"""Versions reserved on disk at a time: ten minutes of the wall clock in milliseconds. Versions follow
the clock, so a block of 1,000 lasted one second and every snapshot rewrote (and fsynced) the
reservation on its way out: 50-70 ms of its latency while the dataset's own fdatasyncs kept the disk busy."""


class CheckpointError(RuntimeError):
    """A checkpoint file that exists but cannot be used; it names the file and why."""


@dataclass
class Checkpoint:
    flat: np.ndarray
    rprop_steps: np.ndarray
    rprop_previous: np.ndarray
    iteration: int
    episodes: int
    version: int
    parameters: int

    def save(self, path: str | os.PathLike) -> None:
        buffer = io.BytesIO()
        np.savez(buffer, flat=self.flat, rprop_steps=self.rprop_steps, rprop_previous=self.rprop_previous,
                 counters=np.array([self.iteration, self.episodes, self.version, self.parameters], np.int64))
        atomic_write(path, buffer.getvalue())

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Checkpoint | None":
        path = Path(path)
        if not path.exists():
            return None
        try:
            with np.load(path, allow_pickle=False) as archive:
                iteration, episodes, version, parameters = (int(v) for v in archive["counters"])
                return cls(archive["flat"], archive["rprop_steps"], archive["rprop_previous"], iteration, episodes,
                           version, parameters)
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as error:
            raise CheckpointError(f"{path}: unreadable checkpoint ({error}); move it away to start afresh") from None


class VersionCounter:
    """Snapshot versions that only grow, across restarts and even across a lost state folder.

    A version is the larger of the last one + 1 and the wall clock in milliseconds, so a learner
    started afresh elsewhere still publishes above every version an actor has seen; the block
    reserved on disk guards against a clock set back."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        reserved = 0
        if self.path.exists():
            try:
                reserved = int(json.loads(self.path.read_text())["reserved"])
            except (ValueError, KeyError, TypeError) as error:
                raise CheckpointError(f"{self.path}: unreadable version reservation ({error})") from None
        self.last = reserved  # every version up to the old reservation may have been used
        self.reserved = reserved

    def next(self) -> int:
        self.last = max(self.last + 1, int(time.time() * 1000))
        if self.last > self.reserved:
            self.reserved = self.last + VERSION_BLOCK - 1
            atomic_write(self.path, json.dumps({"reserved": self.reserved}).encode())
        return self.last
