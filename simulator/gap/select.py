"""Which effect: each effect the model lacks is added, fitted on the fitting part, scored held out.

Effects are ranked by their held-out improvement (the drop in the combined squared error of
``models.combined``, as a share of the simulator's whole gap) less a penalty per fitted parameter; several are found by forward
selection, each round on top of the last winner, stopping when the best gain is not
significant. Significance and ties come from a bootstrap over held-out episodes (errors within
an episode are correlated; episodes are the independent units):

* an effect is **significant** when the lower end of its improvement's interval clears
  ``min_gain`` plus its penalty;
* **undecided** when its estimate clears that bar but the interval's lower end does not: the
  answer is then "cannot decide", with the held-out episodes needed for the interval to clear it
  (the interval narrows as one over the square root of the episodes);
* two significant effects are **tied** when the interval of the paired difference of their
  held-out errors holds zero: the data cannot tell them apart, and the reason is reported;
* a **pair** (``pairs.best_pair``): each round also fits its best candidates two at a time, all
  parameters together, and takes the best pair that beats each of its members and every other
  candidate alone significantly: two effects missing at once, which one at a time each take
  part of the other's share and so mislead the rounds after; each member then meets the
  round's candidates of its look-alike group beside the same partner (``pairs.settle_members``):
  replaced where the telling starts favour the look-alike, tied where they cannot tell;
* the **final look-alikes** (``swap_lookalikes``): with two effects or more, after the backward
  step, each chosen effect meets its look-alikes again beside the final partners (a partner found
  or pruned after the member's own check changes what the member must explain): replaced where the
  telling starts favour the look-alike, reported tied beside it where they cannot tell.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from simulator.gap.judge import (  # noqa: F401  (SelectSettings, Trial, tied: part of this module's face)
    SelectSettings,
    Trial,
    judge,
    penalised,
    scored,
    tied,
)
from simulator.gap.lookalike import GROUPS, decide, tie_reason
from simulator.gap.pairs import best_pair, held_parameters, joint_refit, settle_members
from simulator.gap.models import (
    FitSettings,
    Model,
    Starts,
    fit_model,
)
from simulator.plant import EFFECTS, PlantParams
from simulator.plant.fidelity import Episodes
from simulator.plant.fitting import EFFECT_FIT_PARAMS, Objective
from simulator.plant.identify import STARTING_VALUES

NOT_CANDIDATES = {
    "quantization": "read off the recordings (whole encoder counts), not a dynamics gap",
    "sensor_noise": "read off the recordings (jitter at rest), not a dynamics gap",
    "viscous_friction": "with a first-order motor its damping adds to 1/time_constant: one number, so the "
                        "refitted motor absorbs it exactly (it cannot be told apart from the time constant)",
}
"""Effects never added as candidates, and why."""

LATENCY_STEPS = (1, 2)
COGGING_CYCLES = np.arange(1, 81)


@dataclass
class Round:
    before: Model
    before_errors: np.ndarray
    """Per held-out episode: the summed combined squared error of ``before``."""
    trials: list[Trial]
    winner: Trial | None
    tied_with: list[str]
    tie_reason: str
    undecided: Trial | None


@dataclass
class Selection:
    rounds: list[Round] = field(default_factory=list)
    excluded: dict[str, str] = field(default_factory=dict)
    dropped: list[str] = field(default_factory=list)
    """Chosen in a forward round, taken out again by ``prune``."""
    swaps: dict[str, "Swap"] = field(default_factory=dict)
    """Chosen effects a look-alike replaced beside the final partners (``swap_lookalikes``), by the one replaced."""
    member_ties: dict[str, list[tuple[str, str]]] = field(default_factory=dict)
    """Chosen effects a look-alike explains as well beside the final partners (``swap_lookalikes``), by
    the member: (the look-alike, why the data cannot tell them apart and what would settle it)."""
    pruned_model: Model | None = None
    """The final model once ``prune`` or ``swap_lookalikes`` changed it."""
    taken_out: dict[str, tuple[Model, Trial]] = field(default_factory=dict)
    """Per chosen effect: (the final model it was taken out of, that model without it refitted and
    scored held out): ``taken_out`` fits each once for ``prune`` and ``swap_lookalikes``."""

    def chosen_so_far(self) -> list[str]:
        return [r.winner.effect for r in self.rounds if r.winner is not None]

    @property
    def chosen(self) -> list[str]:
        return [self.swaps[r.winner.effect].trial.effect if r.winner.effect in self.swaps else r.winner.effect
                for r in self.rounds if r.winner is not None and r.winner.effect not in self.dropped]

    @property
    def final(self) -> Model:
        if self.pruned_model is not None:
            return self.pruned_model
        last = [r.winner.model for r in self.rounds if r.winner is not None]
        return last[-1] if last else self.rounds[0].before


@dataclass
class Swap:
    """A look-alike in a chosen effect's place: its trial (the final model with it, judged against the
    final model without either) and the held-out errors of that model without either."""

    trial: Trial
    without_errors: np.ndarray


def candidates(model: Model) -> tuple[list[str], dict[str, str]]:
    """Effects to try on ``model`` (those it lacks), and those left out with the reason."""
    excluded = {name: why for name, why in NOT_CANDIDATES.items() if not model.params.enabled(name)}
    names = [name for name in EFFECTS if name not in NOT_CANDIDATES and not model.params.enabled(name)]
    return names, excluded


def trial_starts(params: PlantParams, effect: str, fit_episodes: Episodes, reference: Model) -> list[PlantParams]:
    """Starting points for ``effect`` added to ``params``: plausible values, latency steps by search,
    the cogging period from the reference model's one-step residuals, a threshold also at depths of the data."""
    start = params.with_values(**{effect: STARTING_VALUES.get(effect, {})}).with_effects(on=[effect])
    if effect == "latency":
        return [params.with_values(latency={"enabled": True, "steps": s, "fraction": 0.0}) for s in LATENCY_STEPS]
    if effect == "cogging":
        return [start.with_values(cogging={"cycles_per_rev": float(_cogging_cycles(fit_episodes, reference))})]
    if effect in THRESHOLDS:  # a threshold beyond every recorded value has no gradient, and one started past
        # the true one finds too little data beyond it to come back: also start at several depths of the data
        key, column = THRESHOLDS[effect]
        recorded = np.abs(getattr(fit_episodes, column))
        depths = np.quantile(recorded[recorded > 0], THRESHOLD_DEPTHS)
        return [start, *(start.with_values(**{effect: {key: float(d)}}) for d in depths if d < start.value(effect, key))]
    return [start]


