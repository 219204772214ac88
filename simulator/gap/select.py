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
  held-out errors holds zero: the data cannot tell them apart, and the reason is reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from simulator.gap.models import (
    FitSettings,
    Model,
    Starts,
    combined,
    fit_model,
    squared_errors,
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


@dataclass(frozen=True)
class SelectSettings:
    """How effects are judged."""

    penalty_per_parameter: float = 0.01
    """Relative improvement each fitted parameter of an effect must pay for (an Occam penalty)."""
    min_gain: float = 0.02
    """Relative held-out improvement, beyond the penalty, that counts as a real gain."""
    bootstrap: int = 400
    """Bootstrap resamples of held-out episodes."""
    confidence: float = 0.9
    """Two-sided level of the bootstrap intervals."""
    max_effects: int = 3
    """Forward selection adds at most this many effects."""
    seed: int = 0
    """Seeds the bootstrap."""


@dataclass
class Trial:
    """One candidate effect added to a model, fitted and scored."""

    effect: str
    model: Model
    episode_errors: np.ndarray
    """Per held-out episode: summed combined squared error."""
    errors: dict[str, np.ndarray]
    n_params: int
    improvement: float = 0.0
    ci: tuple[float, float] = (0.0, 0.0)
    status: str = ""
    """significant, undecided or no gain."""
    need_more_episodes: int | None = None

    def params_dict(self) -> dict:
        out = {k: v for k, v in self.model.params.effects[self.effect].items() if k != "enabled"}
        out["motor"] = {k: self.model.params.motor[k] for k in ("speed_per_volt", "time_constant_s")}
        return out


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
    pruned_model: Model | None = None

    @property
    def chosen(self) -> list[str]:
        return [r.winner.effect for r in self.rounds if r.winner is not None and r.winner.effect not in self.dropped]

    @property
    def final(self) -> Model:
        if self.pruned_model is not None:
            return self.pruned_model
        last = [r.winner.model for r in self.rounds if r.winner is not None]
        return last[-1] if last else self.rounds[0].before


def candidates(model: Model) -> tuple[list[str], dict[str, str]]:
    """Effects to try on ``model`` (those it lacks), and those left out with the reason."""
    excluded = {name: why for name, why in NOT_CANDIDATES.items() if not model.params.enabled(name)}
    names = [name for name in EFFECTS if name not in NOT_CANDIDATES and not model.params.enabled(name)]
    return names, excluded


def trial_starts(params: PlantParams, effect: str, fit_episodes: Episodes, reference: Model) -> list[PlantParams]:
    """Starting points for ``effect`` added to ``params``: plausible values, latency steps by search,
    the cogging period from the reference model's one-step residuals."""
    start = params.with_values(**{effect: STARTING_VALUES.get(effect, {})}).with_effects(on=[effect])
    if effect == "latency":
        return [params.with_values(latency={"enabled": True, "steps": s, "fraction": 0.0}) for s in LATENCY_STEPS]
    if effect == "cogging":
        return [start.with_values(cogging={"cycles_per_rev": float(_cogging_cycles(fit_episodes, reference))})]
    return [start]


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
              settings: FitSettings, base_cost: float) -> Trial:
    """``effect`` added to ``base`` (physics), fitted from each start; the lowest fitting cost wins.

    The base is the effect at zero strength, so a fit that ends above the base's cost has lost its way
    (least squares from one start finds a local minimum); it is redone from a weak start near the base.
    """
    starts = trial_starts(base.params, effect, fit_episodes, base)
    fits = [fit_model(f"{base.name} + {effect}", start, fit_episodes, settings, base.observer_gain, objective)
            for start in starts]
    best = min(fits, key=lambda m: m.fit_result.cost)
    if best.fit_result.cost > base_cost and effect in WEAK_STARTS:
        start = base.params.with_values(**{effect: WEAK_STARTS[effect]}).with_effects(on=[effect])
        retry = fit_model(f"{base.name} + {effect}", start, fit_episodes, settings, base.observer_gain, objective)
        best = min([best, retry], key=lambda m: m.fit_result.cost)
    errors = squared_errors(best, held)
    return Trial(effect, best, per_episode(combined(errors), held), errors, free_count(effect))


WEAK_STARTS = {
    "dead_zone": {"width": 0.01}, "coulomb_friction": {"kinetic": 0.5, "breakaway": 0.6, "stribeck_speed": 0.5},
    "backlash": {"width": 0.001}, "saturation": {"limit": 0.98}, "cogging": {"amplitude": 0.1},
    "spring_load": {"stiffness": 0.3, "cubic": 2.0}, "tyre_windup": {"stiffness": 30.0, "limit": 0.6},
    "end_stop": {"position": 0.8, "stiffness": 10.0}, "current_limit": {"coefficient": 0.1, "time_constant_s": 0.3},
    "thermal_drift": {"coefficient": 0.02, "time_constant_s": 60.0},
}
"""Starting values near the base (each effect almost vanishing) for the retry of a lost fit."""


