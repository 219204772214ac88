"""Reading recorded golf-cart sessions (.npz archives of real transitions).

The format is the one in ``../shared/data/golfcart/README.md``: one row per transition with
``episode, step, pos, vel, voltage, action, cost, next_pos, next_vel, next_voltage, failed``.
Archives are opened with ``allow_pickle=False``; every problem is reported with the file and
the field it concerns, and nothing is ever written back.
"""

from __future__ import annotations

import os
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

DEFAULT_DATA_DIR = Path(__file__).resolve().parent.parent.parent / "shared" / "data" / "golfcart"
"""Where the shared recordings sit beside a checkout (``../shared/data/golfcart``)."""

TRANSITION_FIELDS = {
    "episode": "i", "step": "i", "pos": "f", "vel": "f", "voltage": "f", "action": "i",
    "cost": "f", "next_pos": "f", "next_vel": "f", "next_voltage": "f", "failed": "b",
}
"""Per-transition arrays and the dtype kind each must have (i integer, f float, b bool)."""


class DataError(ValueError):
    """A golf-cart archive is missing, unreadable or malformed; the message names file and field."""


@dataclass(frozen=True)
class Recording:
    """Real transitions from one or more sessions, as flat float64/int arrays."""

    pos: np.ndarray
    vel: np.ndarray
    voltage: np.ndarray
    action: np.ndarray
    cost: np.ndarray
    next_pos: np.ndarray
    next_vel: np.ndarray
    next_voltage: np.ndarray
    failed: np.ndarray
    episode: np.ndarray
    step: np.ndarray
    session: np.ndarray
    """Index into ``sources`` of the file each row came from."""
    sources: tuple[str, ...]

    def __len__(self) -> int:
        return len(self.pos)

    @property
    def states(self) -> np.ndarray:
        """(n, 3) array of (pos, vel, voltage)."""
        return np.stack([self.pos, self.vel, self.voltage], axis=1)

    @property
    def next_states(self) -> np.ndarray:
        """(n, 3) array of (next_pos, next_vel, next_voltage)."""
        return np.stack([self.next_pos, self.next_vel, self.next_voltage], axis=1)

    def episode_starts(self) -> np.ndarray:
        """Row indices where a new episode (or a new session) begins."""
        new = np.ones(len(self), dtype=bool)
        new[1:] = (self.episode[1:] != self.episode[:-1]) | (self.session[1:] != self.session[:-1])
        return np.flatnonzero(new)

    def select(self, mask: np.ndarray) -> "Recording":
        """The rows where mask is true (sources kept as they are)."""
        fields = {name: getattr(self, name)[mask] for name in _ROW_FIELDS}
        return Recording(**fields, sources=self.sources)


_ROW_FIELDS = ("pos", "vel", "voltage", "action", "cost", "next_pos", "next_vel", "next_voltage",
               "failed", "episode", "step", "session")


def session_files(data: str | os.PathLike | Sequence[str | os.PathLike] | None = None) -> list[Path]:
    """The .npz files named by ``data``: a directory (all its .npz, sorted), one file, or a list."""
    if data is None:
        data = DEFAULT_DATA_DIR
    if isinstance(data, (str, os.PathLike)):
        data = [data]
    files: list[Path] = []
    for item in data:
        path = Path(item)
        if path.is_dir():
            found = sorted(path.glob("*.npz"))
            if not found:
                raise DataError(f"{path}: directory holds no .npz golf-cart sessions")
            files.extend(found)
        elif path.exists():
            files.append(path)
        else:
            raise DataError(f"{path}: no such golf-cart session file or directory")
    return files


def load_session(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """The validated per-transition arrays of one archive."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"{path}: no such golf-cart session file")
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a golf-cart session file")
    _check_is_npz(path)
    try:
        archive = np.load(path, allow_pickle=False)
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as error:
        raise DataError(f"{path}: not a readable .npz archive ({error})") from error
    with archive:
        missing = [name for name in TRANSITION_FIELDS if name not in archive.files]
        if missing:
            raise DataError(f"{path}: missing array(s) {', '.join(missing)}")
        arrays = {}
        for name, kind in TRANSITION_FIELDS.items():
            try:
                value = archive[name]
            except ValueError as error:
                if "pickle" in str(error):  # an object array needs pickle: refuse it
                    raise DataError(f"{path}: field '{name}' holds Python objects, which are never unpickled") from error
                raise DataError(f"{path}: field '{name}' is not a readable .npy array ({error})") from error
            except (OSError, zipfile.BadZipFile, EOFError) as error:
                raise DataError(f"{path}: field '{name}' cannot be read: the archive is damaged ({error})") from error
            if value.ndim != 1:
                raise DataError(f"{path}: field '{name}' must be one-dimensional, has shape {value.shape}")
            if value.dtype.kind not in _ACCEPTED_KINDS[kind]:
                raise DataError(f"{path}: field '{name}' has dtype {value.dtype}, expected {_KIND_NAMES[kind]}")
            arrays[name] = value
    lengths = {name: len(value) for name, value in arrays.items()}
    if len(set(lengths.values())) != 1:
        raise DataError(f"{path}: arrays differ in length: {lengths}")
    if lengths["pos"] == 0:
        raise DataError(f"{path}: holds no transitions")
    for name, kind in TRANSITION_FIELDS.items():
        if kind == "f" and not np.all(np.isfinite(arrays[name])):
            raise DataError(f"{path}: field '{name}' holds non-finite values")
    bad_action = ~np.isin(arrays["action"], (0, 1))
    if bad_action.any():
        raise DataError(f"{path}: field 'action' must be 0 or 1, row {int(np.argmax(bad_action))} "
                        f"holds {arrays['action'][bad_action][0]}")
    return arrays


def _check_is_npz(path: Path) -> None:
    """Refuse, by what it is, a file that is not a zip of .npy arrays; numpy would report a text
    file as "pickled data" and hand back a lone .npy array as if it were an archive."""
    try:
        with path.open("rb") as handle:
            head = handle.read(8)
        is_zip = zipfile.is_zipfile(path)
    except OSError as error:
        raise DataError(f"{path}: cannot be read ({error.strerror or error})") from error
    if is_zip:
        return
    if not head:
        raise DataError(f"{path}: is empty, not an .npz archive")
    if head.startswith(b"\x93NUMPY"):
        raise DataError(f"{path}: is a single .npy array, not an .npz archive of a session's arrays")
    raise DataError(f"{path}: not an .npz archive (a zip of .npy arrays); it begins {head!r}")


_ACCEPTED_KINDS = {"i": "iu", "f": "f", "b": "b"}
_KIND_NAMES = {"i": "an integer type", "f": "a float type", "b": "bool"}


def load_transitions(data: str | os.PathLike | Iterable[str | os.PathLike] | None = None) -> Recording:
    """All transitions of the sessions named by ``data`` (see ``session_files``), concatenated."""
    files = session_files(data if data is None or isinstance(data, (str, os.PathLike)) else list(data))
    per_file = [load_session(path) for path in files]
    columns = {}
    for name in _ROW_FIELDS[:-1]:
        dtype = {"action": np.int8, "failed": bool, "episode": np.int32, "step": np.int32}.get(name, np.float64)
        columns[name] = np.concatenate([arrays[name].astype(dtype) for arrays in per_file])
    columns["session"] = np.concatenate([np.full(len(arrays["pos"]), index, dtype=np.int16)
                                         for index, arrays in enumerate(per_file)])
    return Recording(**columns, sources=tuple(str(path) for path in files))
