"""The CPU partition (``actor.partition``): the split, the system settings it makes and puts back
(also when the process that made them is killed), and what it says where the machine refuses.

Tests that change system settings need root and skip, saying so, elsewhere; each puts back what
it found, whatever happens. The non-root cases run as ``nobody`` (setpriv)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from actor.partition import CpuListError, Partition, choose, format_list, parse_list
from actor.partition.cpus import from_mask, online, to_mask
from actor.partition.system import KWORKER_PRIORITY, WORKQUEUE_CPUMASK, kworkers_at, unbound_kworkers

ROOT = Path(__file__).resolve().parents[2]
USABLE = frozenset(os.sched_getaffinity(0))
needs_two = pytest.mark.skipif(len(USABLE) < 2, reason="one usable CPU: nothing to split")


def _may_set_workqueue() -> bool:
    return os.geteuid() == 0 and WORKQUEUE_CPUMASK.exists() and os.access(WORKQUEUE_CPUMASK, os.W_OK)


needs_root = pytest.mark.skipif(not _may_set_workqueue(), reason="needs root and /sys/devices/virtual/workqueue/cpumask")


@pytest.fixture
def workqueue_elsewhere():
    """Skip where the workqueue is on the control CPU already (a partitioned machine, or a run of
    the system beside the test): there is nothing to set and put back."""
    if from_mask(WORKQUEUE_CPUMASK.read_text()) == choose("auto", USABLE).control:
        pytest.skip("the unbound workqueue is on the control CPU already (partitioned by someone else)")


@pytest.fixture
def workqueue_kept():
    """The workqueue's mask as it was, put back after the test whatever it did."""
    before = WORKQUEUE_CPUMASK.read_text().strip() if WORKQUEUE_CPUMASK.exists() else None
    yield before
    if before is not None and WORKQUEUE_CPUMASK.read_text().strip() != before:
        WORKQUEUE_CPUMASK.write_text(before + "\n")


def test_cpu_lists_and_masks_read_and_write_as_the_kernel_does():
    assert parse_list("0-2,5") == {0, 1, 2, 5}
    assert format_list({0, 1, 2, 5, 7, 8}) == "0-2,5,7-8"
    assert to_mask({0, 1}) == "3" and to_mask(set(range(40))) == "ff,ffffffff"
    assert from_mask("ff,ffffffff") == set(range(40)) and from_mask("00000003") == {0, 1}
    for bad in ("", "a", "3-1", "-1", "1,,2"):
        with pytest.raises(CpuListError):
            parse_list(bad)


def test_the_split_gives_the_loop_the_highest_cpu_and_says_why_where_there_is_none():
    two, four = frozenset({0, 1}), frozenset({0, 1, 2, 3})
    assert (choose("auto", two).control, choose("auto", two).rest) == ({1}, {0})
    assert (choose("2-3", four).control, choose("2-3", four).rest) == ({2, 3}, {0, 1})
    one = choose("auto", frozenset({0}))
    assert not one.split and "too few to partition" in one.why
    assert not choose("off", two).split and "off" in choose("off", two).why
    assert not choose("0-1", two).split and "no CPU for the rest" in choose("0-1", two).why
    missing = choose(str(max(online()) + 7), two)
    assert not missing.split and "does not exist here" in missing.why
    with pytest.raises(CpuListError):
        choose("x", two)


@needs_two
def test_processes_are_placed_and_this_one_put_back():
    with Partition("auto", who="test", system_settings=False) as partition:
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            partition.place(child.pid, "rest", "sleeper")
            partition.place_self("control", "this test")
            assert os.sched_getaffinity(child.pid) == partition.rest
            assert os.sched_getaffinity(0) == partition.control
            line = partition.line()
        finally:
            child.kill()
            child.wait()
    assert os.sched_getaffinity(0) == USABLE
    assert f"sleeper on CPU {format_list(partition.rest)}" in line and "this test on CPU" in line