def per_episode(values: np.ndarray, held: Starts) -> np.ndarray:
    sums = np.zeros(held.episodes.pos.shape[0])
    np.add.at(sums, held.rows, values)
    present = np.zeros(len(sums), dtype=bool)
    present[held.rows] = True
    return sums[present]


def bootstrap_ratio(after: np.ndarray, before: np.ndarray, settings: SelectSettings,
                    gap: np.ndarray | None = None) -> tuple[float, float, float]:
    """(sum(before) - sum(after)) / sum(gap) and its bootstrap interval over episodes (gap = before
    unless given)."""
    gap = before if gap is None else gap
    rng = np.random.default_rng(settings.seed)
    picks = rng.integers(0, len(before), (settings.bootstrap, len(before)))
    gain = (before[picks].sum(axis=1) - after[picks].sum(axis=1)) / np.maximum(gap[picks].sum(axis=1), 1e-300)
    tail = (1 - settings.confidence) / 2
    low, high = np.quantile(gain, [tail, 1 - tail])
    return float((before.sum() - after.sum()) / gap.sum()), float(low), float(high)


def judge(trial: Trial, before: np.ndarray, settings: SelectSettings, gap: np.ndarray | None = None) -> None:
    """Improvement, interval and status of one trial against the errors ``before`` it, as a share of
    ``gap`` (the simulator's whole gap, from the second round on: once the gap is closed down to the
    recording's noise, a further effect that halves the remainder is still no real gain)."""
    trial.improvement, low, high = bootstrap_ratio(trial.episode_errors, before, settings, gap)
    trial.ci = (low, high)
    bar = settings.min_gain + settings.penalty_per_parameter * trial.n_params
    if low > bar:
        trial.status = "significant"
    elif trial.improvement > bar:
        trial.status = "undecided"
        # the interval's half-width shrinks as 1/sqrt(n): n' = n ((estimate - low) / (estimate - bar))^2
        n = len(before)
        trial.need_more_episodes = max(1, math.ceil(n * ((trial.improvement - low) / (trial.improvement - bar)) ** 2) - n)
    else:
        trial.status = "no gain"


def penalised(trial: Trial, settings: SelectSettings) -> float:
    return trial.improvement - settings.penalty_per_parameter * trial.n_params


def tied(best: Trial, other: Trial, before: np.ndarray, settings: SelectSettings) -> bool:
    """Whether the paired difference of the two trials' held-out errors has an interval holding zero."""
    rng = np.random.default_rng(settings.seed + 1)
    picks = rng.integers(0, len(before), (settings.bootstrap, len(before)))
    difference = (other.episode_errors[picks].sum(axis=1) - best.episode_errors[picks].sum(axis=1)) / \
        before[picks].sum(axis=1)
    tail = (1 - settings.confidence) / 2
    low, high = np.quantile(difference, [tail, 1 - tail])
    return bool(low <= 0.0 <= high)


def select(reference: Model, fit_episodes: Episodes, held: Starts, fit_settings: FitSettings,
           settings: SelectSettings = SelectSettings(), log=print) -> Selection:
    """Forward selection of effects on the physics ``reference`` (the simulator itself when it is physics)."""
    objective = Objective(fit_episodes, fit_settings.short_starts, fit_settings.long_starts, seed=fit_settings.seed + 1)
    selection = Selection()
    current = reference
    gap = None
    for _ in range(settings.max_effects):
        names, excluded = candidates(current)
        selection.excluded.update(excluded)
        before = per_episode(combined(squared_errors(current, held)), held)
        gap = before if gap is None else gap
        base_cost = float(np.mean(objective.residuals(current.params, current.observer_gain) ** 2))
        trials = []
        for effect in names:
            trial = run_trial(current, effect, fit_episodes, objective, held, fit_settings, base_cost)
            judge(trial, before, settings, gap)
            log(f"gap: + {effect:<17} held-out improvement {100 * trial.improvement:+6.1f}% "
                f"[{100 * trial.ci[0]:+.1f}, {100 * trial.ci[1]:+.1f}] {trial.status}")
            trials.append(trial)
        trials.sort(key=lambda t: penalised(t, settings), reverse=True)
        significant = [t for t in trials if t.status == "significant"]
        winner = significant[0] if significant else None
        undecided = None if winner else next((t for t in trials if t.status == "undecided"), None)
        ties = [t for t in significant[1:] if tied(winner, t, before, settings)] if winner else []
        reason = tie_reason(winner, ties, held, before, settings) if ties else ""
        selection.rounds.append(Round(current, before, trials, winner, [t.effect for t in ties], reason, undecided))
        if winner is None or ties:
            break  # a tie is not guessed past: the next round would build on a coin toss
        current = winner.model
    if len(selection.chosen) > 1:
        prune(selection, fit_episodes, objective, held, fit_settings, settings, gap, log)
    return selection


