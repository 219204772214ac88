"""Pairs of effects missing at once: the small-set search of forward selection, and the pair's members
against their look-alikes.

Two effects missing at once each take part of the gap; alone, the larger often takes the other's
share too (friction standing in for a dead zone beside a periodic torque), so a round's one
winner and the effect found on top of it are not the best pair. ``best_pair`` fits a round's best
candidates two at a time; ``settle_members`` then puts each member of the pair found against the
round's candidates of its look-alike group (``lookalike.GROUPS``) with the same partner: the
telling starts decide between the two pairs, or the pair is reported tied with the swapped one,
with what to record to settle it (a pair is no excuse to skip the question a single effect
would have faced).

| step | fitted | counts when |
|---|---|---|
| ``best_pair`` | the ``PAIR_CANDIDATES`` best of a round, two at a time, all parameters together | it beats each member alone, every other candidate alone and the round's winner, significantly |
| ``settle_members`` | the partner with each look-alike of a member | the telling starts favour the look-alike (it replaces the member), or the two pairs are tied (reported) |
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from simulator.gap.judge import SelectSettings, Trial, judge, scored, tied
from simulator.gap.lookalike import decide, groups_of, tie_reason
from simulator.gap.models import FitSettings, Model, Starts, fit_model
from simulator.plant.fidelity import Episodes
from simulator.plant.fitting import EFFECT_FIT_PARAMS, Objective


def held_parameters(effects: tuple[str, ...]) -> tuple[tuple[str, str], ...]:
    return tuple((effect, key) for effect in effects for key in EFFECT_FIT_PARAMS.get(effect, []))


def joint_refit(trial: Trial, fit_episodes: Episodes, objective: Objective, held: Starts, settings: FitSettings) -> Trial:
    """The trial's model with every chosen effect and the motor refitted together (a round's trials
    hold the earlier effects fixed, for speed); the refit is kept when it fits better."""
    model = fit_model(trial.model.name, trial.model.params, fit_episodes, settings, trial.model.observer_gain, objective)
    if model.fit_result.cost >= trial.model.fit_result.cost:
        return trial
    new = scored(model, held)
    return replace(trial, model=model, episode_errors=new.episode_errors, errors=new.errors)


PAIR_CANDIDATES = 5
"""A round's best candidates (by penalised gain, significant or undecided) whose pairs are fitted together."""


def best_pair(trials: list[Trial], winner: Trial | None, before: Trial, fit_episodes: Episodes,
              objective: Objective, held: Starts, fit_settings: FitSettings, settings: SelectSettings,
              whole: Trial, hold: tuple[str, ...] = (), log=print) -> tuple[Trial, Trial] | None:
    """The small-set search of forward selection: two effects missing at once each take part of the
    gap, and alone the larger often takes the other's share too (friction standing in for a dead zone
    beside a periodic torque), so the round's one winner and the effect found on top of it are not
    the best pair. The round's best candidates are fitted in pairs, all parameters together; a pair
    counts when it beats each of its members alone significantly (on the gap each leaves), and every
    other candidate alone and the round's winner; the best such pair by held-out error less its
    penalty is returned as (its first member alone, the pair as the second member's trial), the
    member that gains more alone first. The earlier rounds' effects ``hold`` stay fixed in the pairs'
    fits, as in the trials'; the chosen pair is refitted with them."""
    pool = [t for t in trials if t.status in ("significant", "undecided")][:PAIR_CANDIDATES]
    found = []
    for index, a in enumerate(pool):
        for b in pool[index + 1:]:
            pair = fit_pair(a, b, fit_episodes, objective, held, fit_settings, hold)
            # every candidate alone, the winner too: a pair that one effect explains as well is not needed
            others = {t.effect: t for t in [*pool, winner] if t is not None and t.effect not in (a.effect, b.effect)}
            beats = [a, b, *others.values()]
            verdicts = []
            for alone in beats:
                check = Trial(b.effect, pair.model, pair.episode_errors, pair.errors,
                              a.n_params + b.n_params - alone.n_params)
                judge(check, alone, settings, whole)
                verdicts.append(check)
            both = all(v.status == "significant" for v in verdicts)
            log(f"gap: {a.effect} and {b.effect} together: " + ", ".join(
                f"{100 * v.improvement:+.1f}% [{100 * v.ci[0]:+.1f}, {100 * v.ci[1]:+.1f}] beyond {alone.effect} alone"
                for v, alone in zip(verdicts, beats)) + (": both found" if both else ""))
            if both:
                judge(pair, before, settings, whole)
                found.append((a, pair, verdicts))
    if not found:
        return None
    a, pair, verdicts = max(found, key=lambda entry: entry[1].improvement
                            - settings.penalty_per_parameter * (entry[0].n_params + entry[1].n_params))
    if hold:
        pair = joint_refit(pair, fit_episodes, objective, held, fit_settings)
    judge(pair, a, settings, whole)
    pair.notes.append(f"found as a pair with {a.effect}: together they close {100 * verdicts[0].improvement:.0f} % "
                      f"[{100 * verdicts[0].ci[0]:.0f}, {100 * verdicts[0].ci[1]:.0f}] of the gap {a.effect} leaves "
                      f"and {100 * verdicts[1].improvement:.0f} % of the gap {pair.effect} leaves alone")
    return a, pair