@needs_two
@needs_root
def test_as_root_cpusets_are_made_and_removed_and_the_workqueue_stays_on_every_cpu(workqueue_kept):
    with Partition("auto", who="test") as partition:
        assert WORKQUEUE_CPUMASK.read_text().strip() == workqueue_kept  # its threads are raised instead
        assert set(partition.cpusets) == {"control", "rest"} and all(Path(p).is_dir() for p in partition.cpusets.values())
        child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
        try:
            partition.place(child.pid, "control", "sleeper")
            assert str(child.pid) in (Path(partition.cpusets["control"]) / "cgroup.procs").read_text().split()
            assert os.sched_getaffinity(child.pid) == partition.control
        finally:
            child.kill()
            child.wait()
        assert "the unbound workqueue" not in partition.line()
    assert WORKQUEUE_CPUMASK.read_text().strip() == workqueue_kept
    assert not any(Path(p).exists() for p in partition.cpusets.values())
    assert not raised_kworkers()


@needs_two
@needs_root
def test_where_its_threads_cannot_be_raised_the_workqueue_goes_to_the_control_cpu_and_back(
        monkeypatch, workqueue_kept, workqueue_elsewhere):
    """A machine that lets this process write the workqueue's mask but not raise kernel threads (a
    fault root cannot show: the refusal is made here); the guard, told of the refusal, raises nothing."""
    from actor.partition import system

    def refuse(priority):
        raise system.Refused("kworker/u* threads: not permitted (made up by the test)")

    monkeypatch.setattr(system, "raise_kworkers", refuse)
    with Partition("auto", who="test") as partition:
        assert from_mask(WORKQUEUE_CPUMASK.read_text()) == partition.control
        time.sleep(3 * system.KWORKER_WATCH_S)
        assert not raised_kworkers()
        line = partition.line()
    assert "set: the unbound workqueue (serial bytes) on CPU" in line and "could not: the workqueue's threads" in line
    assert WORKQUEUE_CPUMASK.read_text().strip() == workqueue_kept
    assert any("back to" in text for text in partition.restored)


@needs_two
@needs_root
def test_a_workqueue_the_deployment_confined_to_the_control_cpu_is_kept_and_its_threads_left_alone(
        workqueue_kept, workqueue_elsewhere):
    """deploy/realtime/partition.sh (or workqueue.unbound_cpus=) confined it: raised beside it, a tty's
    work would wait behind the long work items there at the same priority."""
    WORKQUEUE_CPUMASK.write_text(to_mask(choose("auto", USABLE).control) + "\n")
    with Partition("auto", who="test") as partition:
        assert not raised_kworkers()
        line = partition.line()
    assert "found so already: the unbound workqueue (serial bytes) on CPU" in line and "normal priority" in line, line
    assert from_mask(WORKQUEUE_CPUMASK.read_text()) == partition.control  # the deployment's setting, not ours to undo


def raised_kworkers() -> list[int]:
    """The kworker/u* threads at the partition's SCHED_FIFO priority."""
    return kworkers_at(KWORKER_PRIORITY)


@needs_two
@needs_root
def test_as_root_the_workqueues_threads_run_above_normal_work_new_ones_too_and_go_back(workqueue_kept):
    """A thread the kernel makes later starts at normal priority: one lowered by hand stands in for it."""
    assert not raised_kworkers(), "kworker/u* threads at the partition's priority before it began"
    with Partition("auto", who="test") as partition:
        raised = raised_kworkers()
        assert raised and set(raised) == set(unbound_kworkers()) - others_raised(), partition.line()
        os.sched_setscheduler(raised[0], os.SCHED_OTHER, os.sched_param(0))
        deadline = time.monotonic() + 3
        while raised[0] not in raised_kworkers() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert raised[0] in raised_kworkers()  # the guard raised it again
        assert "kworker/u*) at SCHED_FIFO 49, new ones as they come" in partition.line()
    assert not raised_kworkers() and any("kworker/u* threads back to SCHED_OTHER" in text for text in partition.restored)


def others_raised() -> set[int]:
    """kworker/u* threads someone else set to another policy (left as they are)."""
    return {tid for tid in unbound_kworkers() if os.sched_getscheduler(tid) != os.SCHED_OTHER
            and os.sched_getparam(tid).sched_priority != KWORKER_PRIORITY}


HOLDER = """
import sys, time
sys.path.insert(0, {root!r})
from actor.partition import Partition
partition = Partition("auto", who="holder").__enter__()
print(partition.line(), flush=True)
time.sleep(60)
"""


