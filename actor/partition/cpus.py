"""CPU sets: the kernel's list form ("0-2,5"), its hex mask form ("3f" or "ff,ffffffff"), what
this process may use, and the split into a control core and the rest."""

from __future__ import annotations

import os
from dataclasses import dataclass


class CpuListError(ValueError):
    """A CPU list that is not written as the kernel writes one (``0-2,5``)."""


def parse_list(text: str) -> frozenset[int]:
    """``"0-2,5"`` -> {0, 1, 2, 5}; CpuListError naming what is wrong."""
    cpus: set[int] = set()
    for part in text.strip().split(","):
        part = part.strip()
        lo, dash, hi = part.partition("-")
        try:
            first, last = int(lo), int(hi) if dash else int(lo)
        except ValueError:
            raise CpuListError(f"{text!r} is not a CPU list (e.g. 1 or 2-3 or 0,2)") from None
        if first < 0 or last < first:
            raise CpuListError(f"{text!r} is not a CPU list: {part!r} is not a range of CPU numbers")
        cpus.update(range(first, last + 1))
    return frozenset(cpus)


def format_list(cpus: frozenset[int] | set[int]) -> str:
    """{0, 1, 2, 5} -> ``"0-2,5"``."""
    ordered, parts = sorted(cpus), []
    start = prev = None
    for cpu in ordered + [None]:
        if start is None:
            start = prev = cpu
        elif cpu is not None and cpu == prev + 1:
            prev = cpu
        else:
            parts.append(str(start) if start == prev else f"{start}-{prev}")
            start = prev = cpu
    return ",".join(parts)


def to_mask(cpus: frozenset[int] | set[int]) -> str:
    """The hex mask the kernel reads and writes in sysfs, 32-bit groups comma-separated."""
    value = sum(1 << cpu for cpu in cpus)
    groups = []
    while True:
        groups.append(value & 0xFFFFFFFF)
        value >>= 32
        if not value:
            break
    head, *rest = reversed(groups)
    return ",".join([f"{head:x}", *(f"{group:08x}" for group in rest)])


def from_mask(text: str) -> frozenset[int]:
    value = int(text.strip().replace(",", ""), 16)
    return frozenset(cpu for cpu in range(value.bit_length()) if value >> cpu & 1)


def online() -> frozenset[int]:
    """The CPUs the kernel has online (every CPU where /sys says nothing)."""
    try:
        with open("/sys/devices/system/cpu/online") as handle:
            return parse_list(handle.read())
    except (OSError, CpuListError):
        return frozenset(range(os.cpu_count() or 1))


def allowed() -> frozenset[int]:
    """The CPUs this process may run on (its affinity, within its cpuset)."""
    return frozenset(os.sched_getaffinity(0))


def describe(cpus: frozenset[int] | set[int]) -> str:
    return f"CPU{'s' if len(cpus) > 1 else ''} {format_list(cpus)}"


@dataclass(frozen=True)
class Split:
    """The control core(s) and the rest; ``control`` is empty where there is no split (and
    ``why`` says why)."""

    control: frozenset[int]
    rest: frozenset[int]
    why: str = ""

    @property
    def split(self) -> bool:
        return bool(self.control and self.rest)


def choose(request: str, usable: frozenset[int]) -> Split:
    """The split a request asks for, among the ``usable`` CPUs.

    ``auto``: the highest-numbered usable CPU for the control loop, the others for the rest (on
    2 cores, one each); ``off``: no split; a CPU list: those for the control loop. A list that
    names CPUs that do not exist or are not usable, or one that leaves nothing for the rest, and
    too few CPUs (1), give no split and say why (the system runs without it). CpuListError for
    a request that is not ``auto``, ``off`` or a CPU list.
    """
    request = request.strip()
    if request == "off":
        return Split(frozenset(), usable, "--partition off")
    if len(usable) < 2:
        return Split(frozenset(), usable, f"only {describe(usable)} to run on: too few to partition")
    if request == "auto":
        control = frozenset({max(usable)})
    else:
        control = parse_list(request)
        missing = control - usable
        if missing:
            where = "does not exist here" if missing - online() else "is not one this process may use"
            return Split(frozenset(), usable, f"--partition {request}: {describe(missing)} {where}, "
                                              f"usable: {describe(usable)}")
        if control == usable:
            return Split(frozenset(), usable, f"--partition {request}: that leaves no CPU for the rest")
    return Split(control, usable - control)
