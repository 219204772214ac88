"""One diagnosis, top to bottom: split, the simulator under test, where, which effect, how far it shrinks.

For a physics simulator the effects are added to it. The 1-NN model has no effect to add, so
the effects are ranked on the base physics plant fitted to the same fitting part (the
*reference*), and the shrink is the 1-NN model's held-out error against the reference with the
chosen effects. Parameters that drift between sessions are flagged from a refit of the final
model per session.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from protocol.golfcart import Recording
from simulator.evaluation import PolicyLearner
from simulator.gap.data import GapError, SplitSettings, episodes_of, split
from simulator.gap.judge import bootstrap_ratio, fitted_values, motor_values
from simulator.gap.models import (
    BASE_EFFECTS,
    FitSettings,
    Model,
    Starts,
    base_params,
    fit_model,
    simulator_under_test,
    squared_errors,
)
from simulator.gap.select import Selection, SelectSettings, penalised, select
from simulator.gap.shrink import PolicySettings, policy_gap, rmse_pair, shrink_intervals
from simulator.gap.where import WhereSettings, session_label, where
from simulator.plant import EFFECTS, ParamsError, PlantParams, load_params
from simulator.plant.fidelity import build_episodes


@dataclass(frozen=True)
class DiagnosisSettings:
    """Everything a diagnosis can be told; every part has its own settings dataclass."""

    split: SplitSettings = SplitSettings()
    fit: FitSettings = FitSettings()
    select: SelectSettings = SelectSettings()
    where: WhereSettings = WhereSettings()
    policy: PolicySettings | None = PolicySettings()
    """None skips the policy gap (it trains NFQ, the slowest part)."""
    base: tuple[str, ...] = BASE_EFFECTS
    """Effects of ``--sim physics`` (and of the reference for a 1-NN simulator)."""
    max_held_starts: int | None = 4000
    """Held-out starts scored at most (a seeded random subset; None = all)."""
    drift: bool = True
    """Refit the final model per session and flag drifting parameters."""
    min_session_episodes: int = 6
    """Sessions with fewer episodes are not refitted on their own."""


@dataclass
class Diagnosis:
    report: dict
    before_grid: dict
    after_grid: dict
    final: Model
    selection: Selection = field(repr=False)


def diagnose(real: Recording, sim_spec: str, real_files: list[str], settings: DiagnosisSettings = DiagnosisSettings(),
             real_system=None, log=print, learn_policy: PolicyLearner | None = None) -> Diagnosis:
    """The whole diagnosis of ``sim_spec`` against ``real``; ``real_system`` (a PlantParams or Dynamics)
    is what the policy is also run on, where the real system can be run; ``learn_policy`` learns the
    policy of the policy gap (needed unless ``settings.policy`` is None)."""
    if settings.policy is not None and learn_policy is None:
        raise GapError("the policy gap needs a policy learner (learn_policy), or settings.policy = None")
    keep = []
    if sim_spec.startswith("physics:"):  # sessions a given file was identified on are never held out
        try:
            keep = list(load_params(sim_spec.split(":", 1)[1]).notes.get("identified_from", []))
        except ParamsError as error:
            raise GapError(f"--sim physics:PARAMS: {error}") from error
    parts = split(real, settings.split, keep_in_fit=keep)
    log(f"gap: {parts.description}")
    fit_episodes = build_episodes(parts.fit)
    held = Starts.of(parts.held, settings.max_held_starts, settings.fit.seed)
    sim = simulator_under_test(sim_spec, parts.fit, real_files, settings.base, settings.fit)
    log(f"gap: simulator under test: {sim.name} ({sim.note or 'built from other files'})")
    if sim.is_physics:
        reference = sim
    else:
        reference = fit_model(f"physics plant, base effects ({', '.join(settings.base)})",
                              base_params(parts.fit, settings.base), fit_episodes, settings.fit, fit_observer=True)
    before = squared_errors(sim, held)
    names = [session_label(s) for s in real.sources]
    before_where = where(before, held, sim.distance(held.episodes, held.rows, held.steps), names, settings.where)
    selection = select(reference, fit_episodes, held, settings.fit, settings.select, log=log)
    final = selection.final
    after = squared_errors(final, held)
    after_where = where(after, held, None, names, settings.where)
    shrink = rmse_pair(before, after)
    shrink_ci = shrink_intervals(before, after, held, seed=settings.select.seed)
    if settings.policy is not None:
        log("gap: policy gap (NFQ in the simulator before, greedy in before / after / real)")
        shrink["policy"] = policy_gap(sim, final, real_system, learn_policy, settings.policy,
                                      real_note="the recorded system cannot be run from here" if real_system is None
                                      else "")
    else:
        shrink["policy"] = None
    drift = session_drift(real, final, settings) if settings.drift and final.is_physics else []
    report = assemble(sim, reference, selection, before_where, after_where, shrink, shrink_ci, drift, parts, held,
                      settings)
    return Diagnosis(report, before_where["grid"], after_where["grid"], final, selection)


def assemble(sim: Model, reference: Model, selection: Selection, before_where: dict, after_where: dict, shrink: dict,
             shrink_ci: dict, drift: list, parts, held: Starts, settings: DiagnosisSettings) -> dict:
    first = selection.rounds[0]
    ranking = []
    before_rmse = math.sqrt(float(first.before_errors.sum() / len(held)))
    for trial in first.trials:
        ranking.append({"effect": trial.effect, "heldout_rmse_before": before_rmse,
                        "heldout_rmse_after": math.sqrt(float(trial.episode_errors.sum() / len(held))),
                        "improvement": trial.improvement, "ci": list(trial.ci),
                        "penalised": penalised(trial, settings.select), "parameters": trial.n_params,
                        "status": trial.status, "need_more_episodes": trial.need_more_episodes,
                        "rollout_50_after": math.sqrt(float(np.mean(trial.errors["rollout_50"]))),
                        "params": trial.params_dict()})
    last = selection.rounds[-1]
    verdict = {"effects": selection.chosen, "tied_with": last.tied_with, "tie_reason": last.tie_reason,
               "order": member_shares(selection, settings),
               "decision": _decision(selection), "dropped_again": selection.dropped,
               "replaced_by_lookalike": {member: swap.trial.effect for member, swap in selection.swaps.items()},
               "params": {effect: fitted_values(selection.final.params, effect) for effect in selection.chosen},
               "motor": motor_values(selection.final.params)}
    if last.undecided is not None:
        verdict["undecided"] = {"effect": last.undecided.effect, "improvement": last.undecided.improvement,
                                "ci": list(last.undecided.ci),
                                "need_more_episodes": last.undecided.need_more_episodes,
                                "held_out_episodes": int(len(np.unique(held.rows)))}
    where_list = [{"region": e["region"], "share": e["share"], "ci": e["ci"], "map": kind, "metric": e["metric"],
                   "starts_share": e["starts_share"], "rmse": e["rmse"]}
                  for kind in ("phase", "state", "voltage", "session", "time") for e in before_where[kind]]
    return {
        "simulator": {"name": sim.name, "note": sim.note, "reference": reference.name if reference is not sim else None},
        "split": {"description": parts.description, "fit_episodes": episodes_of(parts.fit),
                  "held_episodes": episodes_of(parts.held), "held_starts": len(held)},
        "where": where_list,
        "where_top": before_where["top"],
        "where_after": [{"region": e["region"], "share": e["share"], "ci": e["ci"], "map": "phase", "metric": e["metric"]}
                        for e in after_where["phase"]],
        "ranking": ranking,
        "excluded": selection.excluded,
        "rounds": [{"base": r.before.name, "winner": r.winner.effect if r.winner else None, "tied_with": r.tied_with,
                    "decided_by": r.winner.notes if r.winner else [],
                    "trials": {t.effect: {"improvement": t.improvement, "ci": list(t.ci), "status": t.status,
                                          "share_of_whole": t.share_of_whole} for t in r.trials}}
                   for r in selection.rounds],
        "verdict": verdict,
        "shrink": shrink,
        "shrink_ci": shrink_ci,
        "drift": drift,
    }


def member_shares(selection: Selection, settings: DiagnosisSettings) -> list[dict]:
    """The chosen effects in the order they were found, each with its share of the simulator's whole
    held-out gap and of the gap that remained when it was added, both with 90 % intervals, and the
    look-alikes it ties with beside the final partners (named, with the reason and the experiment)."""
    whole = selection.rounds[0].before_errors
    out = []
    for r in selection.rounds:
        if r.winner is None or r.winner.effect in selection.dropped:
            continue
        swap = selection.swaps.get(r.winner.effect)  # a look-alike in its place: its share beside the final partners
        trial, before = (swap.trial, swap.without_errors) if swap is not None else (r.winner, r.before_errors)
        share, low, high = bootstrap_ratio(trial.episode_errors, before, settings.select, gap=whole)
        ties = selection.member_ties.get(r.winner.effect, [])
        out.append({"effect": trial.effect, "share_of_whole": share, "ci_of_whole": [low, high],
                    "of_remaining": trial.improvement, "ci_of_remaining": list(trial.ci),
                    "decided_by": trial.notes, "tied_with": [name for name, _ in ties],
                    "tie_reason": "; ".join(reason for _, reason in ties)})
    return out


def _decision(selection: Selection) -> str:
    last = selection.rounds[-1]
    if last.tied_with:
        return "tie"
    if selection.chosen:
        return "found"
    if last.undecided is not None:
        return "cannot decide"
    return "no significant effect"


def session_drift(real: Recording, final: Model, settings: DiagnosisSettings) -> list[dict]:
    """The final model refitted on each session of ``real`` alone (motor and chosen effects), each value
    with a 90 % interval; a parameter drifts when a session's value lies over 3 sigma from the pooled
    mean and the sessions spread over 10 % of it. (Not an improvement figure, so every session counts.)"""
    fit_part = real
    first = fit_part.episode_starts()
    sessions = fit_part.session[first]
    fits = []
    for index in np.unique(sessions):
        if np.sum(sessions == index) < settings.min_session_episodes:
            continue
        part = fit_part.select(fit_part.session == index)
        model = fit_model(final.name, final.params, build_episodes(part), settings.fit, final.observer_gain)
        result = model.fit_result
        fits.append((session_label(fit_part.sources[index]),
                     {f"{g}.{k}": (_value(model.params, g, k), se) for (g, k), se in zip(result.names, result.standard_errors)
                      if g != "observer"}))
    out = []
    if len(fits) < 2:
        return out
    for name in fits[0][1]:
        values = np.array([f[1][name][0] for f in fits])
        errors = np.maximum(np.array([f[1][name][1] for f in fits]), 1e-12)
        pooled = float(np.sum(values / errors ** 2) / np.sum(1 / errors ** 2))
        deviation = np.abs(values - pooled) / errors
        out.append({"parameter": name, "pooled": pooled,
                    "sessions": {f[0]: {"value": float(v), "ci": [float(v - 1.645 * e), float(v + 1.645 * e)]}
                                 for f, v, e in zip(fits, values, errors)},
                    "drifts": bool(deviation.max() > 3.0 and np.ptp(values) > 0.1 * abs(pooled)),
                    "spread": float(np.ptp(values))})
    return out


def _value(params: PlantParams, group: str, key: str) -> float:
    return float(params.motor[key] if group == "motor" else params.value(group, key))


def check_effect_names(names: list[str], option: str) -> tuple[str, ...]:
    for name in names:
        if name not in EFFECTS:
            raise GapError(f"{option}: unknown effect '{name}'; known: {', '.join(EFFECTS)}")
    return tuple(names)
