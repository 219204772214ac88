"""The `dcmotor` command (train, evaluate, errors) and the policy files and evaluation behind it."""

from __future__ import annotations

import contextlib
import io
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from deploy import cli
from learner.core.network import ARCHITECTURES, init_weights, lane_weights
from protocol.policy_file import load_policy, save_policy
from simulator.evaluation import evaluate, fixed_starts

REPO = Path(__file__).resolve().parents[2]
DCMOTOR = REPO / ".venv" / "bin" / "dcmotor"
RUN_FILES = ("policy.json", "log.json", "summary.json", "training.png", "trajectories.png")
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def dcmotor(*args: str, cwd: Path, timeout: float = 120) -> subprocess.CompletedProcess:
    """Run the installed console script (or the module where the script is absent) as a real process."""
    command = [str(DCMOTOR)] if DCMOTOR.exists() else [sys.executable, "-m", "deploy.cli"]
    return subprocess.run(command + list(args), cwd=cwd, capture_output=True, text=True, timeout=timeout)


def json_lines(text: str) -> list[dict]:
    found = []
    for line in text.splitlines():
        if line.startswith("{"):
            found.append(json.loads(line))
    return found


# --- the command itself -----------------------------------------------------------------------------

def test_no_arguments_prints_the_commands(capsys):
    assert cli.main([]) == 0
    out = capsys.readouterr().out
    for name in cli.SUBCOMMANDS:
        assert name in out


def test_unknown_subcommand_returns_2_and_names_it(capsys):
    assert cli.main(["nosuchcommand"]) == 2
    err = capsys.readouterr().err
    assert "nosuchcommand" in err and "train" in err


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory) -> tuple[Path, str]:
    """`dcmotor train --episodes 3` in-process into a fresh folder (the 1-NN where data exist, else physics)."""
    out = tmp_path_factory.mktemp("run") / "three"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = cli.main(["train", "--episodes", "3", "--seed", "1", "--out", str(out)])
    assert code == 0, printed.getvalue()
    return out, printed.getvalue()


def test_train_writes_policy_log_summary_and_figures(trained_run):
    out, stdout = trained_run
    for name in RUN_FILES:
        path = out / name
        assert path.is_file() and path.stat().st_size > 0, name
    for name in ("training.png", "trajectories.png"):
        assert (out / name).read_bytes()[:8] == PNG_MAGIC, name
    log = json.loads((out / "log.json").read_text())
    assert [entry["episode"] for entry in log] == [0, 1, 2]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["episodes"] == 3 and summary["seed"] == 1
    assert 0.0 <= summary["greedy_success_rate"] <= 1.0
    assert summary["transitions"] == log[-1]["transitions"] == sum(entry["length"] for entry in log)
    # the summary is also printed as one JSON line
    assert summary in json_lines(stdout)
    weights, scale, meta = load_policy(out / "policy.json")
    from learner.core.settings import NFQSettings
    assert sum(w.size + b.size for w, b in weights) == NFQSettings(**meta["settings"]).parameter_count
    assert meta["settings"]["episodes"] == 3 and meta["summary"] == summary
    np.testing.assert_array_equal(scale, meta["settings"]["input_scale"])


def test_evaluate_prints_a_json_line_with_the_success_rate(trained_run):
    out, _ = trained_run
    done = dcmotor("evaluate", str(out / "policy.json"), cwd=out)
    assert done.returncode == 0, done.stderr
    results = [line for line in json_lines(done.stdout) if "success_rate" in line]
    assert len(results) == 1, done.stdout
    result = results[0]
    assert result["episodes"] == 100 and 0.0 <= result["success_rate"] <= 1.0
    # the same controller on the same simulator and starts as the run's own summary
    summary = json.loads((out / "summary.json").read_text())
    assert result["success_rate"] == summary["greedy_success_rate"]
    assert result["failures"] == summary["greedy_failures"]


@pytest.fixture(scope="module")
def looked_ahead_run(tmp_path_factory) -> Path:
    """`dcmotor train --episodes 3` with every member of the population acting through the lookahead."""
    out = tmp_path_factory.mktemp("run") / "ahead"
    with contextlib.redirect_stdout(io.StringIO()) as printed:
        code = cli.main(["train", "--episodes", "3", "--seed", "1", "--set", "greedy_members=0", "--out", str(out)])
    assert code == 0, printed.getvalue()
    return out


def test_evaluate_acts_through_the_model_train_wrote_and_alone_gives_the_networks_figures(looked_ahead_run):
    out = looked_ahead_run
    summary = json.loads((out / "summary.json").read_text())
    assert summary["acts_through_lookahead"] and load_policy(out / "policy.json")[2]["own_model"] == "own_model.npz"
    as_validated = dcmotor("evaluate", str(out / "policy.json"), cwd=out)
    alone = dcmotor("evaluate", str(out / "policy.json"), "--network-alone", cwd=out)
    assert as_validated.returncode == alone.returncode == 0, as_validated.stderr + alone.stderr
    assert "3-step lookahead in the run's own model" in as_validated.stdout
    (through,), (by_itself,) = json_lines(as_validated.stdout), json_lines(alone.stdout)
    assert (through["success_rate"], through["failures"]) == (summary["greedy_success_rate"], summary["greedy_failures"])
    assert through["mean_cost"] == pytest.approx(summary["greedy_mean_cost"])
    assert (by_itself["success_rate"], by_itself["failures"]) == (summary["network_alone_success_rate"],
                                                                   summary["network_alone_failures"])


