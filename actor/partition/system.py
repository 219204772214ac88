"""The system settings a partition changes, each with what undoes it (the standard library only:
the guard process imports this and nothing heavier).

| setting                   | where                                             | undone by                 |
|---------------------------|---------------------------------------------------|---------------------------|
| the unbound workqueue     | ``/sys/devices/virtual/workqueue/cpumask``        | writing the old mask back |
| a USB serial latency timer | ``/sys/bus/usb-serial/devices/ttyUSBn/latency_timer`` | writing the old value back |
| a cpuset                  | a cgroup of the cpuset controller (v1 or v2)      | moving its tasks out, removing it |
| the workqueue's threads   | ``kworker/u*`` at SCHED_FIFO ``KWORKER_PRIORITY`` | SCHED_OTHER again          |

A setting is put back only while it still holds what was written: should something else have
changed it since, it is left as it is (and ``undo`` says so).
"""

from __future__ import annotations

import errno
import os
from dataclasses import asdict, dataclass
from pathlib import Path

from actor.partition.cpus import format_list, from_mask, to_mask

WORKQUEUE_CPUMASK = Path("/sys/devices/virtual/workqueue/cpumask")
"""Where the kernel's unbound workqueues may run (every tty's received bytes pass through one)."""
USB_SERIAL = Path("/sys/bus/usb-serial/devices")


class Refused(Exception):
    """The machine refused a setting; the text says which and why."""


@dataclass(frozen=True)
class Change:
    """One setting changed: ``kind`` "write" (``path`` held ``original``, now ``value``),
    "cpuset" (the cgroup ``path`` was made; its tasks go back to ``original``, a cgroup folder) or
    "kworkers" (the unbound workqueue's threads at SCHED_FIFO priority ``value``; the guard raises
    the ones the kernel makes later too, ``raise_kworkers``)."""

    kind: str
    path: str
    original: str
    value: str
    mask: bool = False
    """The values are CPU masks (compared as sets)."""

    def as_dict(self) -> dict:
        return asdict(self)


def _why(error: OSError) -> str:
    if error.errno in (errno.EPERM, errno.EACCES, errno.EROFS):
        return "not permitted (needs root)"
    return os.strerror(error.errno) if error.errno else str(error)


def read(path: str | Path) -> str:
    return Path(path).read_text().strip()


def _same(a: str, b: str, mask: bool) -> bool:
    return from_mask(a) == from_mask(b) if mask else a.strip() == b.strip()


def plan_write(path: str | Path, value: str, mask: bool = False) -> Change | None:
    """The change writing ``value`` to ``path`` would make (None: it holds that already);
    Refused where it cannot be read."""
    try:
        original = read(path)
    except OSError as error:
        raise Refused(f"{path}: {_why(error)}") from None
    return None if _same(original, value, mask) else Change("write", str(path), original, value, mask)


def apply(change: Change) -> None:
    """Make the change; Refused (naming it) where the machine does not allow it."""
    if change.kind == "write":
        try:
            Path(change.path).write_text(change.value + "\n")
            now = read(change.path)
        except OSError as error:
            raise Refused(f"{change.path}: {_why(error)}") from None
        if not _same(now, change.value, change.mask):
            raise Refused(f"{change.path}: wrote {change.value}, it reads {now}")
    elif change.kind == "cpuset":
        _make_cpuset(Path(change.path), change.value)
    elif change.kind == "kworkers":
        raise_kworkers(int(change.value))
    else:
        raise ValueError(f"unknown change {change.kind!r}")


def undo(change: Change) -> str:
    """Put it back; says what was done (or why it was left)."""
    if change.kind == "write":
        try:
            now = read(change.path)
            if not _same(now, change.value, change.mask):
                return f"{change.path} left at {now} (changed by someone else since)"
            Path(change.path).write_text(change.original + "\n")
        except OSError as error:
            return f"{change.path}: could not restore {change.original}: {_why(error)}"
        return f"{change.path} back to {change.original}"
    if change.kind == "kworkers":
        return f"{lower_kworkers(int(change.value))} kworker/u* threads back to SCHED_OTHER"
    return _remove_cpuset(Path(change.path), Path(change.original))


# -- the unbound workqueue ------------------------------------------------------------------

def plan_workqueue(cpus: frozenset[int]) -> Change | None:
    return plan_write(WORKQUEUE_CPUMASK, to_mask(cpus), mask=True)


def workqueue_cpus() -> frozenset[int] | None:
    try:
        return from_mask(read(WORKQUEUE_CPUMASK))
    except (OSError, ValueError):
        return None


# -- the unbound workqueue's threads -----------------------------------------------------------

KWORKER_PRIORITY = 49
"""SCHED_FIFO priority of the ``kworker/u*`` threads: above all normal work, below the control loop (50).
At normal priority the thread that hands a status frame on waits its turn behind any busy process on
the control CPU (actor_timing, 2 minutes, as root: reply p99 1.07 ms with them normal, 0.45 with them raised)."""
KWORKER_WATCH_S = 0.2
"""How often the guard raises the kworker/u* threads the kernel made since (they start at normal priority)."""


def plan_kworkers(priority: int = KWORKER_PRIORITY) -> Change:
    return Change("kworkers", "kworker/u*", "SCHED_OTHER", str(priority))


