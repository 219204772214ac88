"""Bad input to the learning and simulating commands, as a new user would give it.

Each case runs the ``dcmotor`` entry point in this process (a traceback would fail the test) and
asserts the three promises: exit status 2, one line on stderr naming the option, file or field,
and no work done (no output folder left behind). The system's commands (learner, actor,
sim-actor, router, up, keys) are covered the same way, as processes, in ``test_system_cli.py``.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.cli import main as dcmotor
from protocol.golfcart import TRANSITION_FIELDS
from protocol.policy_file import save_policy

ROOT = Path(__file__).resolve().parents[2]


def session(path: Path, drop: str | None = None, nan: str | None = None) -> Path:
    """A small, well-formed golf-cart archive, minus the array ``drop`` or with NaN in ``nan``."""
    rows = 120
    arrays = {name: (np.zeros(rows, bool) if kind == "b" else np.repeat(np.arange(6), 20) if name == "episode"
                     else np.tile(np.arange(20), 6) if name == "step" else np.zeros(rows, int) if kind == "i"
                     else np.linspace(-0.2, 0.2, rows))
              for name, kind in TRANSITION_FIELDS.items() if name != drop}
    if nan:
        arrays[nan][5] = np.nan
    np.savez(path, **arrays)
    return path


@pytest.fixture
def files(tmp_path) -> dict[str, Path]:
    """One of each kind of bad file, by name."""
    text_npz = tmp_path / "notes.npz"
    text_npz.write_text("these are my notes, not an archive\n")
    binary = tmp_path / "policy.bin"
    binary.write_bytes(bytes(range(256)) * 4)
    not_json = tmp_path / "policy.json"
    not_json.write_text("{ layers: oops")
    wrong_policy = tmp_path / "wrong-policy.json"
    wrong_policy.write_text(json.dumps({"layers": "none"}))
    params_text = tmp_path / "params.json"
    params_text.write_text("[1, 2, 3]")
    empty = tmp_path / "empty.npz"
    empty.write_bytes(b"")
    model_elsewhere = tmp_path / "model-elsewhere.json"   # a policy whose own model is named outside its folder
    save_policy(model_elsewhere, [(np.zeros((5, 4)), np.zeros(4)), (np.zeros((4, 1)), np.zeros(1))], [1.0] * 4,
                meta={"own_model": "../own_model.npz", "settings": {"lookahead": 3, "value_transform": "log"}},
                features=("pos", "vel", "voltage", "pending"))
    return {"text_npz": text_npz, "binary": binary, "not_json": not_json, "wrong_policy": wrong_policy,
            "params": params_text, "empty": empty, "dir": tmp_path, "model_elsewhere": model_elsewhere,
            "no_cost": session(tmp_path / "no-cost.npz", drop="cost"),
            "nan": session(tmp_path / "nan.npz", nan="next_pos"),
            "good": session(tmp_path / "good.npz")}


CASES = [
    # dcmotor train
    (("train", "--data", "/nonexistent/session.npz"), "/nonexistent/session.npz"),
    (("train", "--data", "{text_npz}"), "not an .npz archive"),
    (("train", "--data", "{empty}"), "{empty}"),
    (("train", "--data", "{no_cost}"), "cost"),
    (("train", "--data", "{nan}"), "next_pos"),
    (("train", "--sim", "physics", "--params", "{params}"), "{params}"),
    (("train", "--sim", "physics", "--params", "/nonexistent/params.json"), "/nonexistent/params.json"),
    (("train", "--sim", "physics", "--data", "{good}"), "--data"),
    (("train", "--sim", "knn", "--params", "{params}"), "--params"),
    (("train", "--seed", "-1"), "--seed"),
    (("train", "--threads", "0"), "--threads"),
    (("train", "--episodes", "2.5"), "--episodes"),
    (("train", "--set", "gamma=abc"), "gamma"),
    (("train", "--set", "gamma=True"), "gamma"),
    (("train", "--set", "parameters=91.0"), "parameters"),
    (("train", "--set", "seed=1.5"), "seed"),
    (("train", "--set", "input_scale=1"), "input_scale"),
    (("train", "--set", "nonsense=1"), "nonsense"),
    (("train", "--preset", "best"), "--preset"),
    (("train", "--sim", "physics", "--out", "/proc/nope"), "--out /proc/nope"),
    # dcmotor evaluate
    (("evaluate", "/nonexistent/policy.json"), "/nonexistent/policy.json"),
    (("evaluate", "{binary}"), "{binary}"),
    (("evaluate", "{not_json}"), "{not_json}"),
    (("evaluate", "{wrong_policy}"), "format"),
    (("evaluate", "{dir}"), "{dir}"),
    (("evaluate", "{model_elsewhere}"), "own_model"),
    # dcmotor reproduce
    (("reproduce", "--seeds", "0"), "--seeds"),
    (("reproduce", "--workers", "0"), "--workers"),
    (("reproduce", "--data", "{text_npz}"), "not an .npz archive"),
    (("reproduce", "--data", "{good}", "--out", "/proc/nope"), "/proc/nope"),
    # dcmotor reference
    (("reference", "nonsense"), "nonsense"),
    (("reference", "pid", "--sim", "physics", "--params", "{params}"), "{params}"),
    (("reference", "oracle", "--data", "{no_cost}"), "cost"),
    # dcmotor identify
    (("identify", "{text_npz}"), "not an .npz archive"),
    (("identify", "{nan}"), "next_pos"),
    (("identify", "{good}", "--effects", "warp_drive"), "warp_drive"),
    (("identify", "{good}", "--out", "/proc/nope/params.json"), "/proc/nope"),
    # dcmotor virtual-cart
    (("virtual-cart", "--params", "{params}"), "{params}"),
    (("virtual-cart", "--drop-rate", "2"), "--drop-rate"),
    (("virtual-cart", "--record", "/proc/nope/cart.jsonl"), "/proc/nope"),
    # dcmotor gap
    (("gap", "--real", "{no_cost}"), "cost"),
    (("gap", "--real", "{text_npz}"), "{text_npz}"),
    (("gap", "--real", "{good}", "--sim", "physics", "--base", "warp_drive"), "warp_drive"),
    (("gap", "--real", "{good}", "--seed", "-1"), "--seed"),
]


@pytest.mark.parametrize("args, words", CASES, ids=[" ".join(a) for a, _ in CASES])
def test_bad_input_gets_one_line_naming_it_and_exit_2(args, words, files, tmp_path, capsys):
    fill = {f"{{{name}}}": str(path) for name, path in files.items()}
    args = [fill.get(a, a) for a in args]
    words = fill.get(words, words)
    out = tmp_path / "run-out"
    if "--out" not in args and args[0] in ("train", "reproduce", "gap"):
        args += ["--out", str(out)]
    with pytest.raises(SystemExit) as stopped:
        status = dcmotor(args)
        raise SystemExit(status)
    err = capsys.readouterr().err
    assert stopped.value.code == 2, err
    lines = [line for line in err.splitlines() if line.strip() and not line.startswith("WARNING")]
    assert len(lines) == 1, err
    assert words in lines[0], err
    assert lines[0].startswith(f"dcmotor {args[0]}"), err
    assert not out.exists(), "a refused input must not leave an output folder behind"
