"""Look-alikes (``simulator.gap.lookalike``) are told apart where their physics differ, or tied with the
experiment to record; later effects are judged against the gap that remains, above a floor."""

from __future__ import annotations

import numpy as np

from simulator.gap.collect import CollectSettings, collect
from simulator.gap.judge import SelectSettings, Trial, judge, per_episode
from simulator.gap.lookalike import LINE_RATIO, decide, line_ratio, subset_mask
from simulator.gap.models import Model, Starts, combined
from simulator.plant import PlantParams

BASE = PlantParams().with_effects(only=["viscous_friction", "saturation", "quantization", "coulomb_friction"]).with_values(
    motor={"speed_per_volt": 4.0, "time_constant_s": 0.07}, coulomb_friction={"kinetic": 5.0, "breakaway": 9.0})
COGGED = BASE.with_effects(on=["cogging"]).with_values(cogging={"amplitude": 8.0, "cycles_per_rev": 12.0,
                                                                 "phase": 0.5})
_HELD: list = []


def held() -> Starts:
    if not _HELD:
        _HELD.append(Starts.of(collect(COGGED, "random", CollectSettings(episodes=16, seed=4)), 1500))
    return _HELD[0]


def trial(effect: str, errors: dict, model: Model | None = None) -> Trial:
    starts = held()
    per = np.zeros(starts.episodes.pos.shape[0])
    np.add.at(per, starts.rows, errors.get("rollout_10", np.zeros(len(starts))))
    return Trial(effect, model or Model(effect), per[np.unique(starts.rows)], errors, 2)


def test_the_starts_at_rest_after_a_move_are_at_rest_and_have_moved():
    starts = held()
    mask = subset_mask("rest_after_move", starts)
    column = starts.steps + starts.episodes.pad
    assert mask.any()
    assert np.all(np.abs(starts.episodes.vel[starts.rows[mask], column[mask]]) <= 1 / 11208)
    far = subset_mask("far", starts)
    assert np.all(np.abs(starts.episodes.pos[starts.rows[far], column[far]]) > 0.3)


def test_the_starts_that_tell_a_command_limit_from_a_cut_out_run_fast_with_a_large_command():
    starts = held()
    mask = subset_mask("fast_run", starts)
    e, rows, column = starts.episodes, starts.rows[mask], (starts.steps + starts.episodes.pad)[mask]
    assert mask.sum() >= 20
    assert np.all(np.abs(e.voltage[rows, column]) >= 0.5)
    assert np.all(e.vel[rows, column] * e.voltage[rows, column] > 0)
    top = np.quantile(np.abs(e.vel[starts.rows]), 0.99)
    assert np.all(np.abs(e.vel[rows, column]) >= 0.5 * top)
    rng = np.random.default_rng(1)
    good = {f"rollout_{h}": rng.uniform(1.0, 2.0, len(starts)) for h in (10, 25, 50)}
    capped = {k: np.where(mask, 3 * v, v) for k, v in good.items()}
    decision = decide(trial("current_limit", capped), trial("saturation", good), starts, SelectSettings())
    assert decision.winner == "saturation" and "caps the drive" in decision.sentence


def test_the_look_alike_that_predicts_the_telling_starts_wins_and_equal_ones_name_an_experiment():
    starts = held()
    rng = np.random.default_rng(0)
    base = rng.uniform(1.0, 2.0, len(starts))
    mask = subset_mask("rest_after_move", starts)
    good = {f"rollout_{h}": base.copy() for h in (10, 25, 50)}
    bad = {k: np.where(mask, 3 * v, v) for k, v in good.items()}
    decision = decide(trial("coulomb_friction", good), trial("tyre_windup", bad), starts, SelectSettings())
    assert decision.winner == "coulomb_friction" and "at rest after a move" in decision.sentence
    same = decide(trial("coulomb_friction", good), trial("tyre_windup", good), starts, SelectSettings())
    assert same.winner is None and "then command 0.1-0.3" in same.experiment
    assert decide(trial("latency", good), trial("spring_load", good), starts, SelectSettings()) is None


