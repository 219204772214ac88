"""Durable files shared by actors and the learner: an append-only log of checksummed records,
and atomic replacement of a whole file.

A record log starts with ``MAGIC``; each record is ``u32 length, u32 crc32, payload`` (little
endian). Opening a log scans it: a record cut short or failing its checksum ends the valid
part, everything from there on is cut off with a warning that says how much, and nothing past
a bad record is ever read. A log is written by one process at a time (an exclusive lock).
"""

from __future__ import annotations

import fcntl
import logging
import os
import struct
import threading
import zlib
from pathlib import Path
from typing import Iterator

log = logging.getLogger(__name__)

MAGIC = b"DCMRLOG1"
_HEADER = struct.Struct("<II")
MAX_RECORD = 64 << 20


class LogCorruptError(RuntimeError):
    """A file that is not a record log at all (wrong magic): refused, never overwritten."""


class LogLockedError(RuntimeError):
    """Another process holds the log open for writing."""


class RecordLog:
    """One append-only record file; ``records()`` yields what the scan found valid."""

    def __init__(self, path: str | os.PathLike, *, read_only: bool = False):
        self.path = Path(path)
        self.read_only = read_only
        if not self.path.exists():
            if read_only:
                raise FileNotFoundError(f"{self.path}: no such record log")
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "xb") as created:
                created.write(MAGIC)
                created.flush()
                os.fsync(created.fileno())
        self._file = open(self.path, "rb" if read_only else "r+b")
        if not read_only:
            try:
                fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                self._file.close()
                raise LogLockedError(f"{self.path}: in use by another process") from None
        self._offsets: list[tuple[int, int]] = []
        self.cut_bytes = 0
        """Bytes cut off the end at open (a torn or corrupt tail)."""
        self._scan()

    def _scan(self) -> None:
        f = self._file
        f.seek(0)
        if f.read(len(MAGIC)) != MAGIC:
            self._file.close()
            raise LogCorruptError(f"{self.path}: not a record log (bad magic); refusing to touch it")
        size = os.fstat(f.fileno()).st_size
        offset = len(MAGIC)
        problem = ""
        while offset < size:
            head = f.read(_HEADER.size)
            if len(head) < _HEADER.size:
                problem = "a record header cut short"
                break
            length, crc = _HEADER.unpack(head)
            if length > MAX_RECORD or offset + _HEADER.size + length > size:
                problem = "a record cut short"
                break
            payload = f.read(length)
            if zlib.crc32(payload) != crc:
                problem = "a record failing its checksum"
                break
            self._offsets.append((offset + _HEADER.size, length))
            offset += _HEADER.size + length
        self.end = offset
        if offset < size and not self.read_only:  # a reader leaves a tail being written to ``follow``
            self.cut_bytes = size - offset
            log.warning("%s: %s at byte %d; cutting off the last %d bytes (%d whole records kept)",
                        self.path, problem, offset, self.cut_bytes, len(self._offsets))
            f.truncate(offset)
            os.fsync(f.fileno())
        f.seek(self.end)

    def follow(self, max_records: int | None = None) -> list[bytes]:
        """Records another process appended since the last call (read-only logs): a record still
        being written, cut short or not yet matching its checksum, is left for the next call."""
        size = os.fstat(self._file.fileno()).st_size
        found: list[bytes] = []
        while self.end + _HEADER.size <= size and (max_records is None or len(found) < max_records):
            length, crc = _HEADER.unpack(os.pread(self._file.fileno(), _HEADER.size, self.end))
            start = self.end + _HEADER.size
            if length > MAX_RECORD or start + length > size:
                break
            payload = os.pread(self._file.fileno(), length, start)
            if zlib.crc32(payload) != crc:
                break
            self._offsets.append((start, length))
            self.end = start + length
            found.append(payload)
        return found

    def __len__(self) -> int:
        return len(self._offsets)

    def index(self) -> list[tuple[int, int]]:
        """(offset, length) of every valid record's payload, in order."""
        return list(self._offsets)

    def records(self) -> Iterator[bytes]:
        """Every valid record, in order."""
        for offset, length in list(self._offsets):
            yield self.read_at(offset, length)

    def read_at(self, offset: int, length: int) -> bytes:
        data = os.pread(self._file.fileno(), length, offset)
        if len(data) != length:
            raise LogCorruptError(f"{self.path}: record at {offset} is gone")
        return data

    def append(self, payload: bytes) -> tuple[int, int]:
        """Write one record (not yet synced); returns (offset, length) of its payload."""
        if self.read_only:
            raise PermissionError(f"{self.path}: opened read-only")
        if len(payload) > MAX_RECORD:
            raise ValueError(f"record of {len(payload)} bytes exceeds {MAX_RECORD}")
        data = _HEADER.pack(len(payload), zlib.crc32(payload)) + payload
        os.pwrite(self._file.fileno(), data, self.end)
        where = (self.end + _HEADER.size, len(payload))
        self._offsets.append(where)
        self.end += len(data)
        return where

    def sync(self) -> None:
        """Make every appended record durable (fdatasync: the data and the file's new length)."""
        if not self.read_only and not self._file.closed:
            os.fdatasync(self._file.fileno())

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self) -> "RecordLog":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def atomic_write(path: str | os.PathLike, data: bytes) -> None:
    """Replace ``path`` with ``data`` so that a crash leaves the old file or the new, never a mix:
    write a temporary file beside it, fsync it, rename it over, fsync the directory."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")  # unique per writer
    with open(temporary, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(temporary, path)
    directory = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(directory)
    finally:
        os.close(directory)
