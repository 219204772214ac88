"""The layers import only downward, with no exemptions (function-level imports count too).

| layer       | may import                  | what it is                                              |
|-------------|-----------------------------|---------------------------------------------------------|
| `protocol`  | nothing of the project      | the contract and the shared base every process needs    |
| `simulator` | protocol                    | the 1-NN model, the plant, evaluation, the gap, the virtual cart |
| `learner`   | protocol, simulator         | NFQ, the learner process, references, learning commands |
| `actor`     | protocol, simulator         | the control loop, its courier, the serial driver (sim actors step a simulator) |
| `deploy`    | everything                  | how the system is run: the `dcmotor` dispatcher, `up`, `router`, `keys`, `gap` |

Acme's rule follows from it: the actor and the learner meet only on the wire (`protocol`).
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PROJECT = ("protocol", "simulator", "learner", "actor", "deploy")
ALLOWED = {
    "protocol": set(),
    "simulator": {"protocol"},
    "learner": {"protocol", "simulator"},
    "actor": {"protocol", "simulator"},
    "deploy": {"protocol", "simulator", "learner", "actor"},
}


def imported_packages(path: Path) -> set[str]:
    """Top-level project packages a module imports anywhere (module level or inside functions)."""
    tree = ast.parse(path.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.level:
            raise AssertionError(f"{path}: relative import; the boundary check reads absolute ones")
        elif isinstance(node, ast.Call) and getattr(node.func, "attr", None) == "import_module" and node.args \
                and isinstance(node.args[0], ast.Constant) and isinstance(node.args[0].value, str):
            names.add(node.args[0].value.split(".")[0])
    return names & set(PROJECT)


@pytest.mark.parametrize("package", PROJECT)
def test_each_layer_imports_only_the_layers_below_it(package):
    offenders = {}
    for path in sorted((ROOT / package).rglob("*.py")):
        bad = imported_packages(path) - ALLOWED[package] - {package}
        if bad:
            offenders[str(path.relative_to(ROOT))] = sorted(bad)
    assert not offenders, offenders


def test_the_boundary_check_sees_an_import_inside_a_function(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("def f():\n    from learner.core.nfq import NFQ\n    return NFQ\n")
    assert imported_packages(module) == {"learner"}


def test_the_actor_process_needs_no_torch():
    code = ("import sys; import actor.commands.hardware, actor.commands.sim, actor.courier, actor.loop, actor.environments, protocol.wire; "
            "print('torch' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=60)
    assert result.stdout.strip() == "False", result.stderr
