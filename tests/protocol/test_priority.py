"""A niceness that holds against other sessions (``protocol.commandline.lower_priority``).

With autogroups the kernel shares the CPU between sessions first: a sim that leads its own
session (as ``dcmotor up`` starts every child) must set its session group's niceness, or its
niceness weighs nothing against the learner's session. A process in someone else's session (a
shell's) must leave that group alone.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from protocol.commandline import autogroup_nice

ROOT = Path(__file__).resolve().parents[2]
PROBE = ("import sys; sys.path.insert(0, {root!r}); from protocol.commandline import lower_priority; "
         "lower_priority(7); import os; from protocol.commandline import autogroup_nice; "
         "print(os.nice(0), autogroup_nice())")

in_no_autogroup = pytest.mark.skipif(autogroup_nice() is None, reason="this process is in no autogroup (none in this "
                                "kernel, switched off, or a container's task group): /proc/self/autogroup is empty")


def probe(new_session: bool) -> tuple[int, int]:
    done = subprocess.run([sys.executable, "-c", PROBE.format(root=str(ROOT))], capture_output=True, text=True,
                          timeout=60, start_new_session=new_session, check=True)
    nice, group_nice = done.stdout.split()
    return int(nice), int(group_nice)


@in_no_autogroup
def test_a_session_leader_lowers_its_session_groups_priority_too():
    own = group_nice()
    assert probe(new_session=True) == (min(os.nice(0) + 7, 19), 7)  # 19: the most niceness there is
    assert group_nice() == own  # ours untouched


@in_no_autogroup
def test_a_process_in_another_session_leaves_that_sessions_group_alone():
    own = group_nice()
    assert probe(new_session=False) == (min(os.nice(0) + 7, 19), own)
    assert group_nice() == own


def group_nice() -> int | None:
    """This test process's session group's niceness."""
    return autogroup_nice()


@pytest.mark.parametrize("text, nice", [("/autogroup-1787 nice 5\n", 5), ("", None)])
def test_an_empty_autogroup_file_means_no_group_to_set(tmp_path, text, nice):
    # A task in a container's cgroup reads an empty /proc/self/autogroup (CI did): no group, no error
    (tmp_path / "autogroup").write_text(text)
    assert autogroup_nice(tmp_path / "autogroup") == nice
