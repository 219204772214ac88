"""Recalibration: refit only the parameters that drift between days, on a few episodes, in seconds.

The plant identified on some sessions predicts another day's wheel less well, not because the
mechanism changes but because a few numbers do (the motor's gain and time constant: the
battery, the chain's tension, the tyres' pressure). ``recalibrate`` keeps every effect and every
other value of a parameter file and refits only ``names`` (``DRIFTING`` by default) on the
given recording by the identification's least squares on open-loop rollouts
(``simulator.plant.fitting``), each value bounded to within a factor ``span`` of where it was.
A refit is used only once it has shown that it predicts episodes it was not fitted on better:
the episodes are dealt into folds, each fold is scored after a refit on the others, and the
values move (all the way, or half-way in log space, whichever scored better) only when that
held-out error falls by ``min_gain`` or more with a bootstrap interval above zero; else the file's
values are kept and the figures say why. A recording with fewer than ``min_long_episodes``
episodes of 51+ steps is kept as it is: its 50-step predictions could not be checked.

| function | what it does | cost (2 shared cores) |
|---|---|---|
| ``recalibrate(params, recording, names=DRIFTING)`` | the drifting values refitted and checked; returns ``(PlantParams, figures)`` | 3-15 s on 2,000-10,000 transitions (four fits of two parameters) |
| ``open_loop_rmse(model, recording)`` | ``{"one_step", "rollout_10", "rollout_50", "starts"}`` of a ``PlantParams`` or a ``KnnDynamics`` | 0.1-1 s |
| ``first_episodes(recording, fraction)`` | ``(first, rest)``: each session's first episodes and the others | - |
| ``last_episodes(recording, count)`` | the latest ``count`` episodes (a learner's window on the rows as they arrive) | - |

``figures``: ``names``, ``before`` and ``after`` (the values), ``accepted`` (whether they moved),
``shrinkage`` (0, 0.5 or 1), ``reason`` (a sentence), ``check`` (the held-out gain per shrinkage
with its interval), ``refitted`` (the full refit, when accepted), ``cost_before`` and ``cost_after``
(mean squared weighted rollout residual on the fitting starts), ``skipped`` (names whose effect
is off), ``evaluations``, ``seconds``, ``transitions``, ``episodes``. The returned parameters
carry them in ``notes["recalibrated"]``. A recording with no episode of at least ``MIN_STEPS``
steps, or a name that is no fitted parameter, is a ``RecalibrationError`` (a ``ValueError``).
Which parameters drift was measured, not assumed: see ``DRIFTING``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from protocol.golfcart import Recording
from simulator.knn import KnnDynamics
from simulator.plant.effects import PlantParams
from simulator.plant.fidelity import (
    DEFAULT_OBSERVER_GAIN,
    Episodes,
    build_episodes,
    evaluate,
    knn_rollout,
    physics_rollout,
)
from simulator.plant.fitting import FIT_RANGES, SHORT_HORIZONS, Objective, fit, free_parameters

DRIFTING: tuple[str, ...] = ("motor.speed_per_volt", "motor.time_constant_s")
"""What a recalibration refits by default: the motor's gain and time constant. Chosen on the
sessions a parameter file was identified on and on a second identification split (see
RESULTS.md, "Recalibration"), not on the sessions the recalibration is measured on."""

MIN_STEPS = max(SHORT_HORIZONS) + 1
"""Some episode must hold this many transitions for a rollout of the longest short horizon (the
15-50-step horizons are scored on the episodes long enough for them)."""


class RecalibrationError(ValueError):
    """A recording a recalibration cannot work from; the message says what is missing."""


def parameter_names(names: Sequence[str]) -> list[tuple[str, str]]:
    """``"motor.speed_per_volt"`` -> ``("motor", "speed_per_volt")``; unknown names are a RecalibrationError."""
    out = []
    for name in names:
        group, _, key = name.partition(".")
        if (group, key) not in FIT_RANGES or group == "observer":
            known = ", ".join(f"{g}.{k}" for g, k in FIT_RANGES if g != "observer")
            raise RecalibrationError(f"cannot recalibrate '{name}': not a fitted parameter; known: {known}")
        out.append((group, key))
    return out


@dataclass(frozen=True)
class RecalibrationSettings:
    """How hard a recalibration works and how sure it must be before it moves a value."""

    span: float = 3.0
    """Each value stays within [value / span, value * span] (and the identification's ranges)."""
    max_evaluations: int = 12
    """Least-squares evaluations per fit (each Jacobian costs one more per refitted parameter)."""
    short_starts: int = 600
    """Recorded starts scored at 1-10 steps."""
    long_starts: int = 300
    """Recorded starts scored at 15-50 steps."""
    folds: int = 3
    """Episodes are dealt into this many folds for the cross-validated check."""
    min_gain: float = 0.05
    """The refit must lower the held-out folds' error by at least this share..."""
    confidence: float = 0.9
    """...and by more than zero at the lower end of this two-sided bootstrap interval over episodes."""
    shrinkage: tuple[float, ...] = (0.5, 1.0)
    """How far toward the refitted values to go (1 = all the way; in log space), chosen by the check."""
    min_long_episodes: int = 3
    """Episodes of 51+ steps the recording must hold before a refit may move a value: without
    them its 50-step predictions cannot be checked (short episodes alone, e.g. the fast runs
    into the forbidden set that open a learning session, pull the gain where longer ones disagree)."""
    seed: int = 0


def recalibrate(params: PlantParams, recording: Recording, names: Sequence[str] = DRIFTING,
                settings: RecalibrationSettings = RecalibrationSettings()) -> tuple[PlantParams, dict]:
    """``params`` with only ``names`` refitted to ``recording`` (see the module docstring).

    The refit is checked before it is used: the recording's episodes are dealt into
    ``settings.folds`` folds, each fold scored after a refit on the others, and the values move
    only when that held-out error falls significantly (``min_gain``, ``confidence``); then as far
    toward the refit as the check found best (``shrinkage``). Otherwise ``params`` come back
    unchanged and ``figures["accepted"]`` is False with the reason. A parameter of an effect
    that is off is left out (``figures["skipped"]``). The observer gain of the warm-up is the
    file's (``notes["observer_gain"]``), not refitted.
    """
    began = time.perf_counter()
    wanted = parameter_names(names)
    enabled = set(free_parameters(params, fit_observer=False))
    skipped = {f"{g}.{k}": "its effect is off" for g, k in wanted if (g, k) not in enabled}
    chosen = [name for name in wanted if name in enabled]
    episodes = _episodes(recording)
    objective = Objective(episodes, settings.short_starts, settings.long_starts, seed=settings.seed + 1)
    gain = float(params.notes.get("observer_gain", DEFAULT_OBSERVER_GAIN))
    before_values = {f"{g}.{k}": _value(params, g, k) for g, k in chosen}
    cost_before = float(np.mean(objective.residuals(params, gain) ** 2))
    figures: dict = {"names": list(before_values), "skipped": skipped, "before": before_values,
                     "after": dict(before_values), "transitions": len(recording), "episodes": int(len(episodes.length)),
                     "cost_before": cost_before, "cost_after": cost_before, "accepted": False, "shrinkage": 0.0}
    if not chosen:
        figures.update(reason="nothing to refit", seconds=round(time.perf_counter() - began, 3))
        return params, figures
    ranges = _ranges(params, chosen, settings.span)
    fixed = enabled - set(chosen)

    def refit(part: Episodes | None) -> PlantParams:
        target = objective if part is None else Objective(part, settings.short_starts, settings.long_starts,
                                                          seed=settings.seed + 2)
        result = fit(params, target, gain, settings.max_evaluations, fit_observer=False, fixed=fixed, ranges=ranges)
        return result.params

    check = cross_check(params, episodes, refit, chosen, gain, settings)
    figures["check"] = check
    if check["shrinkage"] > 0:
        full = refit(None)
        moved = shrink_toward(params, full, chosen, check["shrinkage"])
        cost_after = float(np.mean(objective.residuals(moved, gain) ** 2))
        figures.update(accepted=True, shrinkage=check["shrinkage"], cost_after=cost_after,
                       after={f"{g}.{k}": _value(moved, g, k) for g, k in chosen},
                       refitted={f"{g}.{k}": _value(full, g, k) for g, k in chosen})
        params = moved
    figures.update(reason=check["reason"], evaluations=objective.evaluations,
                   seconds=round(time.perf_counter() - began, 3))
    notes = dict(params.notes)
    notes["recalibrated"] = figures
    return PlantParams(dict(params.motor), params.effects, notes), figures


def _episodes(recording: Recording) -> Episodes:
    episodes = build_episodes(recording) if len(recording) else None
    if episodes is None or episodes.length.max(initial=0) < MIN_STEPS:
        longest = 0 if episodes is None else int(episodes.length.max())
        raise RecalibrationError(f"{len(recording)} transitions, the longest episode {longest} steps: a "
                                 f"recalibration needs episodes of at least {MIN_STEPS} steps")
    return episodes


def _ranges(params: PlantParams, chosen: list[tuple[str, str]], span: float) -> dict:
    ranges = {}
    for group, key in chosen:
        value, (low, high) = _value(params, group, key), FIT_RANGES[(group, key)]
        if (group, key) == ("coulomb_friction", "breakaway"):  # fitted as the excess over kinetic
            value -= params.value("coulomb_friction", "kinetic")
        ranges[(group, key)] = (max(low, value / span), min(high, value * span)) if value > 0 else (low, high)
    return ranges


def shrink_toward(prior: PlantParams, refitted: PlantParams, chosen: list[tuple[str, str]], alpha: float) -> PlantParams:
    """``prior`` moved a share ``alpha`` of the way to ``refitted`` in log space (linearly for values at 0)."""
    changes: dict[str, dict[str, float]] = {}
    for group, key in chosen:
        a, b = _value(prior, group, key), _value(refitted, group, key)
        value = a * (b / a) ** alpha if a > 0 and b > 0 else a + alpha * (b - a)
        changes.setdefault(group, {})[key] = float(value)
    if "coulomb_friction" in changes:  # keep breakaway >= kinetic after the move
        friction = {**{k: prior.value("coulomb_friction", k) for k in ("kinetic", "breakaway")},
                    **changes["coulomb_friction"]}
        changes["coulomb_friction"]["breakaway"] = max(friction["breakaway"], friction["kinetic"])
    return prior.with_values(**changes)


def cross_check(params: PlantParams, episodes: Episodes, refit, chosen: list[tuple[str, str]], gain: float,
                settings: RecalibrationSettings) -> dict:
    """Held-out error of each fold after a refit on the others, per shrinkage, against ``params``;
    the shrinkage to use (0 = keep ``params``) and why."""
    count = len(episodes.length)
    folds = min(settings.folds, count)
    long_episodes = int(np.sum(episodes.length > 50))
    if long_episodes < settings.min_long_episodes:
        return {"shrinkage": 0.0, "reason": f"kept: {long_episodes} episode(s) of 51+ steps, fewer than the "
                                            f"{settings.min_long_episodes} needed to check a refit's 50-step predictions"}
    if folds < 2:
        return {"shrinkage": 0.0, "reason": f"{count} episode(s): too few to check a refit on episodes it did not see"}
    fold = np.zeros(count, dtype=int)  # long episodes dealt round the folds first, then the short ones
    order = np.r_[np.flatnonzero(episodes.length > 50), np.flatnonzero(episodes.length <= 50)]
    fold[order] = np.arange(count) % folds
    before = np.zeros(count)
    after = {alpha: np.zeros(count) for alpha in settings.shrinkage}
    for k in range(folds):
        train, held = _subset(episodes, fold != k), np.flatnonzero(fold == k)
        if train.length.max(initial=0) < MIN_STEPS or episodes.length[held].max(initial=0) <= max(SHORT_HORIZONS):
            return {"shrinkage": 0.0, "reason": "a fold lacks an episode long enough to fit or score"}
        refitted = refit(train)
        part = _subset(episodes, fold == k)
        before[held] = episode_costs(params, part, gain, settings.seed)
        for alpha in settings.shrinkage:
            after[alpha][held] = episode_costs(shrink_toward(params, refitted, chosen, alpha), part, gain, settings.seed)
    best = min(settings.shrinkage, key=lambda alpha: after[alpha].sum())
    rng = np.random.default_rng(settings.seed)
    picks = rng.integers(0, count, (400, count))
    gains = 1.0 - after[best][picks].sum(axis=1) / np.maximum(before[picks].sum(axis=1), 1e-300)
    tail = (1.0 - settings.confidence) / 2.0
    low, high = (float(x) for x in np.quantile(gains, [tail, 1.0 - tail]))
    estimate = 1.0 - after[best].sum() / max(before.sum(), 1e-300)
    out = {"held_out_gain": float(estimate), "ci": [low, high], "folds": folds, "best_shrinkage": best,
           "gain_by_shrinkage": {str(a): float(1.0 - after[a].sum() / max(before.sum(), 1e-300))
                                 for a in settings.shrinkage}}
    if estimate >= settings.min_gain and low > 0:
        out.update(shrinkage=best, reason=f"the refit lowers the held-out folds' error by {100 * estimate:.0f} % "
                                          f"[{100 * low:.0f}, {100 * high:.0f}]")
    else:
        out.update(shrinkage=0.0, reason=f"kept: the refit changes the held-out folds' error by {-100 * estimate:+.0f} % "
                                         f"[{-100 * high:+.0f}, {-100 * low:+.0f}], not a significant gain of "
                                         f"{100 * settings.min_gain:.0f} % or more")
    return out


def episode_costs(params: PlantParams, episodes: Episodes, gain: float, seed: int = 0,
                  short_starts: int = 2000, long_starts: int = 1000) -> np.ndarray:
    """Per episode: the summed squared weighted rollout residuals of the fitting objective."""
    objective = Objective(episodes, short_starts, long_starts, seed=seed + 7)
    sums = np.zeros(len(episodes.length))
    for rows, steps, horizons, truth in objective.samples:
        predicted = physics_rollout(params, episodes, rows, steps, max(horizons), observer_gain=gain)
        weights = np.where(np.array(horizons) == 1, objective.one_step_weight, 1.0) / np.sqrt(np.array(horizons))
        residual = (predicted[:, np.array(horizons) - 1] - truth) * weights
        np.add.at(sums, rows, np.sum(residual ** 2, axis=1))
    return sums


def _subset(episodes: Episodes, mask: np.ndarray) -> Episodes:
    return Episodes(episodes.pos[mask], episodes.voltage[mask], episodes.action[mask], episodes.length[mask],
                    episodes.approach[mask], episodes.pad)


def _value(params: PlantParams, group: str, key: str) -> float:
    return float(params.motor[key] if group == "motor" else params.value(group, key))


def open_loop_rmse(model: PlantParams | KnnDynamics, recording: Recording, max_starts: int | None = None,
                   seed: int = 0) -> dict[str, float]:
    """Next-velocity RMSE (rev/step) and open-loop position RMSE after 10 and 50 steps (rev) of
    ``model`` on every recorded start of ``recording`` with enough steps after it (``max_starts``
    caps them: a seeded subset); ``starts`` is how many 50-step starts were scored."""
    episodes = build_episodes(recording)
    if episodes.length.max(initial=0) < 50:
        raise RecalibrationError(f"{len(recording)} transitions, the longest episode {int(episodes.length.max())} "
                                 f"steps: a 50-step RMSE needs episodes of at least 50 steps")
    if isinstance(model, KnnDynamics):
        def predict(rows, steps, horizon):
            return knn_rollout(model, episodes, rows, steps, horizon)
    else:
        gain = float(model.notes.get("observer_gain", DEFAULT_OBSERVER_GAIN))

        def predict(rows, steps, horizon):
            return physics_rollout(model, episodes, rows, steps, horizon, observer_gain=gain)
    figures = evaluate(predict, episodes, horizons=(10, 50), max_starts=max_starts, seed=seed)
    starts = len(episodes.starts(50)[0])
    return {"one_step": figures["one_step_rmse"], "rollout_10": figures["rollout_10"],
            "rollout_50": figures["rollout_50"], "starts": min(starts, max_starts or starts)}


def last_episodes(recording: Recording, count: int) -> Recording:
    """The latest ``count`` episodes of ``recording`` (in row order), e.g. a learner's window on the cart's rows."""
    first = recording.episode_starts()
    if count >= len(first):
        return recording
    rows = np.zeros(len(recording), dtype=bool)
    rows[first[len(first) - count]:] = True
    return recording.select(rows)


def first_episodes(recording: Recording, fraction: float = 0.2, at_least: int = 1) -> tuple[Recording, Recording]:
    """(the first ``fraction`` of each session's episodes, at least ``at_least``; the rest)."""
    if not 0.0 < fraction < 1.0:
        raise RecalibrationError(f"fraction must lie strictly between 0 and 1, got {fraction}")
    first = recording.episode_starts()
    lengths = np.diff(np.r_[first, len(recording)])
    session = recording.session[first]
    early = np.zeros(len(first), dtype=bool)
    for index in np.unique(session):
        members = np.flatnonzero(session == index)
        early[members[:max(at_least, int(round(fraction * len(members))))]] = True
    rows = np.repeat(early, lengths)
    return recording.select(rows), recording.select(~rows)