THRESHOLDS = {"end_stop": ("position", "pos"), "saturation": ("limit", "voltage")}
"""Effects that act only beyond a threshold: the parameter and the recorded column it is a threshold on."""
THRESHOLD_DEPTHS = (0.5, 0.8, 0.95)
"""Quantiles of the recorded magnitudes a threshold's fit also starts from. Two self-test cases the
single start missed: a steering lock at 0.26 rev under the NFQ policy (from the 95 % depth, 0.35, the
fit gained 0.1 %; from the 80 % one, 0.29, 98 %), and a command limit of 0.49 under the random policy
(from the plausible 0.75: no gain)."""


def _cogging_cycles(episodes: Episodes, reference: Model, count: int = 1500) -> int:
    """The cycles per rev whose sine best explains the reference's one-step residuals against position."""
    rows, steps = episodes.starts(1)
    keep = np.random.default_rng(5).choice(len(rows), min(count, len(rows)), replace=False)
    rows, steps = rows[keep], steps[keep]
    _, predicted = reference.predict(episodes, rows, steps, 1)
    column = steps + episodes.pad
    residual = (episodes.pos[rows, column + 1] - episodes.pos[rows, column]) - predicted
    pos = episodes.pos[rows, column]
    power = [abs(np.mean(residual * np.exp(2j * np.pi * f * pos))) for f in COGGING_CYCLES]
    return int(COGGING_CYCLES[int(np.argmax(power))])


