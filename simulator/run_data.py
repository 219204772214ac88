"""The cart's rows a learner stored during ``dcmotor up`` or a deployment, as a golf-cart Recording.

A learner keeps every accepted transition in ``dataset.log`` (``protocol.recordlog``: checksummed
records, each a msgpack ``transitions`` message of ``protocol.wire``). ``read_run`` reads it
read-only, keeps the rows of the hardware actors (ids ``cart-...``, source ``real``) and lays
them out as ``protocol.golfcart.Recording`` with one session per cart actor, so everything that
reads recorded sessions (the gap diagnosis, ``simulator.plant.recalibrate``, fidelity) reads a
run too. Simulated rows are only counted (by simulator), never decoded in full.

| what is given | where the dataset is looked for |
|---|---|
| a ``dcmotor up`` run folder (``runs/<stamp>``) | ``<folder>/learner/dataset.log`` |
| a learner's state folder (``--state-dir``) | ``<folder>/dataset.log`` |
| the file itself | ``dataset.log`` |

| state column (``protocol.wire.Transitions``) | Recording field |
|---|---|
| 0: position error to the target (rev) | ``pos`` (+ ``target``, 0 unless told) |
| 1: velocity (rev per step) | ``vel`` |
| 2: command applied now | ``voltage`` |
| 3: command pending | not kept (the next row's ``voltage``) |
| ``end`` = forbidden | ``failed`` |

Episodes are rebuilt per actor from (episode, step), each row once; an episode is cut at the
first break (a missing step, a position that does not follow on, a skipped status frame) and
what follows is dropped (``RunData.dropped_rows`` counts it), so every kept episode is a run
of 20 ms steps from its start.

Errors, each a ``RunDataError`` (a ``ValueError``) whose one-line message names the file:

| error | when |
|---|---|
| ``NoRowsError`` | no dataset there, an empty one, or no cart rows in it |
| ``SchemaVersionError`` | a record written by another schema version of the wire format |
| ``TornTailError`` | the file ends in a record cut short or failing its checksum (the learner is still writing it, or stopped mid-write: it cuts such a tail at its next start) |
| ``RunDataError`` | not a record log, or a record that is not a transitions message |
"""

from __future__ import annotations

import os
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np

from protocol import wire
from protocol.golfcart import Recording
from protocol.recordlog import LogCorruptError, RecordLog

CART_PREFIX = "cart-"
FORBIDDEN = wire.END_CODES["forbidden"]
SKIPPED_FRAME_MS = 30.0
"""A step whose status came more than this after the previous one spans a skipped frame."""


class RunDataError(ValueError):
    """A run's stored rows cannot be read as the cart's recording; the message names the file."""


class NoRowsError(RunDataError):
    """No dataset, an empty one, or one without rows of the cart."""


class SchemaVersionError(RunDataError):
    """A record of another schema version of the wire format."""


class TornTailError(RunDataError):
    """The dataset ends in a record cut short or failing its checksum."""


class _Peek(msgspec.Struct):
    """The header fields of a stored message, decoded without its arrays."""

    schema: int
    kind: str
    actor: str = ""
    source: str = ""
    simulator: str = ""


_PEEK = msgspec.msgpack.Decoder(_Peek)


@dataclass(frozen=True)
class RunData:
    """The cart's recording from one dataset, and what else the dataset held."""

    recording: Recording | None
    """The cart's rows (None when there are none: ``read_run`` raises instead, ``scan`` does not)."""
    path: Path
    actors: tuple[str, ...]
    """The cart actors, in session order."""
    cart_rows: int
    dropped_rows: int
    """Cart rows left out: after a break in their episode (see the module docstring)."""
    sim_rows: dict[str, int] = field(default_factory=dict)
    """Simulated rows by the simulator that made them (``knn``, ``physics``, ...)."""

    @property
    def episodes(self) -> int:
        return 0 if self.recording is None else len(self.recording.episode_starts())


def dataset_path(path: str | os.PathLike) -> Path:
    """The ``dataset.log`` a run folder, a learner's state folder or the file itself names."""
    path = Path(path)
    if path.is_file():
        return path
    for candidate in (path / "learner" / "dataset.log", path / "dataset.log"):
        if candidate.is_file():
            return candidate
    if not path.exists():
        raise NoRowsError(f"{path}: no such run folder, learner state folder or dataset file")
    raise NoRowsError(f"{path}: holds no stored rows (no learner/dataset.log nor dataset.log): not a dcmotor up run "
                      f"folder or a learner's state folder, or the learner never stored a row")


def read_run(path: str | os.PathLike, target: float = 0.0, prefix: str = CART_PREFIX) -> RunData:
    """The cart's rows of the dataset ``path`` names (see the module docstring); NoRowsError without any."""
    data = scan(path, target, prefix)
    if data.recording is None:
        sims = ", ".join(f"{n:,} from {s or 'a simulator'}" for s, n in data.sim_rows.items())
        raise NoRowsError(f"{data.path}: holds no rows of a cart actor ({prefix}...)"
                          + (f"; only simulated ones ({sims})" if sims else ""))
    return data


