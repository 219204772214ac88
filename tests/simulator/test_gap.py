"""The gap diagnosis: bad input is refused in one line, the statistics decide honestly, and a withheld
effect is found on a small plant recording (the full self-test is tests/bench/gap_selftest.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from deploy.gap import main
from protocol.golfcart import Recording
from simulator.gap.collect import CollectSettings, collect
from simulator.gap.data import HORIZON, GapError, load_real, split, transitions_from_arrays
from simulator.gap.diagnose import DiagnosisSettings, diagnose
from simulator.gap.models import FitSettings, Model, Starts
from simulator.gap.report import rerun_entities, write
from simulator.gap.select import SelectSettings, Trial, judge, tied
from simulator.gap.selftest import Case, SelftestSettings, draw_plant, is_right, run_case
from simulator.gap.where import WhereSettings, labels, shares
from simulator.plant import PlantParams

COUNTS = 11208


def run_cli(args, capsys) -> tuple[int, str]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err.strip()


def test_missing_arrays_name_the_file(write_session, tmp_path, capsys):
    path = write_session("broken.npz", drop=("next_vel",))
    code, err = run_cli(["--real", path, "--out", tmp_path / "o"], capsys)
    assert code == 2 and "broken.npz" in err and "next_vel" in err and len(err.splitlines()) == 1


def test_mixed_formats_are_refused(write_session, tmp_path, capsys):
    counted = write_session("counted.npz")
    arrays = dict(np.load(counted))
    raw = write_session("raw.npz")
    for name in ("pos", "next_pos"):  # whole encoder counts in one file, not in the other
        arrays[name] = np.round(arrays[name] * COUNTS) / COUNTS
    np.savez(counted, **arrays)
    code, err = run_cli(["--real", counted, raw, "--out", tmp_path / "o"], capsys)
    assert code == 2 and "mixed formats" in err and "raw.npz" in err
    other = tmp_path / "cart.jsonl"
    other.write_text("{}\n")
    code, err = run_cli(["--real", counted, other, "--out", tmp_path / "o"], capsys)
    assert code == 2 and "cart.jsonl" in err


def test_one_episode_only_is_refused(write_session, tmp_path, capsys):
    path = write_session("single.npz", episode=np.zeros(12, dtype=np.int32), step=np.arange(12, dtype=np.int32))
    code, err = run_cli(["--real", path, "--out", tmp_path / "o"], capsys)
    assert code == 2 and "one episode only" in err and "single.npz" in err


@pytest.mark.parametrize("sim, expected", [(["warp"], "--sim"), (["knn:"], "--sim knn"),
                                           (["physics:absent.json"], "absent.json")])
def test_a_sim_naming_no_usable_model_is_refused(tmp_path, capsys, sim, expected):
    real = recording(PlantParams().with_effects(only=["quantization"]), episodes=12)
    code, err = run_cli(["--real", real, "--sim", *sim, "--out", tmp_path / "o"], capsys)
    assert code == 2 and expected in err and len(err.splitlines()) == 1


def test_knn_built_from_the_judged_files_is_refused(tmp_path, capsys):
    real = recording(PlantParams().with_effects(only=["quantization"]), episodes=12)
    code, err = run_cli(["--real", real, "--sim", f"knn:{real}", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "also in --real" in err


def test_unknown_effect_name_is_refused(tmp_path, capsys):
    real = recording(PlantParams().with_effects(only=["quantization"]), episodes=12)
    code, err = run_cli(["--real", real, "--base", "viscous_friction,warp_drive", "--out", tmp_path / "o"], capsys)
    assert code == 2 and "--base" in err and "warp_drive" in err


_RECORDINGS: dict = {}


def recording(params: PlantParams, episodes: int = 24, policy: str = "pd", seed: int = 0) -> Path:
    """A plant's recording written as a golf-cart .npz (cached per test session)."""
    key = (json.dumps(params.to_dict(), sort_keys=True), episodes, policy, seed)
    if key not in _RECORDINGS:
        transitions = collect(params, policy, CollectSettings(episodes=episodes, seed=seed))
        folder = Path(__import__("tempfile").mkdtemp(prefix="gap_test_"))
        path = folder / f"plant_{seed}.npz"
        np.savez(path, **{name: getattr(transitions, name) for name in
                          ("episode", "step", "pos", "vel", "voltage", "action", "cost", "next_pos", "next_vel",
                           "next_voltage", "failed")})
        _RECORDINGS[key] = path
    return _RECORDINGS[key]