def fit_pair(a: Trial, b: Trial, fit_episodes: Episodes, objective: Objective, held: Starts,
             fit_settings: FitSettings, hold: tuple[str, ...] = ()) -> Trial:
    """``b`` added to ``a``'s model (from ``b``'s fitted values), both and the motor refitted together
    (the effects ``hold`` fixed). The pair holds each member alone (the other at its fitted strength
    or at none), so a fit that ends above a member's own fitting cost has lost its way: it is redone
    from the other side, ``a`` added to ``b``'s model, and the lower cost wins."""
    model = _fit_onto(a, b, fit_episodes, objective, fit_settings, hold)
    if model.fit_result.cost > min(a.model.fit_result.cost, b.model.fit_result.cost):
        other = _fit_onto(b, a, fit_episodes, objective, fit_settings, hold)
        model = min([model, other], key=lambda m: m.fit_result.cost)
    return scored(model, held, b.effect, b.n_params)


def _fit_onto(base: Trial, added: Trial, fit_episodes: Episodes, objective: Objective, fit_settings: FitSettings,
              hold: tuple[str, ...]) -> Model:
    values = {k: v for k, v in added.model.params.effects[added.effect].items() if k != "enabled"}
    start = base.model.params.with_values(**{added.effect: values}).with_effects(on=[added.effect])
    return fit_model(f"{base.model.name} + {added.effect}", start, fit_episodes, fit_settings,
                     base.model.observer_gain, objective, fixed=held_parameters(hold))


@dataclass
class Settled:
    """A pair after its members met their look-alikes: (first alone, the pair), and any tie left."""

    first: Trial
    both: Trial
    tied_with: list[str]
    tie_reason: str


def settle_members(first: Trial, both: Trial, trials: list[Trial], fit_episodes: Episodes, objective: Objective,
                   held: Starts, fit_settings: FitSettings, settings: SelectSettings, whole: Trial,
                   hold: tuple[str, ...] = (), log=print, seen: frozenset = frozenset()) -> Settled:
    """Each member of the pair (``first`` alone, ``both`` the pair) against the round's candidates of its
    look-alike group, each fitted with the same partner: ``lookalike.decide`` on the
    two pairs' held-out errors where the look-alikes part ways. A look-alike the telling starts favour
    replaces the member, and the new pair is settled in turn: its other member may meet the one just
    replaced (friction paired with a tyre twist, the friction replaced by chain slack: the twist then
    meets the friction beside the slack); a pair already settled (``seen``) is not gone back to. Two
    pairs the data cannot tell apart are a tie (the member stays named, the look-alike is reported
    with the reason and the experiment that would settle it)."""
    seen = seen | {frozenset((first.effect, both.effect))}
    alone = {t.effect: t for t in trials}
    ties: list[str] = []
    reasons: list[str] = []
    for member in (first.effect, both.effect):
        partner = alone.get(both.effect if member == first.effect else first.effect)
        if partner is None:
            continue
        # every look-alike, whatever it gained alone: a lock that gains nothing on top of the round's base
        # may explain, beside the partner, what the member does
        rivals = [t for t in trials if groups_of(member, t.effect) and t.effect not in (first.effect, both.effect)
                  and frozenset((partner.effect, t.effect)) not in seen]
        for rival in rivals:
            swapped = fit_pair(partner, rival, fit_episodes, objective, held, fit_settings, hold)
            judge(swapped, partner, settings, whole)
            if swapped.status != "significant":
                log(f"gap: pair look-alikes: {rival.effect} beside {partner.effect} "
                    f"{100 * swapped.improvement:+.1f}% [{100 * swapped.ci[0]:+.1f}, {100 * swapped.ci[1]:+.1f}]: "
                    f"no alternative to {member}")
                continue
            mine = Trial(member, both.model, both.episode_errors, both.errors, both.n_params)
            theirs = Trial(rival.effect, swapped.model, swapped.episode_errors, swapped.errors, swapped.n_params)
            decision = decide(mine, theirs, held, settings)
            if decision is not None and decision.winner == rival.effect:  # the look-alike takes the member's place
                log(f"gap: pair look-alikes: {decision.sentence}")
                if hold:
                    swapped = joint_refit(swapped, fit_episodes, objective, held, fit_settings)
                    judge(swapped, partner, settings, whole)
                swapped.notes.append(f"found as a pair with {partner.effect}; {decision.sentence}")
                return settle_members(partner, swapped, trials, fit_episodes, objective, held, fit_settings,
                                      settings, whole, hold, log, seen)
            if decision is not None and decision.winner == member:
                log(f"gap: pair look-alikes: {decision.sentence}")
                (first if member == first.effect else both).notes.append(decision.sentence)
            elif tied(mine, theirs, partner.episode_errors, settings):
                ties.append(rival.effect)
                reasons.append(tie_reason(mine, [theirs], held, partner.episode_errors, settings))
                log(f"gap: pair look-alikes: {member} and {rival.effect}, each beside {partner.effect}, are tied")
    return Settled(first, both, ties, "; ".join(reasons))