def prune(selection: Selection, fit_episodes: Episodes, objective: Objective, held: Starts,
          fit_settings: FitSettings, settings: SelectSettings, gap: np.ndarray, log=print) -> None:
    """The backward half of stepwise selection: each chosen effect is taken out of the final model and
    the rest refitted; an effect whose removal costs no significant gain goes (an early pick that a
    later one explains better, e.g. friction standing in for a dead zone)."""
    for effect in list(selection.chosen):
        final = selection.final
        if len(selection.chosen) < 2:
            return
        without = fit_model(f"{final.name} - {effect}", final.params.with_effects(off=[effect]), fit_episodes,
                            fit_settings, final.observer_gain, objective)
        base = per_episode(combined(squared_errors(without, held)), held)
        check = Trial(effect, final, per_episode(combined(squared_errors(final, held)), held), {}, free_count(effect))
        judge(check, base, settings, gap)
        log(f"gap: - {effect:<17} held-out gain of keeping it {100 * check.improvement:+6.1f}% "
            f"[{100 * check.ci[0]:+.1f}, {100 * check.ci[1]:+.1f}] {'kept' if check.status == 'significant' else 'dropped'}")
        if check.status != "significant":
            selection.dropped.append(effect)
            selection.pruned_model = without


def tie_reason(best: Trial, ties: list[Trial], held: Starts, before: np.ndarray, settings: SelectSettings) -> str:
    """Why the data cannot tell the tied effects apart: the interval of their paired difference, how
    alike their predictions are, and (for known pairs) where they would differ but the recordings never go."""
    remaining = math.sqrt(np.mean(best.errors["rollout_50"]))
    a, _ = best.model.predict(held.episodes, held.rows, held.steps)
    parts = []
    for other in ties:
        b, _ = other.model.predict(held.episodes, held.rows, held.steps)
        apart = math.sqrt(np.mean((a[:, -1] - b[:, -1]) ** 2))
        difference = (other.episode_errors.sum() - best.episode_errors.sum()) / before.sum()
        alike = (f"their 50-step predictions are {apart:.4f} rev apart RMS against a remaining error of "
                 f"{remaining:.4f} rev, so they predict alike" if apart < 0.3 * remaining else
                 f"their 50-step predictions are {apart:.4f} rev apart RMS against a remaining error of "
                 f"{remaining:.4f} rev: they explain different starts, equally well overall")
        why = PAIR_REASONS.get(frozenset((best.effect, other.effect)))
        parts.append(f"{best.effect} and {other.effect}: held-out errors differ by {100 * difference:+.1f} % of the "
                     f"gap, within the bootstrap interval of no difference over {len(before)} held-out episodes; "
                     f"{alike}" + (f"; {why(held)}" if why else ""))
    return "; ".join(parts)


def _same_sign_share(held: Starts) -> str:
    episodes = held.episodes
    column = held.steps + episodes.pad
    moving = episodes.vel[held.rows, column + 1] != 0
    command = episodes.voltage[held.rows, column]
    shared = np.mean(np.sign(command[moving]) == np.sign(episodes.vel[held.rows, column + 1][moving]))
    return (f"the command and the motion share a sign in {100 * shared:.0f} % of the moving steps, where a dead "
            f"zone and Coulomb friction both take a fixed amount off the drive")


def _long_runs(held: Starts) -> str:
    lengths = held.episodes.length
    return (f"episodes last {np.median(lengths) * 0.02:.1f} s (median), so a slow gain sag and a fast cut-out "
            f"both act as one sag over an episode")


def _wide_positions(held: Starts) -> str:
    pos = np.abs(held.episodes.pos[held.rows, held.steps + held.episodes.pad])
    return (f"only {100 * np.mean(pos > 0.3):.0f} % of the starts lie beyond 0.3 rev, where a stiffening centring "
            f"pull and a steering-lock stop would part ways")


def _reversals(held: Starts) -> str:
    vel = held.episodes.vel[held.rows, held.steps + held.episodes.pad]
    return (f"both hold the wheel back after a reversal; the recorded speeds at the starts are {np.median(np.abs(vel)) * 11208:.0f} "
            f"counts/step (median), too slow to show a chain's abrupt take-up apart from a tyre's gradual twist")


PAIR_REASONS = {
    frozenset(("dead_zone", "coulomb_friction")): _same_sign_share,
    frozenset(("current_limit", "thermal_drift")): _long_runs,
    frozenset(("spring_load", "end_stop")): _wide_positions,
    frozenset(("backlash", "tyre_windup")): _reversals,
}