def test_split_holds_sessions_out_whole_and_episodes_of_the_others(real_transitions):
    parts = split(real_transitions)
    assert len(parts.held_sessions) == 2  # every third of the 8 sessions
    held_sources = {Path(parts.held.sources[i]).name for i in np.unique(parts.held.session)}
    assert set(parts.held_sessions) < held_sources  # the other sessions lend episodes too
    assert len(parts.fit) + len(parts.held) == len(real_transitions)
    kept = split(real_transitions, keep_in_fit=list(parts.held_sessions))
    assert not set(kept.held_sessions) & set(parts.held_sessions)


def episodes_of_lengths(lengths: list[int]) -> Recording:
    """One session whose episodes have the given numbers of transitions (the values do not matter to a split)."""
    episode = np.concatenate([np.full(n, i, dtype=np.int32) for i, n in enumerate(lengths)])
    step = np.concatenate([np.arange(n, dtype=np.int32) for n in lengths])
    zeros = np.zeros(len(step))
    return transitions_from_arrays({**{k: zeros for k in ("pos", "vel", "voltage", "cost", "next_pos", "next_vel",
                                                          "next_voltage")},
                                    "action": zeros.astype(np.int8), "failed": zeros.astype(bool),
                                    "episode": episode, "step": step}, "short")


def test_the_split_holds_out_its_share_of_the_long_episodes_whatever_the_short_ones_do():
    # every fourth episode long: dealt as one sequence, the held-out fourths would be all short
    lengths = [60 if i % 4 == 0 else 12 for i in range(48)]
    parts = split(episodes_of_lengths(lengths))
    held = np.diff(np.r_[parts.held.episode_starts(), len(parts.held)])
    assert np.sum(held > HORIZON) == 3 and np.sum(held <= HORIZON) == 9  # a quarter of each kind
    assert "3 of the 12 of 51+ steps" in parts.description
    two = split(episodes_of_lengths([60, 12, 12, 12, 60, 12, 12, 12]))  # two long ones: one is held out
    assert np.sum(np.diff(np.r_[two.held.episode_starts(), len(two.held)]) > HORIZON) == 1


def test_a_held_out_part_with_one_long_episode_is_refused_for_want_of_an_interval():
    with pytest.raises(GapError, match="only 1 held-out episode has 51 recorded steps"):
        Starts.of(episodes_of_lengths([60, 12, 12, 12]), None)
    assert len(np.unique(Starts.of(episodes_of_lengths([60, 12, 60]), None).rows)) == 2


def test_a_recording_goes_on_for_its_minimum_of_transitions_in_whole_episodes():
    params = PlantParams().with_effects(only=["viscous_friction", "quantization"])
    few = collect(params, "random", CollectSettings(episodes=2, seed=1))
    more = collect(params, "random", CollectSettings(episodes=2, seed=1, min_transitions=len(few) + 600))
    assert len(more) >= len(few) + 600
    first = more.episode_starts()
    last = np.r_[first[1:], len(more)] - 1
    assert len(first) > 2 and np.all(more.failed[last] | (more.step[last] == 249))  # every episode ran to its end


def trial(errors: np.ndarray, n_params: int = 2) -> Trial:
    return Trial("x", Model("x"), errors, {}, n_params)