def test_a_torque_periodic_in_position_leaves_a_line_only_a_model_without_it_shows():
    starts = held()
    without = trial("coulomb_friction", {}, Model("base", BASE))
    with_it = trial("cogging", {}, Model("truth", COGGED))
    assert line_ratio(without, starts) > LINE_RATIO > line_ratio(with_it, starts)
    decision = decide(with_it, without, starts, SelectSettings())
    assert decision.winner == "cogging" and "periodic in position" in decision.sentence


def errors_of(episode_errors: np.ndarray) -> Trial:
    return Trial("", Model("reference"), episode_errors, {}, 0)


def test_a_later_effect_is_judged_on_the_remaining_gap_above_a_floor_of_the_whole():
    rng = np.random.default_rng(2)
    whole = rng.uniform(10.0, 20.0, 40)
    remaining = whole * 0.3
    halves = Trial("x", Model("x"), remaining * 0.5, {}, 2)
    judge(halves, errors_of(remaining), SelectSettings(), errors_of(whole))
    assert halves.status == "significant" and abs(halves.improvement - 0.5) < 0.01
    assert abs(halves.share_of_whole - 0.15) < 0.01
    crumbs = whole * 0.005
    tiny = Trial("y", Model("y"), crumbs * 0.5, {}, 2)
    judge(tiny, errors_of(crumbs), SelectSettings(), errors_of(whole))
    assert tiny.status == "no gain" and tiny.improvement > 0.4


def scored_errors(errors: dict) -> Trial:
    starts = held()
    return Trial("x", Model("x"), per_episode(combined(errors), starts), errors, 1)


def test_an_effect_beside_a_gross_one_counts_by_the_horizon_where_it_closes_more_than_crumbs():
    # the whole gap: a lock the simulator runs through makes the 50-step errors 10^4 times the
    # one-step ones; once the lock is in, a command limit halves what remains at every horizon,
    # which is 0.5 % of the whole combined gap but a fifth of the whole one-step gap
    rng = np.random.default_rng(5)
    n = len(held())
    one = rng.uniform(1.0, 2.0, n) * 1e-6
    whole = scored_errors({"one_step": one, **{f"rollout_{h}": one * h * 2e4 for h in (10, 25, 50)}})
    lock = scored_errors({"one_step": 0.4 * one, **{f"rollout_{h}": one * h * 50 for h in (10, 25, 50)}})
    limit = scored_errors({k: 0.5 * v for k, v in lock.errors.items()})
    judge(limit, lock, SelectSettings(), whole)
    assert limit.share_of_whole < 0.01 and limit.status == "significant"
    crumbs = scored_errors({k: 0.01 * v for k, v in lock.errors.items()})
    half_the_crumbs = scored_errors({k: 0.5 * v for k, v in crumbs.errors.items()})
    judge(half_the_crumbs, crumbs, SelectSettings(), whole)
    assert half_the_crumbs.improvement > 0.4 and half_the_crumbs.status == "no gain"


def test_a_look_alike_swapped_in_beside_the_final_partners_is_named_in_its_place_with_its_own_share():
    from simulator.gap.diagnose import DiagnosisSettings, member_shares
    from simulator.gap.select import Round, Selection, Swap

    rng = np.random.default_rng(3)
    whole = rng.uniform(10.0, 20.0, 30)
    twist = Trial("tyre_windup", Model("a"), whole * 0.4, {}, 2)
    friction = Trial("coulomb_friction", Model("b"), whole * 0.2, {}, 3)
    selection = Selection(rounds=[Round(Model("base"), whole, [twist], twist, [], "", None),
                                  Round(twist.model, twist.episode_errors, [friction], friction, [], "", None)])
    without = whole * 0.5  # the final set with the twist taken out
    slack = Trial("backlash", Model("c"), whole * 0.1, {}, 1, notes=["in the place of tyre_windup"])
    judge(slack, errors_of(without), SelectSettings(), errors_of(whole))
    selection.swaps["tyre_windup"] = Swap(slack, without)
    assert selection.chosen == ["backlash", "coulomb_friction"]
    shares = member_shares(selection, DiagnosisSettings())
    assert [s["effect"] for s in shares] == ["backlash", "coulomb_friction"]
    assert abs(shares[0]["share_of_whole"] - 0.4) < 1e-9 and abs(shares[0]["of_remaining"] - 0.8) < 1e-9
    assert shares[0]["decided_by"] == ["in the place of tyre_windup"]
    assert abs(shares[1]["share_of_whole"] - 0.2) < 1e-9


