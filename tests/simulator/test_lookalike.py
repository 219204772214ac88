"""Look-alikes (``simulator.gap.lookalike``) are told apart where their physics differ, or tied with the
experiment to record; later effects are judged against the gap that remains, above a floor."""

from __future__ import annotations

import numpy as np

from simulator.gap.collect import CollectSettings, collect
from simulator.gap.judge import SelectSettings, Trial, judge
from simulator.gap.lookalike import LINE_RATIO, decide, line_ratio, subset_mask
from simulator.gap.models import Model, Starts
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


def test_a_later_effect_is_judged_on_the_remaining_gap_above_a_floor_of_the_whole():
    rng = np.random.default_rng(2)
    whole = rng.uniform(10.0, 20.0, 40)
    remaining = whole * 0.3
    halves = Trial("x", Model("x"), remaining * 0.5, {}, 2)
    judge(halves, remaining, SelectSettings(), whole)
    assert halves.status == "significant" and abs(halves.improvement - 0.5) < 0.01
    assert abs(halves.share_of_whole - 0.15) < 0.01
    crumbs = whole * 0.005
    tiny = Trial("y", Model("y"), crumbs * 0.5, {}, 2)
    judge(tiny, crumbs, SelectSettings(), whole)
    assert tiny.status == "no gain" and tiny.improvement > 0.4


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
    judge(slack, without, SelectSettings(), whole)
    selection.swaps["tyre_windup"] = Swap(slack, without)
    assert selection.chosen == ["backlash", "coulomb_friction"]
    shares = member_shares(selection, DiagnosisSettings())
    assert [s["effect"] for s in shares] == ["backlash", "coulomb_friction"]
    assert abs(shares[0]["share_of_whole"] - 0.4) < 1e-9 and abs(shares[0]["of_remaining"] - 0.8) < 1e-9
    assert shares[0]["decided_by"] == ["in the place of tyre_windup"]
    assert abs(shares[1]["share_of_whole"] - 0.2) < 1e-9