def test_a_clear_gain_is_significant_and_a_noisy_one_asks_for_more_data():
    rng = np.random.default_rng(0)
    before = rng.uniform(1.0, 2.0, 40)
    clear = trial(before * 0.5)
    judge(clear, trial(before), SelectSettings())
    assert clear.status == "significant" and 0.45 < clear.improvement < 0.55
    few = rng.uniform(0.5, 5.0, 6)
    noisy = trial(few * rng.uniform(0.0, 1.6, 6))  # helps on average, wildly unevenly
    judge(noisy, trial(few), SelectSettings())
    if noisy.improvement > 0.04:
        assert noisy.status in ("undecided", "significant")
    noisy.episode_errors = few * np.r_[0.2, 1.5, 0.3, 1.4, 0.6, 1.2]
    judge(noisy, trial(few), SelectSettings())
    assert noisy.status == "undecided" and noisy.need_more_episodes > 0
    useless = trial(before * 1.01)
    judge(useless, trial(before), SelectSettings())
    assert useless.status == "no gain"


def test_two_effects_with_the_same_errors_tie_and_clearly_different_ones_do_not():
    rng = np.random.default_rng(1)
    before = rng.uniform(1.0, 2.0, 30)
    a = trial(before * 0.5)
    b = trial(before * 0.5 * rng.uniform(0.97, 1.03, 30))
    c = trial(before * 0.8)
    assert tied(a, b, before, SelectSettings())
    assert not tied(a, c, before, SelectSettings())


def test_phases_and_shares_partition_the_starts():
    params = PlantParams().with_effects(only=["coulomb_friction", "quantization"]).with_values(
        motor={"speed_per_volt": 4.0, "time_constant_s": 0.06}, coulomb_friction={"kinetic": 5.0, "breakaway": 9.0})
    transitions = collect(params, "pd", CollectSettings(episodes=30, seed=2))
    starts = Starts.of(transitions, None)
    maps = labels(starts, None, ["a", "b"], WhereSettings())
    phases = set(maps["phase"])
    assert {"at rest", "cruising", "reversal"} <= phases and "far from data" not in phases
    errors = {m: np.random.default_rng(3).uniform(0, 1, len(starts))
              for m in ("one_step", "rollout_10", "rollout_25", "rollout_50")}
    table = shares(errors, maps["phase"], starts, WhereSettings(bootstrap=50))
    fifty = [e for e in table if e["metric"] == "rollout_50"]
    assert sum(e["share"] for e in fifty) == pytest.approx(1.0)
    assert all(e["ci"][0] <= e["share"] <= e["ci"][1] for e in fifty)


def test_a_withheld_effect_is_named_and_the_report_is_written_with_the_refitted_motor_and_its_coil_lag(tmp_path):
    truth = draw_plant(("coulomb_friction",), np.random.default_rng(4))
    path = recording(truth, episodes=30, policy="pd", seed=4)
    settings = DiagnosisSettings(fit=FitSettings(250, 120, 10), select=SelectSettings(max_effects=1, bootstrap=200),
                                 policy=None, max_held_starts=800, drift=False)
    diagnosis = diagnose(load_real([path]), "physics", [str(path)], settings, log=lambda line: None)
    report = diagnosis.report
    assert report["verdict"]["effects"][:1] == ["coulomb_friction"] or "coulomb_friction" in report["verdict"]["tied_with"]
    before, after = report["shrink"]["rollout_50"]
    assert after < 0.5 * before
    assert report["ranking"][0]["effect"] in ("coulomb_friction", *report["verdict"]["tied_with"])
    assert {"where", "ranking", "verdict", "shrink"} <= set(report)
    assert abs(sum(e["share"] for e in report["where"] if e["map"] == "phase" and e["metric"] == "rollout_50") - 1) < 1e-9
    written = write(tmp_path, report, diagnosis.before_grid, diagnosis.after_grid)
    assert {p.name for p in written} >= {"report.json", "report.md", "where_heatmap.png", "report.rrd"}
    assert json.loads((tmp_path / "report.json").read_text())["verdict"]["effects"] == report["verdict"]["effects"]
    # the refitted motor is shown with its coil lag, the value the final model holds
    lag = diagnosis.final.params.motor["electrical_time_constant_s"]
    assert report["verdict"]["motor"]["electrical_time_constant_s"] == lag
    assert "- the motor: speed_per_volt" in (tmp_path / "report.md").read_text()
    assert f"electrical_time_constant_s {lag:.4g}" in (tmp_path / "report.md").read_text()
    assert {"/where/rmse_50_before", "/where/rmse_50_after", "/report"} <= rerun_entities(tmp_path / "report.rrd")