def free_count(effect: str) -> int:
    return {"latency": 1, "cogging": 3}.get(effect, len([k for k in EFFECT_FIT_PARAMS.get(effect, [])
                                                        if not k.endswith("centre")]))


def run_trial(base: Model, effect: str, fit_episodes: Episodes, objective: Objective, held: Starts,
              settings: FitSettings, base_cost: float, hold: tuple[str, ...] = ()) -> Trial:
    """``effect`` added to ``base`` (physics), fitted from each start; the lowest fitting cost wins.
    The parameters of the effects ``hold`` (those chosen in earlier rounds) stay as they are (the
    round's winner is refitted with them afterwards: ``joint_refit``).

    The base is the effect at zero strength, so a fit that ends above the base's cost has lost its way
    (least squares from one start finds a local minimum); it is redone from a weak start near the base.
    """
    fixed = held_parameters(hold)
    starts = trial_starts(base.params, effect, fit_episodes, base)
    fits = [fit_model(f"{base.name} + {effect}", start, fit_episodes, settings, base.observer_gain, objective,
                      fixed=fixed) for start in starts]
    best = min(fits, key=lambda m: m.fit_result.cost)
    if best.fit_result.cost > base_cost and effect in WEAK_STARTS:
        start = base.params.with_values(**{effect: WEAK_STARTS[effect]}).with_effects(on=[effect])
        retry = fit_model(f"{base.name} + {effect}", start, fit_episodes, settings, base.observer_gain, objective,
                          fixed=fixed)
        best = min([best, retry], key=lambda m: m.fit_result.cost)
    return scored(best, held, effect, free_count(effect))


WEAK_STARTS = {
    "dead_zone": {"width": 0.01}, "coulomb_friction": {"kinetic": 0.5, "breakaway": 0.6, "stribeck_speed": 0.5},
    "backlash": {"width": 0.001}, "saturation": {"limit": 0.98}, "cogging": {"amplitude": 0.1},
    "spring_load": {"stiffness": 0.3, "cubic": 2.0}, "tyre_windup": {"stiffness": 30.0, "limit": 0.6},
    "end_stop": {"position": 0.8, "stiffness": 10.0}, "current_limit": {"coefficient": 0.1, "time_constant_s": 0.3},
    "thermal_drift": {"coefficient": 0.02, "time_constant_s": 60.0},
}
"""Starting values near the base (each effect almost vanishing) for the retry of a lost fit."""