def test_evaluate_refuses_a_policy_whose_named_model_is_missing_or_torn_and_names_the_file(looked_ahead_run, tmp_path):
    copy = tmp_path / "copy"
    copy.mkdir()
    (copy / "policy.json").write_bytes((looked_ahead_run / "policy.json").read_bytes())
    missing = dcmotor("evaluate", str(copy / "policy.json"), cwd=tmp_path)
    assert missing.returncode == 2 and "own_model.npz" in missing.stderr and "missing" in missing.stderr, missing.stderr
    (copy / "own_model.npz").write_bytes((looked_ahead_run / "own_model.npz").read_bytes()[:100])
    torn = dcmotor("evaluate", str(copy / "policy.json"), cwd=tmp_path)
    assert torn.returncode == 2 and "own_model.npz" in torn.stderr and "Traceback" not in torn.stderr, torn.stderr


def test_unknown_setting_exits_non_zero_with_a_clear_message(tmp_path):
    done = dcmotor("train", "--episodes", "1", "--set", "nosuchfield=1", "--out", str(tmp_path / "run"), cwd=tmp_path)
    assert done.returncode != 0
    assert "nosuchfield" in done.stderr and "known:" in done.stderr
    # a usage error, not a crash: one message, no Python traceback
    assert "Traceback" not in done.stderr, done.stderr
    assert not (tmp_path / "run").exists()


def test_set_values_reach_the_settings():
    from learner.core.settings import NFQSettings, parse_overrides
    settings = parse_overrides(["gamma=0.98", "exploration=constant_2", "input_scale=(1.0, 25.0, 1.0)"], NFQSettings())
    assert (settings.gamma, settings.exploration, settings.input_scale) == (0.98, "constant_2", (1.0, 25.0, 1.0))
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["gamma"], NFQSettings())


# --- policy files -----------------------------------------------------------------------------------

def some_policy(parameters: int = 61, seed: int = 0):
    return lane_weights(init_weights(ARCHITECTURES[parameters], np.random.default_rng(seed), 1), 0)


def test_policy_round_trip(tmp_path):
    weights = some_policy(91)
    path = tmp_path / "policy.json"
    save_policy(path, weights, (1.0, 25.0, 1.0), meta={"note": "test"})
    loaded, scale, meta = load_policy(path)
    assert len(loaded) == len(weights)
    for (w, b), (w2, b2) in zip(weights, loaded):
        assert w2.dtype == np.float32
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    np.testing.assert_array_equal(scale, [1.0, 25.0, 1.0])
    assert meta == {"note": "test"}


def write_document(path: Path, **changes) -> Path:
    save_policy(path, some_policy(), (1.0, 1.0, 1.0))
    document = json.loads(path.read_text())
    document.update(changes)
    path.write_text(json.dumps(document))
    return path


@pytest.mark.parametrize("content, message", [
    ("{not json", "not a JSON policy"),
    ("[1, 2, 3]", "format"),
])
def test_unreadable_policy_files_are_named(tmp_path, content, message):
    path = tmp_path / "bad_policy.json"
    path.write_text(content)
    with pytest.raises(ValueError, match=f"bad_policy.json.*{message}"):
        load_policy(path)


def test_missing_policy_file_is_named(tmp_path):
    with pytest.raises(ValueError, match="absent.json.*no such"):
        load_policy(tmp_path / "absent.json")


@pytest.mark.parametrize("changes, message", [
    ({"format": "something/else"}, "format"),
    ({"version": 2}, "version 2"),
    ({"layers": [{"weight": [[0.1]] * 3, "bias": [0.0]}]}, "layer 0.*do not chain"),          # fan-in 3, not 4
    ({"layers": [{"weight": [[0.1, 0.2]] * 4, "bias": [0.0, 0.0]},
                 {"weight": [[0.1]] * 3, "bias": [0.0]}]}, "layer 1.*do not chain"),          # 2 outputs into 3 inputs
    ({"layers": [{"weight": [[0.1, 0.2]] * 4, "bias": [0.0]}]}, "layer 0.*do not chain"),     # bias of the wrong length
    ({"layers": [{"weight": [[0.1, 0.2]] * 4, "bias": [0.0, 0.0]}]}, "one output"),
    ({"input_scale": [1.0, 1.0]}, "input_scale"),
    ({"layers": [{"bias": [0.0]}]}, "malformed"),
])
def test_malformed_policies_are_refused(tmp_path, changes, message):
    path = write_document(tmp_path / "policy.json", **changes)
    with pytest.raises(ValueError, match=f"policy.json.*{message}"):
        load_policy(path)


# --- evaluation ------------------------------------------------------------------------------------

def test_fixed_starts_are_fixed_and_in_range():
    starts = fixed_starts()
    assert starts.shape == (100,) and (np.abs(starts) <= 0.5).all()
    np.testing.assert_array_equal(starts, fixed_starts())
    assert not np.array_equal(fixed_starts(seed=1), starts)


def test_evaluating_policies_together_equals_apart(knn):
    policies = [some_policy(61, seed) for seed in range(3)]
    starts = fixed_starts(20)
    together = evaluate(policies, knn, starts=starts)
    for policy, result in zip(policies, together):
        np.testing.assert_equal(evaluate([policy], knn, starts=starts)[0].as_dict(), result.as_dict())  # NaN == NaN
        assert result.episodes == 20 and 0 <= result.failures <= 20


def test_a_saved_policy_evaluates_like_the_original(knn, tmp_path):
    weights = some_policy(39, 4)
    path = tmp_path / "policy.json"
    save_policy(path, weights, (1.0, 1.0, 1.0))
    loaded, scale, _ = load_policy(path)
    starts = fixed_starts(30)
    np.testing.assert_equal(evaluate([loaded], knn, starts=starts, scales=[scale])[0].as_dict(),
                            evaluate([weights], knn, starts=starts)[0].as_dict())