def scan(path: str | os.PathLike, target: float = 0.0, prefix: str = CART_PREFIX) -> RunData:
    """As ``read_run``, but a dataset without cart rows gives ``recording=None`` rather than an error."""
    file = dataset_path(path)
    try:
        size = file.stat().st_size  # before the scan: a record a live learner appends later is no torn tail
        log = RecordLog(file, read_only=True)
    except LogCorruptError as error:
        raise RunDataError(f"{file}: not a learner's dataset ({error})") from None
    except OSError as error:
        raise RunDataError(f"{file}: cannot be read ({error.strerror or error})") from None
    try:
        if log.end < size:
            raise TornTailError(f"{file}: a torn tail: {size - log.end} byte(s) after the last whole record (at byte "
                                f"{log.end}) are cut short or fail their checksum; the learner is still writing it or "
                                f"stopped mid-write (it cuts the tail at its next start): stop it, then read again")
        batches: dict[str, list[wire.Transitions]] = {}
        sims: Counter = Counter()
        for number, payload in enumerate(log.records()):
            peek = _peek(payload, file, number)
            if not peek.actor.startswith(prefix):
                sims[peek.simulator] += _count(payload)
                continue
            try:
                batch = wire.decode(payload, expect="transitions")
            except wire.WireError as error:
                raise RunDataError(f"{file}: record {number} of {peek.actor} is unreadable ({error})") from None
            batches.setdefault(batch.actor, []).append(batch)
    finally:
        log.close()
    if not batches and not sims:
        raise NoRowsError(f"{file}: holds no stored rows (an empty dataset)")
    recording, cart_rows, dropped = _recording(batches, target, file)
    return RunData(recording, file, tuple(sorted(batches)), cart_rows, dropped, dict(sims))


def _peek(payload: bytes, file: Path, number: int) -> _Peek:
    try:
        peek = _PEEK.decode(payload)
    except msgspec.DecodeError as error:
        raise RunDataError(f"{file}: record {number} is not a stored message ({error})") from None
    if peek.schema != wire.SCHEMA:
        raise SchemaVersionError(f"{file}: record {number} is of schema version {peek.schema}, this build reads "
                                 f"{wire.SCHEMA}: a dataset from another version of dcmotor-rl")
    if peek.kind != "transitions":
        raise RunDataError(f"{file}: record {number} is a '{peek.kind}' message; a dataset holds transitions only")
    return peek


class _Count(msgspec.Struct):
    count: int = 0


_COUNT = msgspec.msgpack.Decoder(_Count)


def _count(payload: bytes) -> int:
    return int(_COUNT.decode(payload).count)


def cart_recording(batches: dict[str, list[wire.Transitions]], target: float = 0.0, name: str = "run"
                   ) -> tuple[Recording | None, int, int]:
    """(the Recording, cart rows given, rows dropped) of each cart actor's batches, laid out as
    ``read_run`` does (for a reader that follows a dataset as it grows, e.g. a learner's modeller)."""
    return _recording(batches, target, Path(name) / "dataset.log")


def _recording(batches: dict[str, list[wire.Transitions]], target: float, file: Path
               ) -> tuple[Recording | None, int, int]:
    """(the Recording, cart rows stored, cart rows dropped) from each cart actor's batches."""
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("pos", "vel", "voltage", "action", "cost", "next_pos",
                                                             "next_vel", "next_voltage", "failed", "episode", "step",
                                                             "session")}
    total = dropped = 0
    for session, actor in enumerate(sorted(batches)):
        arrays = {name: np.concatenate([b.arrays[name] for b in batches[actor]]) for name in
                  ("episode", "step", "state", "action", "cost", "next_state", "end", "period_ms")}
        total += len(arrays["action"])
        order = np.lexsort((arrays["step"], arrays["episode"]))
        arrays = {name: value[order] for name, value in arrays.items()}
        keys = arrays["episode"] * (1 << 20) + arrays["step"]
        first = np.r_[True, keys[1:] != keys[:-1]]  # each (episode, step) once
        arrays = {name: value[first] for name, value in arrays.items()}
        keep = _continuous(arrays)
        dropped += int(len(keep) - keep.sum()) + int((~first).sum())
        arrays = {name: value[keep] for name, value in arrays.items()}
        if not len(arrays["action"]):
            continue
        _, renumbered = np.unique(arrays["episode"], return_inverse=True)
        state, nxt = arrays["state"], arrays["next_state"]
        for name, value in (("pos", state[:, 0] + target), ("vel", state[:, 1]), ("voltage", state[:, 2]),
                            ("action", arrays["action"].astype(np.int8)), ("cost", arrays["cost"]),
                            ("next_pos", nxt[:, 0] + target), ("next_vel", nxt[:, 1]), ("next_voltage", nxt[:, 2]),
                            ("failed", arrays["end"] == FORBIDDEN), ("episode", renumbered.astype(np.int32)),
                            ("step", arrays["step"].astype(np.int32)),
                            ("session", np.full(len(renumbered), session, dtype=np.int16))):
            columns[name].append(value)
    if not columns["pos"]:
        return None, total, dropped
    run = file.parent.parent.name if file.parent.name == "learner" else file.parent.name
    sources = tuple(f"{run}/{actor}" for actor in sorted(batches))
    return Recording(**{k: np.concatenate(v) for k, v in columns.items()}, sources=sources), total, dropped


def _continuous(arrays: dict[str, np.ndarray]) -> np.ndarray:
    """Rows of runs of consecutive steps from each episode's step 0, up to the first break."""
    episode, step = arrays["episode"], arrays["step"]
    new = np.r_[True, episode[1:] != episode[:-1]]
    follows = np.r_[False, (step[1:] == step[:-1] + 1)
                    & np.isclose(arrays["state"][1:, 0], arrays["next_state"][:-1, 0], atol=1e-9)]
    follows &= np.r_[False, arrays["period_ms"][1:] <= SKIPPED_FRAME_MS]
    good = np.where(new, step == 0, follows)
    bad = (~good).astype(np.int64)
    so_far = np.cumsum(bad)
    starts = np.flatnonzero(new)
    before = (so_far - bad)[starts]  # breaks counted before each episode's first row
    return so_far - before[np.cumsum(new) - 1] == 0