def select(reference: Model, fit_episodes: Episodes, held: Starts, fit_settings: FitSettings,
           settings: SelectSettings = SelectSettings(), log=print) -> Selection:
    """Forward selection of effects on the physics ``reference`` (the simulator itself when it is physics)."""
    objective = Objective(fit_episodes, fit_settings.short_starts, fit_settings.long_starts, seed=fit_settings.seed + 1)
    selection = Selection()
    current = reference
    whole = None
    while len(selection.chosen_so_far()) < settings.max_effects:
        names, excluded = candidates(current)
        selection.excluded.update(excluded)
        now = scored(current, held)
        before = now.episode_errors
        whole = now if whole is None else whole
        base_cost = float(np.mean(objective.residuals(current.params, current.observer_gain) ** 2))
        hold = tuple(selection.chosen_so_far())
        trials = []
        for effect in names:
            trial = run_trial(current, effect, fit_episodes, objective, held, fit_settings, base_cost, hold)
            judge(trial, now, settings, whole)
            log(f"gap: + {effect:<17} held-out improvement {100 * trial.improvement:+6.1f}% "
                f"[{100 * trial.ci[0]:+.1f}, {100 * trial.ci[1]:+.1f}] {trial.status}")
            trials.append(trial)
        trials.sort(key=lambda t: penalised(t, settings), reverse=True)
        winner, ties, reason = choose(trials, held, before, settings, log)
        undecided = None if winner else next((t for t in trials if t.status == "undecided"), None)
        if winner is not None and hold:
            winner = joint_refit(winner, fit_episodes, objective, held, fit_settings)
        pair = None
        if len(selection.chosen_so_far()) + 2 <= settings.max_effects:
            pair = best_pair(trials, winner, now, fit_episodes, objective, held, fit_settings, settings, whole,
                             hold, log)
        if pair is not None:  # two effects that each explain what the other leaves: both are found, in this order
            settled = settle_members(*pair, trials, fit_episodes, objective, held, fit_settings, settings, whole,
                                     hold, log)
            first, both = settled.first, settled.both
            selection.rounds.append(Round(current, before, trials, first, [], "", None))
            selection.rounds.append(Round(first.model, first.episode_errors, [both], both, settled.tied_with,
                                          settled.tie_reason, None))
            if settled.tied_with:
                break  # as after a single tie: the next round would build on a coin toss
            current = both.model
            continue
        selection.rounds.append(Round(current, before, trials, winner, [t.effect for t in ties], reason, undecided))
        if winner is None or ties:
            break  # a tie is not guessed past: the next round would build on a coin toss
        current = winner.model
    if len(selection.chosen) > 1:
        prune(selection, fit_episodes, objective, held, fit_settings, settings, whole, log)
    if len(selection.chosen) > 1:
        swap_lookalikes(selection, reference, fit_episodes, objective, held, fit_settings, settings, whole, log)
    return selection


def choose(trials: list[Trial], held: Starts, before: np.ndarray, settings: SelectSettings,
           log=print) -> tuple[Trial | None, list[Trial], str]:
    """The round's winner (the best significant trial, unless a look-alike's telling starts favour
    another that also gains: ``lookalike.decide``), the trials tied with it, and the tie's reason."""
    significant = [t for t in trials if t.status == "significant"]
    if not significant:
        return None, [], ""
    winner = significant[0]
    settled: set[str] = set()
    for other in [t for t in trials if t is not winner and t.status in ("significant", "undecided")]:
        if penalised(other, settings) < 0.5 * penalised(winner, settings):
            continue
        decision = decide(winner, other, held, settings)
        if decision is None or decision.winner is None:
            continue
        settled.add(other.effect if decision.winner == winner.effect else winner.effect)
        log(f"gap: look-alikes: {decision.sentence}")
        if decision.winner == other.effect and other.status == "significant":
            other.notes.append(decision.sentence)
            winner = other
        else:
            winner.notes.append(decision.sentence)
    ties = [t for t in significant if t is not winner and t.effect not in settled and winner.effect not in settled
            and tied(winner, t, before, settings)]
    reason = tie_reason(winner, ties, held, before, settings) if ties else ""
    return winner, ties, reason


def prune(selection: Selection, fit_episodes: Episodes, objective: Objective, held: Starts,
          fit_settings: FitSettings, settings: SelectSettings, whole: Trial, log=print) -> None:
    """The backward half of stepwise selection: each chosen effect is taken out of the final model and
    the rest refitted; an effect whose removal costs no significant gain goes (an early pick that a
    later one explains better, e.g. friction standing in for a dead zone)."""
    for effect in list(selection.chosen):
        final = selection.final
        if len(selection.chosen) < 2:
            return
        without = taken_out(selection, effect, fit_episodes, objective, held, fit_settings)
        check = scored(final, held, effect, free_count(effect))
        judge(check, without, settings, whole)
        log(f"gap: - {effect:<17} held-out gain of keeping it {100 * check.improvement:+6.1f}% "
            f"[{100 * check.ci[0]:+.1f}, {100 * check.ci[1]:+.1f}] {'kept' if check.status == 'significant' else 'dropped'}")
        if check.status != "significant":
            selection.dropped.append(effect)
            selection.pruned_model = without.model