@pytest.mark.slow
def test_a_dead_zone_and_a_centring_spring_withheld_together_are_both_named_each_over_its_look_alike():
    """A pair the one-at-a-time selection missed (it tied a periodic torque with the spring: alone, each
    takes part of the dead zone's share too): the pair search fits the round's best candidates together.
    With these settings the selection without the pair search answers "cogging ~ spring_load"."""
    case = Case(("dead_zone", "spring_load"), "pd", seed=26)  # the self-test's own case (pairs from seed 24)
    result = run_case(case, SelftestSettings(fit=FitSettings(200, 100, 15)), None, log=lambda line: None)
    assert result["decision"] == "found" and set(result["named"]) == {"dead_zone", "spring_load"}
    assert result["shrink_rollout_50"] > 0.5
    # each member met its look-alike beside the same partner, and the telling starts chose it
    decided = {member["effect"]: " ".join(member["decided_by"]) for member in result["order"]}
    assert "spring_load rather than end_stop" in decided["spring_load"]
    assert "dead_zone rather than coulomb_friction" in decided["dead_zone"]


def test_load_real_refuses_nothing_given():
    with pytest.raises(GapError, match="--real"):
        load_real([])


@pytest.mark.parametrize("withheld, verdict, right", [
    (("backlash",), {"effects": ["backlash"], "tied_with": [], "decision": "found"}, True),
    (("backlash",), {"effects": ["latency", "backlash"], "tied_with": [], "decision": "found"}, False),
    (("dead_zone",), {"effects": ["coulomb_friction"], "tied_with": ["dead_zone"], "decision": "tie"}, True),
    (("dead_zone",), {"effects": ["coulomb_friction"], "tied_with": ["dead_zone", "backlash"], "decision": "tie"}, False),
    (("dead_zone",), {"effects": [], "tied_with": [], "decision": "cannot decide"}, False),
    (("viscous_friction",), {"effects": [], "tied_with": [], "decision": "no significant effect"}, True),
    (("backlash", "latency"), {"effects": ["latency", "backlash"], "tied_with": [], "decision": "found"}, True),
    (("backlash", "latency"), {"effects": ["latency"], "tied_with": [], "decision": "found"}, False),
])
def test_the_selftest_scores_a_tie_as_right_only_with_two_members(withheld, verdict, right):
    assert is_right(withheld, verdict) is right


def test_drawn_plants_are_valid_and_spread():
    drawn = [draw_plant(("coulomb_friction", "latency"), np.random.default_rng(seed)) for seed in range(5)]
    kinetic = [p.value("coulomb_friction", "kinetic") for p in drawn]
    assert all(p.value("coulomb_friction", "breakaway") >= p.value("coulomb_friction", "kinetic") for p in drawn)
    assert np.ptp(kinetic) > 1.0 and {p.value("latency", "steps") for p in drawn} <= {1, 2}


def test_a_steering_locks_fit_also_starts_inside_the_recorded_range():
    """A lock started past the true one's position finds too little data beyond it to come back (the
    self-test's end_stop case under the NFQ policy: lock at 0.26 rev, 95 % of |pos| within 0.35)."""
    from types import SimpleNamespace

    from simulator.gap.select import trial_starts
    from simulator.plant.identify import STARTING_VALUES

    pos = np.random.default_rng(0).uniform(-0.46, 0.46, (40, 50))
    tried = trial_starts(PlantParams().with_effects(only=["viscous_friction"]), "end_stop", SimpleNamespace(pos=pos), None)
    positions = sorted(p.value("end_stop", "position") for p in tried)
    assert all(p.enabled("end_stop") for p in tried) and len(positions) == 4
    assert positions[-1] == STARTING_VALUES["end_stop"]["position"]  # the plausible start, beyond the data
    assert positions[0] < float(np.quantile(np.abs(pos), 0.6))  # and one deep inside the range they cover