def unbound_kworkers() -> list[int]:
    """Thread ids of the kernel's unbound workqueue workers (``kworker/u*``; each a process of its own)."""
    found = []
    for entry in os.scandir("/proc"):
        if entry.name.isdigit():
            try:
                with open(f"/proc/{entry.name}/comm") as comm:
                    if comm.read().startswith("kworker/u"):
                        found.append(int(entry.name))
            except OSError:
                continue  # it ended meanwhile
    return found


def raise_kworkers(priority: int) -> int:
    """Every kworker/u* thread at normal scheduling to SCHED_FIFO ``priority``; how many. Refused where
    that is not permitted."""
    raised = 0
    for tid in unbound_kworkers():
        try:
            if os.sched_getscheduler(tid) != os.SCHED_OTHER:
                continue
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            raised += 1
        except ProcessLookupError:
            continue
        except OSError as error:
            raise Refused(f"kworker/u* threads at SCHED_FIFO {priority}: {_why(error)}") from None
    return raised


def kworkers_at(priority: int) -> list[int]:
    """The kworker/u* threads at SCHED_FIFO ``priority``."""
    found = []
    for tid in unbound_kworkers():
        try:
            if os.sched_getscheduler(tid) == os.SCHED_FIFO and os.sched_getparam(tid).sched_priority == priority:
                found.append(tid)
        except OSError:
            continue  # it ended meanwhile
    return found


def lower_kworkers(priority: int) -> int:
    """The kworker/u* threads still at SCHED_FIFO ``priority`` (ours: others' are left) back to normal; how many."""
    lowered = 0
    for tid in kworkers_at(priority):
        try:
            os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
            lowered += 1
        except OSError:
            continue
    return lowered


# -- a USB serial adapter's latency timer ----------------------------------------------------

def latency_timer(port: str) -> Path | None:
    """The latency timer of the USB serial adapter behind ``port`` (an FTDI chip holds received
    bytes up to 16 ms by default), where there is one."""
    try:
        name = Path(os.path.realpath(port)).name
    except OSError:
        return None
    path = USB_SERIAL / name / "latency_timer"
    return path if path.exists() else None


# -- cpusets ----------------------------------------------------------------------------------

def cpuset_parent() -> tuple[Path, Path] | None:
    """Where this process's cpuset cgroups may be made, and the cgroup its tasks are in now (where
    leftover tasks go back): under its own cpuset (v1), or the root of the unified hierarchy (v2,
    with the cpuset controller enabled there); None where there is no cpuset controller."""
    try:
        mounts = Path("/proc/self/mounts").read_text().splitlines()
        groups = [line.split(":", 2) for line in Path("/proc/self/cgroup").read_text().splitlines()]
    except OSError:
        return None
    for line in mounts:
        fields = line.split()
        if len(fields) >= 4 and fields[2] == "cgroup" and "cpuset" in fields[3].split(","):
            own = next((g[2] for g in groups if len(g) == 3 and "cpuset" in g[1].split(",")), "/")
            here = Path(fields[1]) / own.lstrip("/")
            return here, here
    for line in mounts:
        fields = line.split()
        if len(fields) >= 3 and fields[2] == "cgroup2":
            root = Path(fields[1])
            own = next((g[2] for g in groups if len(g) == 3 and g[0] == "0"), "/")
            try:
                if "cpuset" in read(root / "cgroup.subtree_control").split():
                    return root, root / own.lstrip("/")
            except OSError:
                return None
    return None


def plan_cpuset(name: str, cpus: frozenset[int]) -> Change:
    """A cpuset cgroup ``name`` holding ``cpus``; Refused where there is no cpuset controller."""
    found = cpuset_parent()
    if found is None:
        raise Refused("no cpuset controller (cgroup v1 cpuset, or v2 with cpuset enabled at its root)")
    parent, own = found
    return Change("cpuset", str(parent / name), str(own), format_list(cpus))


def _make_cpuset(path: Path, cpus: str) -> None:
    try:
        path.mkdir()
        v1 = (path / "cpuset.mems").exists() and not (path / "cgroup.type").exists()
        if v1:  # v1 wants its memory nodes before it takes a task
            (path / "cpuset.mems").write_text(read(path.parent / "cpuset.mems") + "\n")
        (path / "cpuset.cpus").write_text(cpus + "\n")
    except OSError as error:
        try:
            path.rmdir()
        except OSError:
            pass
        raise Refused(f"cpuset {path}: {_why(error)}") from None


def join_cpuset(path: str | Path, pid: int) -> None:
    """Move every thread of process ``pid`` into the cpuset (its children follow it)."""
    try:
        (Path(path) / "cgroup.procs").write_text(f"{pid}\n")
    except ProcessLookupError:
        pass
    except OSError as error:
        if error.errno != errno.ESRCH:
            raise Refused(f"cpuset {path}: {_why(error)}") from None


def _remove_cpuset(path: Path, back_to: Path) -> str:
    if not path.exists():
        return f"cpuset {path.name} gone already"
    try:
        for pid in read(path / "cgroup.procs").split():
            try:
                (back_to / "cgroup.procs").write_text(f"{pid}\n")
            except OSError:
                pass  # it ended meanwhile
        path.rmdir()
    except OSError as error:
        return f"cpuset {path}: could not remove: {_why(error)}"
    return f"cpuset {path.name} removed"