def taken_out(selection: Selection, effect: str, fit_episodes: Episodes, objective: Objective, held: Starts,
              fit_settings: FitSettings) -> Trial:
    """The final model with ``effect`` taken out and the rest refitted, scored held out; fitted once per
    final model (``prune`` and ``swap_lookalikes`` both ask)."""
    final = selection.final
    cached = selection.taken_out.get(effect)
    if cached is None or cached[0] is not final:
        without = fit_model(f"{final.name} - {effect}", final.params.with_effects(off=[effect]), fit_episodes,
                            fit_settings, final.observer_gain, objective)
        cached = (final, scored(without, held))
        selection.taken_out[effect] = cached
    return cached[1]


def swap_lookalikes(selection: Selection, reference: Model, fit_episodes: Episodes, objective: Objective,
                    held: Starts, fit_settings: FitSettings, settings: SelectSettings, whole: Trial,
                    log=print) -> None:
    """Each chosen effect against its look-alikes beside the *final* partners. A round's look-alike check
    compares a member beside the partners of that round; a partner added or pruned later changes what
    the member must explain (a tyre twist standing in for chain slack beside a dead zone that friction
    later replaces), so with two effects or more the check is made again on the final set: the member
    is taken out, each look-alike not chosen fitted in its place with everything refitted, and a
    look-alike that earns its place (significant against the set without either) and that the telling
    starts favour (``lookalike.decide``) replaces the member; one they cannot tell from it, whose held-out
    errors tie with the member's, is reported beside it (``Selection.member_ties``), the member named."""
    for member in list(selection.chosen):
        final = selection.final
        chosen = selection.chosen
        rivals = [e for g in GROUPS if member in g.members for e in sorted(g.members)
                  if e not in chosen and e not in selection.dropped and e not in NOT_CANDIDATES
                  and not final.params.enabled(e)]
        if not rivals:
            continue
        mine = scored(final, held, member, free_count(member))
        without = taken_out(selection, member, fit_episodes, objective, held, fit_settings)
        for rival in dict.fromkeys(rivals):
            fits = [fit_model(f"{without.model.name} + {rival}", start, fit_episodes, fit_settings, final.observer_gain,
                              objective) for start in trial_starts(without.model.params, rival, fit_episodes, reference)]
            model = min(fits, key=lambda m: m.fit_result.cost)
            theirs = scored(model, held, rival, free_count(rival))
            judge(theirs, without, settings, whole)
            decision = decide(mine, theirs, held, settings) if theirs.status == "significant" else None
            log(f"gap: final look-alikes: {rival} in the place of {member}: held-out gain "
                f"{100 * theirs.improvement:+.1f}% [{100 * theirs.ci[0]:+.1f}, {100 * theirs.ci[1]:+.1f}] "
                f"{theirs.status}" + (f"; {decision.sentence}" if decision is not None else ""))
            if decision is not None and decision.winner is None and tied(mine, theirs, without.episode_errors, settings):
                reason = tie_reason(mine, [theirs], held, without.episode_errors, settings)
                selection.member_ties.setdefault(member, []).append((rival, reason))
                log(f"gap: final look-alikes: {member} and {rival}, each beside the final partners, are tied")
            if decision is None or decision.winner != rival:
                continue
            selection.member_ties.pop(member, None)  # the look-alike takes the place: the member's ties go with it
            theirs.notes.append(f"in the place of {member} beside {', '.join(e for e in chosen if e != member)}; "
                                f"{decision.sentence}")
            selection.swaps[member] = Swap(theirs, without.episode_errors)  # members come from the forward rounds
            selection.pruned_model = model
            break
