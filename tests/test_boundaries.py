"""Acme's rule: the actor and the learner meet only on the wire.

Checked on the source: no module of actor/ imports learner/, no module of learner/ imports
actor/, and protocol/ (the contract) imports neither, except the launcher and the command
table, which start processes and so name both."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
LAUNCHERS = {"protocol/cli.py", "protocol/up.py"}


def imported_packages(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package, forbidden", [("actor", {"learner"}), ("learner", {"actor"}),
                                                ("protocol", {"actor", "learner"})])
def test_actor_and_learner_never_import_each_other(package, forbidden):
    offenders = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        relative = str(path.relative_to(ROOT))
        if relative in LAUNCHERS:
            continue
        bad = imported_packages(path) & forbidden
        if bad:
            offenders[relative] = sorted(bad)
    assert not offenders, offenders


def test_the_actor_process_needs_no_torch():
    import subprocess
    import sys

    code = ("import sys; import actor.cli, actor.courier, actor.loop, actor.environments, protocol.wire; "
            "print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.stdout.strip() == "False", result.stderr