@needs_two
@needs_root
def test_the_settings_are_put_back_when_the_process_that_made_them_is_killed():
    holder = subprocess.Popen([sys.executable, "-c", HOLDER.format(root=str(ROOT))], stdout=subprocess.PIPE, text=True,
                              start_new_session=True)
    try:
        line = holder.stdout.readline()
        assert "set: the workqueue's threads (kworker/u*) at SCHED_FIFO 49" in line, line
        assert raised_kworkers()
        os.killpg(holder.pid, signal.SIGKILL)  # its whole process group: the guard is in a session of its own
        holder.wait()
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and any(Path("/sys/fs/cgroup/cpuset").glob(f"dcmotor-{holder.pid}-*")):
            time.sleep(0.05)
        assert not list(Path("/sys/fs/cgroup/cpuset").glob(f"dcmotor-{holder.pid}-*"))
        deadline = time.monotonic() + 5
        while raised_kworkers() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not raised_kworkers()
    finally:
        if holder.poll() is None:
            holder.kill()
            holder.wait()


AS_NOBODY = """
import os, sys
sys.path.insert(0, {root!r})
from actor.partition import Partition
with Partition("auto", who="nobody") as partition:
    partition.place_self("rest", "this process")
    partition.place(1, "rest", "init")
    print(partition.line())
    print(sorted(os.sched_getaffinity(0)))
assert not partition.restored, partition.restored
"""


SYSTEM_PYTHON = "/usr/bin/python3"
"""An interpreter that ``nobody`` may run (the partition needs only the standard library)."""


@needs_two
@pytest.mark.skipif(os.geteuid() != 0 or not shutil.which("setpriv") or not os.access(SYSTEM_PYTHON, os.X_OK),
                    reason="needs root to become nobody (setpriv), and /usr/bin/python3")
@pytest.mark.skipif(not all(os.stat(folder).st_mode & 0o005 == 0o005 for folder in [ROOT, *ROOT.parents]),
                    reason=f"nobody cannot read the checkout at {ROOT} (a folder above it is private, e.g. mktemp -d)")
def test_without_root_it_places_its_own_processes_and_says_what_it_could_not(workqueue_kept):
    result = subprocess.run(["setpriv", "--reuid=nobody", "--regid=nogroup", "--clear-groups", SYSTEM_PYTHON, "-c",
                             AS_NOBODY.format(root=str(ROOT))], capture_output=True, text=True, timeout=60, cwd="/")
    assert result.returncode == 0, result.stderr
    line, cpus = result.stdout.splitlines()
    assert "this process on CPU" in line
    assert "could not: the workqueue's threads (kworker/u*) at SCHED_FIFO 49 (as root" in line, line
    refused = "the unbound workqueue on CPU" in line and "cpumask: not permitted (needs root)" in line
    assert refused or "found so already: the unbound workqueue" in line, line  # (a run beside it may have set it)
    assert "placing the init: affinity of process 1" in line, line  # a process not its own: refused, said, not raised
    assert eval(cpus) == sorted(choose("auto", USABLE).rest)
    assert WORKQUEUE_CPUMASK.read_text().strip() == workqueue_kept
    assert "put back" not in result.stdout and not result.stderr  # nothing was changed: nothing to undo


def test_the_actor_runs_without_a_partition_it_cannot_have_and_says_why(tmp_path):
    """A CPU list that does not exist here: one line saying so, and the actor drives the cart."""
    from simulator.virtual_cart import VirtualCart

    missing = str(max(online()) + 7)
    with VirtualCart(seed=3) as cart:
        result = subprocess.run([sys.executable, "-m", "deploy.cli", "actor", "--port", cart.port, "--run", "nocpu",
                                 "--connect", "tcp/127.0.0.1:9", "--state-dir", str(tmp_path), "--seconds", "3",
                                 "--drain-seconds", "0.1", "--partition", missing],
                                capture_output=True, text=True, timeout=90, cwd=ROOT)
        commands = [r for r in cart.records if r["event"] == "command" and not r["discarded"]]
    assert result.returncode == 0, result.stderr[-2000:]
    line = next(entry for entry in result.stderr.splitlines() if "dcmotor actor: " in entry)
    assert "CPUs not partitioned" in line and f"CPU {missing} does not exist here" in line, line
    assert len(commands) > 50  # it drove the cart all the same
