"""``Partition``: a core for the control loop, the others for everything else, and every system
setting put back at the end.

    with Partition("auto", who="dcmotor up") as partition:   # decides; as root: the workqueue, cpusets
        partition.place(cart.pid, "control", "virtual cart")
        partition.place(learner.pid, "rest", "learner")
        print(partition.line())                               # what it set and what it could not
    # the workqueue and the cpusets are back as they were; this process's affinity too

What it does, where permitted:

| what                                   | how                                     | needs          |
|----------------------------------------|-----------------------------------------|----------------|
| processes on the control core or the rest | affinity of every thread (``place``); children inherit it | nothing (own processes) |
| the same, kept from drifting            | a cpuset cgroup per side (v1, or v2 with cpuset enabled) | root |
| the threads of the kernel's unbound workqueue (``kworker/u*``: every tty's received bytes pass one) above normal work, new ones as they come | SCHED_FIFO 49 (``system.KWORKER_PRIORITY``), the guard re-applying it | root |
| where they cannot be raised: the unbound workqueue on the control core | ``/sys/devices/virtual/workqueue/cpumask`` | root |
| a USB serial adapter's latency timer at 1 ms | ``/sys/bus/usb-serial/devices/*/latency_timer`` | root |

What it could not do it says, with how to grant it, and the system runs without it. System
settings go through a guard process (``actor.partition.guard``) that is told each change before
it is made and undoes them at the end, or when this process dies however it dies.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Literal

from actor.partition import system
from actor.partition.cpus import CpuListError, Split, allowed, choose, describe, parse_list
from actor.partition.system import Change, Refused

Side = Literal["control", "rest"]
ROOT = Path(__file__).resolve().parents[2]

GRANT_ROOT = ("as root; or once, as root, deploy/realtime/partition.sh apply CPU (the dcmotor-partition unit), or boot "
              "with workqueue.unbound_cpus=CPU")


def check_request(text: str) -> str:
    """``auto``, ``off`` or a CPU list, as written; CpuListError (for a one-line exit 2) otherwise."""
    if text.strip() not in ("auto", "off"):
        parse_list(text)
    return text.strip()


def set_affinity(pid: int, cpus: frozenset[int]) -> None:
    """Every thread of process ``pid`` on ``cpus`` (threads it makes later inherit it); Refused
    where that is not permitted, nothing where the process has ended."""
    done: set[int] = set()
    while True:  # again until no new thread appeared meanwhile
        try:
            threads = {int(tid) for tid in os.listdir(f"/proc/{pid}/task")} - done
        except FileNotFoundError:
            return
        if not threads:
            return
        for tid in threads:
            try:
                os.sched_setaffinity(tid, cpus)
            except ProcessLookupError:
                pass
            except OSError as error:
                raise Refused(f"affinity of process {pid}: {os.strerror(error.errno)}") from None
        done |= threads


class Partition:
    """The split of the CPUs for one run of ``who`` (see the module doc); a context manager."""

    def __init__(self, request: str = "auto", *, who: str, system_settings: bool = True, port: str | None = None):
        self.request, self.who, self.system_settings, self.port = check_request(request), who, system_settings, port
        self.split = Split(frozenset(), allowed(), "not decided yet")
        self.done: list[str] = []
        """What was set, in words."""
        self.found: list[str] = []
        """What was so already (set by someone else: not put back)."""
        self.refused: list[str] = []
        """What could not be set, in words, with how to grant it."""
        self.restored: list[str] = []
        self.placed: dict[str, list[str]] = {"control": [], "rest": []}
        self.cpusets: dict[str, str] = {}
        self._guard: subprocess.Popen | None = None
        self._own_affinity: frozenset[int] | None = None

    # -- deciding and setting --------------------------------------------------------------

    def __enter__(self) -> "Partition":
        self.split = choose(self.request, allowed())
        if not self.split.split:
            return self
        if self.system_settings:
            # raised, the workqueue's threads win any CPU over normal work, so the workqueue stays on every
            # CPU: confined to the control CPU, a tty's work waits behind any long work item there (writeback)
            # at the same priority (actor_timing, 10 min: one reply 89 ms late, against none unconfined)
            if system.workqueue_cpus() == self.control:  # confined by the deployment: its choice is kept
                self.found.append(f"the unbound workqueue (serial bytes) on {describe(self.control)}, its threads "
                                  "left at normal priority (raised beside it they would wait behind its long work)")
            elif not self._kworkers():
                self._workqueue()
            self._cpusets()
        if self.port:
            self._latency_timer(self.port)
        return self

    @property
    def control(self) -> frozenset[int]:
        return self.split.control

    @property
    def rest(self) -> frozenset[int]:
        return self.split.rest

    def _workqueue(self) -> None:
        where = describe(self.control)
        try:
            change = system.plan_workqueue(self.control)
        except Refused as error:
            self.refused.append(f"the unbound workqueue: {error}")
            return
        if change is None:
            self.found.append(f"the unbound workqueue (serial bytes) on {where}")
        elif self._make(change, f"the unbound workqueue on {where} ({GRANT_ROOT.replace('CPU', _list(self.control))})"):
            self.done.append(f"the unbound workqueue (serial bytes) on {where}")

    def _kworkers(self) -> bool:
        change = system.plan_kworkers()
        what = f"the workqueue's threads (kworker/u*) at SCHED_FIFO {change.value}"
        if self._make(change, f"{what} (as root; or the dcmotor-kworkers unit)"):
            self.done.append(f"{what}, new ones as they come")
            return True
        return False

    def _cpusets(self) -> None:
        tag = f"dcmotor-{os.getpid()}"
        made = []
        for side, cpus in (("control", self.control), ("rest", self.rest)):
            try:
                change = system.plan_cpuset(f"{tag}-{side}", cpus)
            except Refused as error:
                self.refused.append(f"cpusets: {error}; affinity alone keeps the split")
                return
            if not self._make(change, "cpusets (root); affinity alone keeps the split"):
                return
            self.cpusets[side] = change.path
            made.append(Path(change.path).name)
        self.done.append(f"cpusets {' and '.join(made)}")

    def _latency_timer(self, port: str) -> None:
        path = system.latency_timer(port)
        if path is None:
            return
        try:
            change = system.plan_write(path, "1")
        except Refused as error:
            self.refused.append(f"the USB serial latency timer: {error}")
            return
        if change is None or self._make(change, f"the USB serial latency timer at 1 ms ({path}, as root)"):
            self.done.append("the USB serial latency timer at 1 ms")

    def _make(self, change: Change, what: str) -> bool:
        """Tell the guard, then make the change; False (and why, in ``refused``) where refused."""
        try:
            self._tell_guard(change)
            system.apply(change)
            return True
        except Refused as error:
            self.refused.append(f"{what}: {error}")
            try:
                self._tell_guard(change, "refused")
            except OSError:
                pass  # a guard gone finds the setting as it was, and leaves it
            return False
        except OSError as error:
            self.refused.append(f"{what}: the guard process could not be started ({error})")
            return False

    def _tell_guard(self, change: Change, what: str = "change") -> None:
        if self._guard is None:
            self._guard = subprocess.Popen([sys.executable, "-m", "actor.partition.guard"], stdin=subprocess.PIPE,
                                           stdout=subprocess.PIPE, text=True, cwd=ROOT, start_new_session=True)
            if self.rest:
                try:
                    set_affinity(self._guard.pid, self.rest)
                except Refused:
                    pass
        self._guard.stdin.write(json.dumps({what: change.as_dict()}) + "\n")
        self._guard.stdin.flush()

    # -- placing processes -----------------------------------------------------------------

    def place(self, pid: int, side: Side, name: str) -> None:
        """Process ``pid`` (and the children it starts from now on) on this side of the split;
        nothing where there is no split. A refusal is noted, never raised."""
        if not self.split.split:
            return
        cpus = self.control if side == "control" else self.rest
        try:
            if side in self.cpusets:
                system.join_cpuset(self.cpusets[side], pid)
            set_affinity(pid, cpus)
        except Refused as error:
            self.refused.append(f"placing the {name}: {error}")
            return
        if name not in self.placed[side]:
            self.placed[side].append(name)

    def place_self(self, side: Side, name: str) -> None:
        """This process on one side (put back at the end, which the cpuset's removal does not do)."""
        if self.split.split and self._own_affinity is None:
            self._own_affinity = allowed()
        self.place(os.getpid(), side, name)

    # -- saying it and putting it back -----------------------------------------------------

    def line(self) -> str:
        """One line: where what runs, what was set, what could not be (and how to grant it)."""
        parts = []
        if self.split.split:
            for side, cpus in (("control", self.control), ("rest", self.rest)):
                if self.placed[side]:
                    parts.append(f"{', '.join(self.placed[side])} on {describe(cpus)}")
        else:
            parts.append(f"CPUs not partitioned ({self.split.why}); the system runs without it")
        if self.done:
            parts.append("set: " + ", ".join(self.done) + " (put back at exit)")
        if self.found:
            parts.append("found so already: " + ", ".join(self.found))
        if self.refused:
            parts.append("could not: " + "; ".join(self.refused))
        return f"{self.who}: " + "; ".join(parts)

    def restore(self) -> list[str]:
        """Every setting back (idempotent); what was done, in words."""
        guard, self._guard = self._guard, None
        if guard is not None:
            self._undo(guard)
        if self._own_affinity is not None:  # after the cpusets are gone: they bound it
            try:
                set_affinity(os.getpid(), self._own_affinity)
            except Refused:
                pass
            self._own_affinity = None
        return self.restored

    def _undo(self, guard: subprocess.Popen) -> None:
        try:
            guard.stdin.write(json.dumps({"undo": True}) + "\n")
            guard.stdin.close()
            for line in guard.stdout:
                message = json.loads(line)
                if message.get("done"):
                    break
                self.restored.append(message["result"])
        except (OSError, ValueError) as error:
            self.restored.append(f"the guard: {error}")
        try:
            guard.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.restored.append("the guard did not finish within 10 s")

    def __exit__(self, *exc: object) -> None:
        self.restore()


def _list(cpus: frozenset[int]) -> str:
    return ",".join(str(cpu) for cpu in sorted(cpus))


__all__ = ["CpuListError", "Partition", "Refused", "check_request", "set_affinity"]
