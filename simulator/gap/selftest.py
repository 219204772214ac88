"""The diagnosis checked on data whose effect is withheld (``dcmotor gap --selftest``).

Each case draws a "real" plant: the base motor (speed, time constant, viscous damping, a command
limit, the encoder) with values spread over ``BASE_RANGES``, plus one effect of the library (or
two, for the pairs) with values from ``EFFECT_RANGES``; records it with one of the collection
policies (``collect.POLICIES``); and runs the diagnosis of ``--sim physics`` with that effect
withheld. A case is right when the verdict names the effect, or ties it with at most one other;
a pair when both effects are named (in order of selection, ties of two allowed). The one effect
that no data can reveal, ``viscous_friction`` (its damping is one number with the motor's time
constant), is right when the diagnosis names nothing. Each case also reports the withheld effect's
*footprint* on its held-out data (how far the true plant's 50-step predictions move when the effect
is switched off); the summary gives top-1 over all cases and over the cases where the footprint
is at least ``VISIBLE`` (an effect the data barely touch cannot be named by any method). The second
motor model's effects cannot be switched off in a rollout here; for them the simulator's own
held-out 50-step gap stands in: where the base model, fitted without the effect, already predicts
within ``VISIBLE``, no effect of that size is left in the data to name.
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from protocol.policy import QNetwork
from simulator.evaluation import PolicyLearner
from simulator.gap.collect import POLICIES, CollectSettings, collect
from simulator.gap.data import GapError, split
from simulator.gap.diagnose import DiagnosisSettings, diagnose
from simulator.gap.models import BASE_EFFECTS, FitSettings, Model, Starts
from simulator.gap.otherplant import OTHER_EFFECTS, OtherPlant, draw_other
from simulator.gap.select import NOT_CANDIDATES
from simulator.plant import PlantDynamics, PlantParams, load_params

BASE_RANGES = {
    "motor": {"speed_per_volt": (3.0, 6.0), "time_constant_s": (0.04, 0.12)},
    "viscous_friction": {"coefficient": (0.5, 3.0)},
    "saturation": {"limit": (0.8, 0.95)},
}
EFFECT_RANGES = {
    "dead_zone": {"width": (0.1, 0.3)},
    "coulomb_friction": {"kinetic": (3.0, 10.0), "breakaway": (1.2, 2.0), "stribeck_speed": (0.1, 0.6)},
    "viscous_friction": {"coefficient": (3.0, 10.0)},
    "backlash": {"width": (0.006, 0.02)},
    "latency": {"steps": (1, 2)},
    "saturation": {"limit": (0.45, 0.75)},
    "cogging": {"amplitude": (4.0, 12.0), "cycles_per_rev": (6, 30), "phase": (-3.0, 3.0)},
    "spring_load": {"stiffness": (5.0, 30.0), "cubic": (20.0, 100.0)},
    "tyre_windup": {"stiffness": (200.0, 600.0), "limit": (4.0, 12.0)},
    "end_stop": {"position": (0.2, 0.4), "stiffness": (100.0, 500.0)},
    "current_limit": {"coefficient": (0.8, 2.0), "time_constant_s": (0.1, 0.5)},
    "thermal_drift": {"coefficient": (0.3, 1.0), "time_constant_s": (3.0, 20.0)},
}
"""Plausible values per effect (coulomb breakaway: a multiple of the kinetic friction; whole numbers
are drawn as integers)."""
PAIRS = (("coulomb_friction", "tyre_windup"), ("backlash", "latency"), ("dead_zone", "spring_load"),
         ("current_limit", "cogging"), ("saturation", "end_stop"), ("thermal_drift", "backlash"),
         ("backlash", "coulomb_friction"), ("cogging", "dead_zone"))
"""The pairs: six of unrelated effects, and members of the look-alike groups (``lookalike.GROUPS``)."""
OTHER_PAIRS = (("backlash", "coulomb_friction"), ("coulomb_friction", "tyre_windup"))
"""Pairs on the second motor model (``otherplant``)."""
UNDETECTABLE = {"viscous_friction"}


@dataclass(frozen=True)
class SelftestSettings:
    """Which cases run, and how hard each diagnosis works."""

    seeds: int = 1
    """Cases per effect and policy (each with its own seed: plant values, data and fits)."""
    policies: tuple[str, ...] = POLICIES
    pairs: bool = True
    """Also withhold the pairs of ``PAIRS``."""
    singles: bool = True
    """Withhold each effect on its own (False: the pairs only)."""
    policies_per_effect: int = 3
    """Library singles: each effect under this many of the policies (rotating, so each policy sees
    every effect over a pass of 3)."""
    nulls: bool = True
    """Also cases with nothing withheld (the base motor alone: the answer must be "nothing")."""
    other: bool = True
    """Also cases on the second motor model (``otherplant``): each of its effects, its null, ``OTHER_PAIRS``."""
    skip: frozenset = frozenset()
    """(effects, policy, seed) of cases already run (a resumed run leaves them out)."""
    episodes: int = 60
    """Episodes recorded per case (at least)."""
    min_transitions: int = 5000
    """Transitions recorded per case at least (100 s of the cart's time; 60 episodes of the random or
    PD policy hold about 5,000-6,000): the epsilon-greedy NFQ policy, learned on another plant, runs
    into the forbidden set in a median of 13-18 steps, and 60 such episodes (about 1,000 transitions)
    left 8 of its 16 cases with at most one held-out episode of 51 steps."""
    max_cases: int | None = None
    """Run only the first this many cases (the CLI's --cases)."""
    fit: FitSettings = FitSettings(short_starts=300, long_starts=150, max_evaluations=25)
    shard: tuple[int, int] = (0, 1)
    """(i, n): run every n-th case starting with the i-th (to spread the cases over processes)."""
    nfq_episodes: int = 100
    """Training episodes of the NFQ policy that collects the nfq data (learned on the shipped plant)."""
    seed: int = 0


@dataclass
class Case:
    effects: tuple[str, ...]
    policy: str
    seed: int
    engine: str = "library"
    """library (``simulator.plant``) or other (``otherplant``, the second motor model)."""
    truth: PlantParams = field(default=None, repr=False)


def draw_plant(effects: tuple[str, ...], rng: np.random.Generator) -> PlantParams:
    """The base motor with values from BASE_RANGES plus ``effects`` with values from EFFECT_RANGES."""
    params = PlantParams().with_effects(only=[*BASE_EFFECTS, *effects])
    for group, ranges in [*BASE_RANGES.items(), *((e, EFFECT_RANGES[e]) for e in effects)]:
        values = {}
        for key, (low, high) in ranges.items():
            values[key] = int(rng.integers(low, high + 1)) if isinstance(low, int) else float(rng.uniform(low, high))
        if group == "coulomb_friction":
            values["breakaway"] *= values["kinetic"]
        if group == "latency":
            values["fraction"] = 0.0
        params = params.with_values(**{group: values})
    return params


def all_cases(settings: SelftestSettings) -> list[Case]:
    """Every effect under ``policies_per_effect`` policies, the nulls, the second model's cases and the
    pairs, ordered so that each kind of case comes once (every effect under its first policy, the
    nulls, the second model, the pairs) before the further policies: a run cut short still covers them all."""
    cases, seed = [], settings.seed
    singles = []
    for repeat in range(settings.seeds):
        for index, effect in enumerate(EFFECT_RANGES):
            count = len(settings.policies)
            rotated = [settings.policies[(index + repeat + k) % count] for k in range(count)]
            for offset, chosen in enumerate(rotated[:settings.policies_per_effect]):
                singles.append((repeat, offset, index, Case((effect,), chosen, seed)))
                seed += 1
    ordered = sorted(singles, key=lambda entry: entry[:3]) if settings.singles else []
    cases = [case for repeat, offset, _, case in ordered if repeat == 0 and offset == 0]
    later = [case for repeat, offset, _, case in ordered if repeat > 0 or offset > 0]
    if settings.nulls and settings.singles:
        for policy in settings.policies:
            cases.append(Case((), policy, seed))
            seed += 1
    if settings.other and settings.singles:
        for index, effect in enumerate(OTHER_EFFECTS):
            cases.append(Case((effect,), settings.policies[index % len(settings.policies)], seed, "other"))
            seed += 1
        cases.append(Case((), settings.policies[0], seed, "other"))
        seed += 1
    if settings.pairs:
        for index, pair in enumerate(PAIRS):
            cases.append(Case(pair, settings.policies[index % len(settings.policies)], seed))
            seed += 1
        if settings.other:
            for index, pair in enumerate(OTHER_PAIRS):
                cases.append(Case(pair, settings.policies[(index + 1) % len(settings.policies)], seed, "other"))
                seed += 1
    cases += later  # every kind of case once before any is repeated: a run cut short still covers them all
    cases = cases[:settings.max_cases] if settings.max_cases else cases
    cases = [c for c in cases if (c.effects, c.policy, c.seed) not in settings.skip]
    first, every = settings.shard
    return cases[first::every]


def run_case(case: Case, settings: SelftestSettings, network: QNetwork | None, log=print) -> dict:
    rng = np.random.default_rng(case.seed)
    collecting = CollectSettings(settings.episodes, seed=case.seed, min_transitions=settings.min_transitions)
    if case.engine == "other":
        values = draw_other(case.effects, rng)
        real = collect(OtherPlant(values, n=2, seed=case.seed), case.policy, collecting, network,
                       source=f"other{case.seed}")
    else:
        case.truth = draw_plant(case.effects, rng)
        real = collect(case.truth, case.policy, collecting, network, source=f"case{case.seed}")
    base = tuple(e for e in BASE_EFFECTS if e not in case.effects)
    diagnosis_settings = DiagnosisSettings(fit=replace(settings.fit, seed=case.seed), policy=None, base=base,
                                           max_held_starts=1500, drift=False)
    began = time.time()
    try:
        diagnosis = diagnose(real, "physics", [], diagnosis_settings, log=lambda line: None)
    except GapError as error:  # the recording cannot support a diagnosis: that is the answer, and it is wrong
        log(f"selftest: {'+'.join(case.effects):<30} {case.policy:<6} -> cannot decide: {error}  wrong")
        refused = {"effects": list(case.effects), "policy": case.policy, "seed": case.seed, "engine": case.engine,
                   "decision": "cannot decide", "reason": str(error), "named": [], "tied_with": [], "right": False,
                   "shrink_rollout_50": 0.0, "rollout_50": None, "parameter_error": {},
                   "seconds": round(time.time() - began, 1), "transitions": len(real)}
        return {**refused, "visible": is_visible(refused)}
    report = diagnosis.report
    verdict = report["verdict"]
    named = list(verdict["effects"])
    right = is_right(case.effects, verdict)
    trace = footprint(case, real, diagnosis_settings) if case.truth is not None and case.effects else None
    shrink = report["shrink"]["rollout_50"]
    result = {"effects": list(case.effects), "policy": case.policy, "seed": case.seed, "engine": case.engine,
              "decision": verdict["decision"], "order": verdict.get("order", []), "tie_reason": verdict["tie_reason"],
              "named": named, "tied_with": verdict["tied_with"], "right": bool(right),
              "shrink_rollout_50": 1 - shrink[1] / shrink[0], "rollout_50": shrink,
              "parameter_error": parameter_error(case, verdict["params"]) if case.truth is not None else {},
              "seconds": round(time.time() - began, 1), "transitions": len(real), "footprint_rollout_50": trace}
    if len(case.effects) > 1 and case.truth is not None:  # each member's own footprint: is each one visible?
        result["member_footprints"] = {e: footprint(case, real, diagnosis_settings, (e,)) for e in case.effects}
    result["visible"] = is_visible(result)
    log(f"selftest: {case.engine[:5]} {'+'.join(case.effects) or '(nothing)':<30} {case.policy:<6} -> {verdict['decision']:<22} "
        f"{', '.join(named) or '-'}{' ~ ' + ', '.join(verdict['tied_with']) if verdict['tied_with'] else ''} "
        f"{'RIGHT' if right else 'wrong'}  50-step shrink {100 * result['shrink_rollout_50']:.0f} % "
        f"({result['seconds']:.0f} s)")
    return result


VISIBLE = 0.005
"""Footprint (rev) below which a withheld effect counts as invisible in a case's data: a sixth of
the identified plant's 50-step error on the real cart (0.031 rev), where it would drown."""


def is_visible(result: dict) -> bool:
    """Whether a case's data show its withheld effects: each member's footprint (or the effect's) at
    least ``VISIBLE``; where none can be measured (the second model), the simulator's own held-out
    50-step gap; never where the recording cannot support a diagnosis at all (a GapError). A null case
    (nothing withheld) is never left out: it is judged by what it names."""
    if not result["effects"]:
        return True
    if "reason" in result:
        return False
    if result.get("member_footprints"):
        return min(result["member_footprints"].values()) >= VISIBLE
    if result.get("footprint_rollout_50") is not None:
        return result["footprint_rollout_50"] >= VISIBLE
    return result["rollout_50"][0] >= VISIBLE


def footprint(case: Case, real, settings: DiagnosisSettings, effects: tuple[str, ...] | None = None) -> float:
    """How much the withheld effects (or ``effects`` of them) change the held-out 50-step predictions of
    the true plant (RMS, rev): a case whose data the effect barely touches cannot be diagnosed by any method."""
    held = Starts.of(split(real, settings.split).held, settings.max_held_starts, settings.fit.seed)
    truth = Model("truth", case.truth)
    without = Model("truth without", case.truth.with_effects(off=list(effects or case.effects)))
    a, _ = truth.predict(held.episodes, held.rows, held.steps)
    b, _ = without.predict(held.episodes, held.rows, held.steps)
    return float(np.sqrt(np.mean((a[:, -1] - b[:, -1]) ** 2)))


def is_right(withheld: tuple[str, ...], verdict: dict) -> bool:
    """The scoring rule of the module docstring: named first, or in a tie of at most two; both of a pair."""
    named, tied = list(verdict["effects"]), list(verdict["tied_with"])
    if not withheld:  # nothing missing: the answer must be nothing
        return not named and not tied
    if set(withheld) <= UNDETECTABLE:
        return verdict["decision"] == "no significant effect"
    if len(withheld) == 1:  # top-1: named first, or in a tie of two that the first round ended in
        first_round = named[:1] + (tied if len(named) <= 1 else [])
        return withheld[0] in first_round and len(first_round) <= 2
    return set(withheld) <= set(named + tied) and len(tied) <= 1


def parameter_error(case: Case, fitted: dict) -> dict[str, float]:
    """Relative error of each drawn parameter of the withheld effects that the diagnosis fitted."""
    out = {}
    for effect in case.effects:
        if effect not in fitted:
            continue
        for key in EFFECT_RANGES[effect]:
            true = case.truth.value(effect, key)
            if key in fitted[effect] and abs(true) > 1e-9:
                out[f"{effect}.{key}"] = abs(fitted[effect][key] - true) / abs(true)
    return out


def selftest_summary(results: list[dict]) -> dict:
    singles = [r for r in results if len(r["effects"]) == 1]
    pairs = [r for r in results if len(r["effects"]) == 2]
    nulls = [r for r in results if not r["effects"]]
    confusion: dict[str, Counter] = {}
    for r in singles:
        label = (("tie:" + "+".join([*r["named"][:1], *r["tied_with"]])) if r["tied_with"]
                 else (r["named"][0] if r["named"] else r["decision"]))
        confusion.setdefault(f"{r['effects'][0]}" + ("/other" if r.get("engine") == "other" else ""),
                             Counter())[label] += 1
    detectable = [r for r in singles if r["effects"][0] not in UNDETECTABLE]
    for r in results:  # the rule of today, also on records written before it
        r["visible"] = is_visible(r)
    visible = [r for r in detectable if r["visible"]]
    shrinks = [r["shrink_rollout_50"] for r in detectable if r["right"]]
    errors = [v for r in results for v in r["parameter_error"].values()]

    def share(rows: list[dict]) -> float | None:
        return float(np.mean([r["right"] for r in rows])) if rows else None

    return {
        "cases": len(results),
        "single_cases": len(singles),
        "top1_accuracy": share(singles),
        "top1_accuracy_detectable": share(detectable),
        "top1_accuracy_visible": share(visible),
        "top1_visible_cases": len(visible),
        "top1_by_engine": {e: share([r for r in visible if r.get("engine", "library") == e])
                           for e in ("library", "other")},
        "invisible_cases": [f"{r['effects'][0]}/{r['policy']}: " + (
            r["reason"] if "reason" in r else f"footprint {r['footprint_rollout_50']:.4f} rev"
            if r.get("footprint_rollout_50") is not None else f"the simulator's own 50-step gap {r['rollout_50'][0]:.4f} rev")
            for r in singles if not r["visible"]],
        "pair_cases": len(pairs),
        "pair_accuracy": share(pairs),
        "pair_accuracy_visible": share([r for r in pairs if r["visible"]]),
        "pairs_with_an_invisible_member": [
            f"{'+'.join(r['effects'])}/{r['policy']}: " + ", ".join(f"{e} {v:.4f} rev" for e, v in
                                                             r.get("member_footprints", {}).items())
            for r in pairs if not r["visible"]],
        "null_cases": len(nulls),
        "null_accuracy": share(nulls),
        "median_shrink_rollout_50": float(np.median(shrinks)) if shrinks else float("nan"),
        "median_shrink_rollout_50_all": float(np.median([r["shrink_rollout_50"] for r in detectable])) if detectable
        else float("nan"),
        "shrink_at_least_half": float(np.mean([s >= 0.5 for s in shrinks])) if shrinks else float("nan"),
        "median_parameter_error": float(np.median(errors)) if errors else None,
        "accuracy_by_policy": {p: {"singles_visible": share([r for r in visible if r["policy"] == p]),
                                   "pairs": share([r for r in pairs if r["policy"] == p]),
                                   "nulls": share([r for r in nulls if r["policy"] == p])}
                               for p in sorted({r["policy"] for r in results})},
        "confusion": {k: dict(v) for k, v in confusion.items()},
        "wrong": [f"{r.get('engine', 'library')}:{'+'.join(r['effects']) or 'nothing'}/{r['policy']}: {r['decision']} "
                  f"{','.join(r['named'])}{'~' + ','.join(r['tied_with']) if r['tied_with'] else ''}"
                  for r in results if not r["right"]],
    }


def run_selftest(settings: SelftestSettings = SelftestSettings(), out: Path | None = None, log=print,
                 learn_policy: PolicyLearner | None = None) -> dict:
    """Every case of ``settings``; ``learn_policy`` learns the nfq collection policy on the shipped
    plant (not on any case's plant), needed when that policy is among ``settings.policies``."""
    cases = all_cases(settings)
    network = None
    if any(c.policy == "nfq" for c in cases):
        if learn_policy is None:
            raise GapError("the nfq collection policy needs a policy learner (learn_policy)")
        network = learn_policy(PlantDynamics(load_params()), settings.nfq_episodes, settings.seed)
    results = []
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "selftest.jsonl").write_text("")
    for case in cases:
        results.append(run_case(case, settings, network, log))
        if out is not None:  # one line per case as it ends: a run cut short still leaves its cases
            with open(out / "selftest.jsonl", "a") as lines:
                lines.write(json.dumps(results[-1]) + "\n")
    summary = selftest_summary(results)
    summary["not_in_selftest"] = {k: v for k, v in NOT_CANDIDATES.items() if k != "viscous_friction"}
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        (out / "selftest.json").write_text(json.dumps({"summary": summary, "cases": results}, indent=1) + "\n")
    return summary
