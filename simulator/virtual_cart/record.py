"""What the virtual cart did, as JSON-line records, plus the timing figures read from them.

Every record has ``event`` and ``t_ns`` (time.perf_counter_ns(), which is CLOCK_MONOTONIC on
Linux, so another process on the same machine can compare its own times with these):

- ``start``: port, seed, plant parameter file, effects switched off, fault plan
- ``status``: one per loop top; ``loop``, ``counts`` (the encoder, before the int16 wrap),
  ``error`` (code or null), ``reply_ms`` (the figure byte 3 reports), ``voltage`` applied from
  this loop top, ``bytes`` actually sent (hex), ``position_rev`` (the plant's true position)
- ``command``: a byte consumed; ``t_ns`` its arrival (stamped as it was read, on a thread of its
  own: ``simulator.virtual_cart.arrivals``), ``loop``, ``byte``, ``reply_ms`` (arrival minus that
  loop's status send), ``elapsed_ms`` (the integer ms the firmware counts), ``discarded`` (it
  answered a status the device had timed out on), ``taken_ms`` (arrival to the device loop taking
  it: the device's own delay, not the PC's)
- ``timeout``: no command within 50 ms of a status; the motor was stopped
- ``fault``: ``kind`` = drop | corrupt | stall | unplug | overflow, with its details
- ``end``: ``reason`` = duration | stopped | unplugged | error
"""

from __future__ import annotations

import json
import os
import threading
import time
from typing import Any, Iterable, TextIO

import numpy as np

from protocol.telemetry import percentiles


class Recorder:
    """Keeps records in memory (optional) and writes them as JSON lines (optional).

    The device loop only appends lines to a list; a writer thread puts them in the file every
    ``flush_s``, so that a file system busy with someone else's writes never stalls the loop."""

    def __init__(self, path: str | os.PathLike | None = None, keep: bool = True, flush_s: float = 0.2) -> None:
        self.records: list[dict[str, Any]] = []
        self._keep = keep
        self._file: TextIO | None = None
        self._lines: list[str] = []
        self._stop = threading.Event()
        self._writer: threading.Thread | None = None
        if path is not None:
            try:
                self._file = open(path, "w", encoding="utf-8")
            except OSError as error:
                raise ValueError(f"--record {path}: cannot write ({error})") from error
            self._writer = threading.Thread(target=self._write_loop, args=(flush_s,), name="recorder", daemon=True)
            self._writer.start()

    def add(self, event: str, t_ns: int | None = None, **fields: Any) -> dict[str, Any]:
        record = {"event": event, "t_ns": time.perf_counter_ns() if t_ns is None else int(t_ns), **fields}
        if self._keep:
            self.records.append(record)
        if self._file is not None:
            self._lines.append(json.dumps(record, separators=(",", ":")))
        return record

    def _write_loop(self, flush_s: float) -> None:
        while not self._stop.wait(flush_s):
            self._flush()

    def _flush(self) -> None:
        lines, self._lines = self._lines, []  # one atomic swap: the loop appends to the new list
        if lines and self._file is not None:
            self._file.write("\n".join(lines) + "\n")
            self._file.flush()

    def close(self) -> None:
        if self._file is not None:
            self._stop.set()
            if self._writer is not None and self._writer is not threading.current_thread():
                self._writer.join(timeout=5)
            self._flush()
            self._file.close()
            self._file = None


def read_records(path: str | os.PathLike) -> list[dict[str, Any]]:
    """Load a --record file (a truncated last line, from a killed device, is skipped)."""
    records = []
    with open(path, encoding="utf-8") as file:
        for line in file:
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return records


def of_kind(records: Iterable[dict[str, Any]], event: str) -> list[dict[str, Any]]:
    return [record for record in records if record["event"] == event]


def status_periods_ms(records: Iterable[dict[str, Any]]) -> np.ndarray:
    """Intervals between consecutive status sends, ms."""
    sends = np.array([record["t_ns"] for record in of_kind(records, "status")], dtype=np.int64)
    return np.diff(sends) / 1e6


def reply_times_ms(records: Iterable[dict[str, Any]]) -> np.ndarray:
    """For each command the device consumed on time: arrival minus its status's send, ms."""
    return np.array([record["reply_ms"] for record in of_kind(records, "command") if not record["discarded"]])


def reply_counts(records: Iterable[dict[str, Any]]) -> dict[str, int]:
    """``replies``: commands the device took in time; ``discarded``: bytes it took after timing out
    (each answers a status from before the timeout, so it is no reply); ``late``: its timeouts."""
    commands = of_kind(records, "command")
    discarded = sum(1 for record in commands if record["discarded"])
    return {"replies": len(commands) - discarded, "discarded": discarded, "late": len(of_kind(records, "timeout"))}


def summary_ms(values: np.ndarray) -> dict[str, float | int | None]:
    """p50/p99/max (and the count) of a set of times in ms."""
    figures = percentiles(values)
    return {"n": int(np.size(values)), **{k: (round(figures[k], 3) if figures else None) for k in ("p50", "p99", "max")}}