def test_a_look_alike_tied_beside_the_final_partners_is_reported_beside_the_member_left_named():
    from simulator.gap.diagnose import DiagnosisSettings, member_shares
    from simulator.gap.select import Round, Selection

    rng = np.random.default_rng(4)
    whole = rng.uniform(10.0, 20.0, 30)
    twist = Trial("tyre_windup", Model("a"), whole * 0.6, {}, 2)
    cut_out = Trial("current_limit", Model("b"), whole * 0.4, {}, 2)
    selection = Selection(rounds=[Round(Model("base"), whole, [twist], twist, [], "", None),
                                  Round(twist.model, twist.episode_errors, [cut_out], cut_out, [], "", None)])
    selection.member_ties["current_limit"] = [("thermal_drift", "the late starts cannot tell them apart")]
    shares = member_shares(selection, DiagnosisSettings())
    assert selection.chosen == ["tyre_windup", "current_limit"]
    assert shares[0]["tied_with"] == [] and shares[0]["tie_reason"] == ""
    assert shares[1]["tied_with"] == ["thermal_drift"] and "cannot tell" in shares[1]["tie_reason"]


def test_a_case_counts_as_showing_its_effect_by_its_footprint_or_else_by_the_simulators_own_gap():
    from simulator.gap.selftest import VISIBLE, is_visible

    library = {"effects": ["saturation"], "footprint_rollout_50": VISIBLE / 2, "rollout_50": [0.05, 0.01]}
    assert not is_visible(library)  # the simulator's gap is another effect's doing: the footprint decides
    assert is_visible({**library, "footprint_rollout_50": 2 * VISIBLE, "rollout_50": [VISIBLE / 3, 0.0]})
    other = {"effects": ["backlash"], "footprint_rollout_50": None, "rollout_50": [0.0019, 0.0019]}
    assert not is_visible(other) and is_visible({**other, "rollout_50": [0.02, 0.02]})
    pair = {"effects": ["thermal_drift", "backlash"], "footprint_rollout_50": 0.02, "rollout_50": [0.05, 0.01],
            "member_footprints": {"thermal_drift": 0.0014, "backlash": 0.0165}}
    assert not is_visible(pair)
    assert not is_visible({**other, "rollout_50": None, "reason": "only 1 held-out episode has 51 recorded steps"})
    assert is_visible({"effects": [], "footprint_rollout_50": None, "rollout_50": [0.0001, 0.0001]})


def test_a_look_alike_tie_too_close_to_call_names_the_experiment_without_an_absurd_count():
    starts = held()
    rng = np.random.default_rng(6)
    good = {f"rollout_{h}": rng.uniform(1.0, 2.0, len(starts)) for h in (10, 25, 50)}
    alike = {k: v * rng.uniform(0.7, 1.3, len(v)) for k, v in good.items()}
    telling = subset_mask("rest_after_move", starts)  # the twist and the friction part ways there, over 10 steps
    ratio = good["rollout_10"][telling].sum() / alike["rollout_10"][telling].sum()
    alike = {k: v * ratio * (1 + 1e-5) for k, v in alike.items()}  # as good to 1e-5 overall, unevenly per start
    decision = decide(trial("coulomb_friction", good), trial("tyre_windup", alike), starts, SelectSettings())
    episodes = len(np.unique(starts.rows))
    assert decision.winner is None and decision.experiment
    assert decision.episodes_needed is None or decision.episodes_needed <= 10 * episodes
