"""Judging a candidate effect held out: its improvement as a share of a gap, with a bootstrap interval
over held-out episodes (errors within an episode are correlated; episodes are the independent units).

* **significant**: the lower end of the interval clears ``min_gain`` plus the effect's penalty;
* **undecided**: the estimate clears that bar but the interval's lower end does not ("cannot
  decide", with the held-out episodes needed for the interval to clear it: it narrows as one over
  the square root of the episodes);
* **no gain** otherwise; two significant effects are **tied** when the interval of the paired
  difference of their held-out errors holds zero.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from simulator.gap.models import METRICS, Model, Starts, combined, squared_errors
from simulator.plant import PlantParams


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
    min_share_of_whole: float = 0.01
    """From the second effect on, gains are shares of the gap that remains; an effect must also
    close at least this share of the simulator's whole gap (crumbs of a closed gap are no finding)."""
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
    share_of_whole: float = 0.0
    """The drop in held-out error as a share of the simulator's whole gap (= improvement in round 1)."""
    notes: list = field(default_factory=list)
    """Sentences on how it was decided against a look-alike."""

    def params_dict(self) -> dict:
        return fitted_values(self.model.params, self.effect)


MOTOR_SHOWN = ("speed_per_volt", "time_constant_s", "electrical_time_constant_s")
"""The refitted motor's values a report gives beside an effect's: its gain, its time constant and its coil lag."""


def motor_values(params: PlantParams) -> dict:
    """The motor's values a report gives (``MOTOR_SHOWN``)."""
    return {k: params.motor[k] for k in MOTOR_SHOWN}


def fitted_values(params: PlantParams, effect: str) -> dict:
    """An effect's fitted values in ``params``, with the refitted motor's under "motor"."""
    out = {k: v for k, v in params.effects[effect].items() if k != "enabled"}
    out["motor"] = motor_values(params)
    return out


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


def scored(model: Model, held: Starts, effect: str = "", n_params: int = 0) -> Trial:
    """``model`` scored on the held-out starts, as a trial of ``effect`` (none: the model itself)."""
    errors = squared_errors(model, held)
    return Trial(effect, model, per_episode(combined(errors), held), errors, n_params)


def judge(trial: Trial, before: Trial, settings: SelectSettings, whole: Trial | None = None) -> None:
    """Improvement, interval and status of ``trial`` against the model ``before`` it, as a share of
    the gap that one leaves; ``whole`` (the simulator itself, from the second round on) sets the
    floor ``min_share_of_whole``: once the gap is closed down to the recording's noise, a further
    effect that halves the crumbs is no finding. The floor counts at each horizon
    (``share_at_best_horizon``): a gross effect (a lock the simulator runs through) makes the whole
    50-step gap huge, and what the next effect closes is then crumbs of that one horizon alone."""
    trial.improvement, low, high = bootstrap_ratio(trial.episode_errors, before.episode_errors, settings)
    whole = before if whole is None else whole
    gap = before.episode_errors.sum() - trial.episode_errors.sum()
    trial.share_of_whole = float(gap / max(whole.episode_errors.sum(), 1e-300))
    trial.ci = (low, high)
    bar = settings.min_gain + settings.penalty_per_parameter * trial.n_params
    enough = max(trial.share_of_whole, share_at_best_horizon(trial, before, whole)) >= settings.min_share_of_whole
    if low > bar and enough:
        trial.status = "significant"
    elif trial.improvement > bar and enough:
        trial.status = "undecided"
        # the interval's half-width shrinks as 1/sqrt(n): n' = n ((estimate - low) / (estimate - bar))^2
        n = len(before.episode_errors)
        trial.need_more_episodes = max(1, math.ceil(n * ((trial.improvement - low) / (trial.improvement - bar)) ** 2) - n)
    else:
        trial.status = "no gain"


def share_at_best_horizon(trial: Trial, before: Trial, whole: Trial) -> float:
    """The largest share of the whole gap ``trial`` closes at one horizon (``models.METRICS``); 0 where a
    trial holds no per-horizon errors."""
    if not (trial.errors and before.errors and whole.errors):
        return 0.0
    return max(float((before.errors[m].sum() - trial.errors[m].sum()) / max(whole.errors[m].sum(), 1e-300))
               for m in METRICS)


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


