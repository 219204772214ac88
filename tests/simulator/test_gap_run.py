"""``dcmotor gap --real RUN``: the cart's rows a learner stored are diagnosed against the sims' model of
that run, and a run that cannot be read, or holds too few rows, is named in one line, exit 2, nothing written."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from deploy.gap import main
from protocol import wire
from protocol.recordlog import RecordLog
from simulator.gap.collect import CollectSettings, collect
from simulator.plant import load_params
from tests.simulator.test_run_data import batches, one_session, store

ROOT = Path(__file__).resolve().parents[2]


def run_folder(folder: Path, episodes: int) -> Path:
    """A dcmotor up run's layout: the learner's dataset with a cart's rows and a sim actor's."""
    cart = collect(load_params(), "pd", CollectSettings(episodes=episodes, seed=11))
    sim = collect(load_params(), "random", CollectSettings(episodes=4, seed=12))
    groups = [batches(one_session(cart, s), f"cart-{s}", "real", "cart") for s in (0, 1)]
    store(folder / "learner", *groups, batches(sim, "sim-up-0", "sim", "physics"))
    return folder


def gap(args, capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    captured = capsys.readouterr()
    return code, captured.out, captured.err.strip()


def test_a_run_is_diagnosed_against_the_model_its_sims_used(tmp_path, capsys):
    run = run_folder(tmp_path / "up-1", episodes=20)
    out = tmp_path / "report"
    code, printed, err = gap(["--real", run, "--out", out, "--no-policy", "--fit-starts", "60",
                              "--fit-evaluations", "3"], capsys)
    assert code == 0, err
    report = json.loads((out / "report.json").read_text())
    assert report["run"]["cart_actors"] == ["cart-0", "cart-1"] and report["run"]["episodes"] == 20
    assert "physics plant" in report["run"]["simulator_under_test"]
    assert report["simulator"]["name"] == "physics plant golfcart_params.json"
    assert report["shrink"]["rollout_50"][0] > 0 and "cart's rows of a run" in (out / "report.md").read_text()
    assert "20 episodes" in printed


@pytest.mark.parametrize("make, words", [
    ("empty", "holds no stored rows"),
    ("schema", f"schema version 7, this build reads {wire.SCHEMA}"),
    ("torn", "a torn tail"),
    ("few", "too few rows to decide"),
])
def test_a_run_that_cannot_be_diagnosed_is_named_in_one_line_and_nothing_is_written(tmp_path, capsys, make, words):
    run = tmp_path / "up-2"
    if make == "empty":
        run.mkdir()
    elif make == "few":
        run_folder(run, episodes=4)
    else:
        run_folder(run, episodes=4)
        dataset = run / "learner" / "dataset.log"
        if make == "torn":
            with open(dataset, "ab") as handle:
                handle.write(b"\x10\x00\x00\x00")
        else:
            payload = bytearray(wire.encode(batches(collect(load_params(), "pd", CollectSettings(episodes=2, seed=1)),
                                                    "cart-0", "real", "cart")[0]))
            key = payload.find(b"\xa6schema")
            payload[key + 7] = 7
            log = RecordLog(dataset)
            log.append(bytes(payload))
            log.close()
    out = tmp_path / "never"
    code, _, err = gap(["--real", run, "--out", out, "--no-policy"], capsys)
    assert code == 2 and words in err and len(err.splitlines()) == 1, err
    assert str(run) in err and not out.exists()


@pytest.mark.slow
def test_a_short_dcmotor_up_run_is_read_and_called_too_short_to_decide(short_up_run, tmp_path):
    up, out = short_up_run
    assert up.returncode == 0, up.stderr[-2000:]
    run = next(p for p in out.iterdir() if p.name.startswith("up-"))
    result = subprocess.run([sys.executable, "-m", "deploy.cli", "gap", "--real", str(run), "--no-policy", "--out",
                             str(tmp_path / "gap")], capture_output=True, text=True, timeout=300, cwd=ROOT)
    lines = result.stderr.strip().splitlines()
    assert result.returncode == 2 and len(lines) == 1 and "too few rows to decide" in lines[0], result.stderr
    assert "rows of cart-0" not in lines[0] and "the cart's rows hold" in lines[0]
    assert not (tmp_path / "gap").exists()
