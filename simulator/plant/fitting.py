"""Least-squares fit of the plant's parameters to recorded episodes by simulated rollouts.

The objective is open-loop prediction error: from sampled recorded states (hidden state from
warm-up, see ``fidelity``) the plant replays the recorded voltages; residuals are position
errors at several horizons, each divided by sqrt(horizon) so one-step and 50-step errors
weigh comparably (the one-step residual a further ``ONE_STEP_WEIGHT`` times). Parameters are fitted in [0, 1]-normalised coordinates within ``FIT_RANGES``
with scipy's bounded trust-region least squares (finite-difference Jacobian).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np
from scipy.optimize import least_squares

from simulator.plant.effects import PlantParams
from simulator.plant.fidelity import DEFAULT_WARMUP, Episodes, physics_rollout

FIT_RANGES: dict[tuple[str, str], tuple[float, float]] = {
    ("motor", "speed_per_volt"): (0.2, 20.0),
    ("motor", "time_constant_s"): (0.003, 0.4),
    ("motor", "electrical_time_constant_s"): (0.0, 0.1),
    ("dead_zone", "width"): (0.0, 0.6),
    ("coulomb_friction", "kinetic"): (0.0, 60.0),
    ("coulomb_friction", "breakaway"): (0.0, 60.0),  # fitted as the excess over kinetic
    ("coulomb_friction", "stribeck_speed"): (0.0, 10.0),
    ("viscous_friction", "coefficient"): (0.0, 60.0),
    ("backlash", "width"): (0.0, 0.03),
    ("saturation", "limit"): (0.3, 1.0),
    ("cogging", "amplitude"): (0.0, 30.0),
    ("cogging", "phase"): (-np.pi, np.pi),
    ("spring_load", "stiffness"): (0.0, 200.0),
    ("spring_load", "centre"): (-0.3, 0.3),  # not fitted by default: see PRIOR_FIXED
    ("spring_load", "cubic"): (0.0, 500.0),
    ("tyre_windup", "stiffness"): (0.0, 20000.0),
    ("tyre_windup", "limit"): (0.0, 40.0),
    ("end_stop", "position"): (0.2, 0.9),
    ("end_stop", "stiffness"): (0.0, 2000.0),
    ("end_stop", "centre"): (-0.3, 0.3),  # not fitted by default: see PRIOR_FIXED
    ("current_limit", "time_constant_s"): (0.02, 3.0),
    ("current_limit", "coefficient"): (0.0, 2.0),
    ("thermal_drift", "time_constant_s"): (3.0, 600.0),
    ("thermal_drift", "coefficient"): (0.0, 2.0),
    ("latency", "fraction"): (0.0, 0.99),
    ("observer", "gain"): (0.0, 3.0),
}
"""(group, parameter) -> search range; 'observer' is the warm-up's speed correction, not the plant."""

EFFECT_FIT_PARAMS: dict[str, list[str]] = {
    "dead_zone": ["width"], "coulomb_friction": ["kinetic", "breakaway", "stribeck_speed"], "viscous_friction": ["coefficient"],
    "backlash": ["width"], "latency": ["fraction"], "saturation": ["limit"], "cogging": ["amplitude", "phase"],
    "spring_load": ["stiffness", "centre", "cubic"], "tyre_windup": ["stiffness", "limit"],
    "end_stop": ["position", "stiffness", "centre"], "current_limit": ["coefficient", "time_constant_s"],
    "thermal_drift": ["coefficient", "time_constant_s"],
}
"""Continuous parameters fitted for each enabled effect (latency, cogging frequency and the
encoder effects are chosen by search or from the data, not by least squares)."""

PRIOR_FIXED = (("spring_load", "centre"), ("end_stop", "centre"))
"""Held at their given values unless asked: position 0 is straight ahead, where the tyres'
self-aligning pull vanishes and about which the steering lock is symmetric; a fitted centre
follows each session's own drift (sessions' mean positions differ by 0.1 rev) and made held-out
sessions worse."""

SHORT_HORIZONS = (1, 2, 3, 5, 10)
ONE_STEP_WEIGHT = 3.0
"""Extra weight on the one-step residual: the learner's transitions are one step each."""
LONG_HORIZONS = (15, 25, 35, 50)


@dataclass
class FitResult:
    params: PlantParams
    observer_gain: float
    cost: float
    """Mean squared weighted residual on the fitting starts."""
    evaluations: int
    names: tuple[tuple[str, str], ...] = ()
    """The fitted (group, parameter) pairs, in the order of ``standard_errors``."""
    standard_errors: tuple[float, ...] = ()
    """Approximate 1-sigma errors of those parameters (from the Jacobian at the solution; residuals of
    one episode are correlated, so these understate the spread between independent recordings)."""


class Objective:
    """Weighted rollout residuals of a parameter set on a fixed sample of recorded starts."""

    def __init__(self, episodes: Episodes, short_starts: int = 2000, long_starts: int = 1000, seed: int = 0,
                 warmup: int = DEFAULT_WARMUP, one_step_weight: float = ONE_STEP_WEIGHT):
        rng = np.random.default_rng(seed)
        self.episodes = episodes
        self.warmup = warmup
        self.one_step_weight = one_step_weight
        self.samples = []
        for count, horizons in ((short_starts, SHORT_HORIZONS), (long_starts, LONG_HORIZONS)):
            rows, steps = episodes.starts(max(horizons))
            if len(rows) == 0:
                continue
            if len(rows) > count:
                keep = np.sort(rng.choice(len(rows), count, replace=False))
                rows, steps = rows[keep], steps[keep]
            truth = episodes.pos[rows[:, None], steps[:, None] + episodes.pad + np.array(horizons)]
            self.samples.append((rows, steps, horizons, truth))
        if not self.samples:
            raise ValueError("no recorded episode is long enough to fit on")
        self.evaluations = 0

    def residuals(self, params: PlantParams, observer_gain: float) -> np.ndarray:
        self.evaluations += 1
        out = []
        for rows, steps, horizons, truth in self.samples:
            predicted = physics_rollout(params, self.episodes, rows, steps, max(horizons), self.warmup, observer_gain)
            chosen = predicted[:, np.array(horizons) - 1]
            weights = np.where(np.array(horizons) == 1, self.one_step_weight, 1.0) / np.sqrt(np.array(horizons))
            out.append(((chosen - truth) * weights).ravel())
        return np.concatenate(out)


def free_parameters(params: PlantParams, fit_observer: bool = True) -> list[tuple[str, str]]:
    """The (group, key) pairs least squares adjusts for the enabled effects (and the motor's coil lag
    when it starts above 0)."""
    names = [("motor", "speed_per_volt"), ("motor", "time_constant_s")]
    if params.motor["electrical_time_constant_s"] > 0:
        names.append(("motor", "electrical_time_constant_s"))
    for effect, keys in EFFECT_FIT_PARAMS.items():
        if params.enabled(effect):
            names.extend((effect, key) for key in keys)
    if fit_observer:
        names.append(("observer", "gain"))
    return names


def _read(params: PlantParams, observer_gain: float, name: tuple[str, str]) -> float:
    group, key = name
    if group == "observer":
        return observer_gain
    if group == "motor":
        return params.motor[key]
    if name == ("coulomb_friction", "breakaway"):
        return params.value(group, key) - params.value(group, "kinetic")
    return params.value(group, key)


def _write(params: PlantParams, values: dict[tuple[str, str], float]) -> tuple[PlantParams, float | None]:
    changes: dict[str, dict[str, float]] = {}
    gain = None
    for (group, key), value in values.items():
        if group == "observer":
            gain = value
            continue
        changes.setdefault(group, {})[key] = float(value)
    if "coulomb_friction" in changes and "breakaway" in changes["coulomb_friction"]:
        friction = changes["coulomb_friction"]
        kinetic = friction.get("kinetic", params.value("coulomb_friction", "kinetic"))
        friction["breakaway"] = kinetic + friction["breakaway"]
    return params.with_values(**changes), gain


def fit(params: PlantParams, objective: Objective, observer_gain: float = 1.0, max_evaluations: int = 40,
        fit_observer: bool = True, fixed: Iterable[tuple[str, str]] = PRIOR_FIXED,
        ranges: dict[tuple[str, str], tuple[float, float]] | None = None) -> FitResult:
    """Adjust the enabled effects' continuous parameters (and the observer gain) to the objective.

    ``max_evaluations`` bounds least squares' own evaluations; each Jacobian costs one more
    rollout per free parameter. ``fixed`` names (group, parameter) pairs to leave as they are
    (by default ``PRIOR_FIXED``); ``ranges`` overrides ``FIT_RANGES`` for some of them.
    """
    fixed = set(fixed)
    bounds = {**FIT_RANGES, **(ranges or {})}
    names = [name for name in free_parameters(params, fit_observer) if name not in fixed]
    low = np.array([bounds[n][0] for n in names])
    high = np.array([bounds[n][1] for n in names])
    start = np.array([_read(params, observer_gain, n) for n in names])
    z0 = np.clip((start - low) / (high - low), 0.0, 1.0)
    start_evaluations = objective.evaluations

    def unpack(z: np.ndarray) -> tuple[PlantParams, float]:
        values = dict(zip(names, low + np.clip(z, 0.0, 1.0) * (high - low)))
        new, gain = _write(params, values)
        return new, observer_gain if gain is None else gain

    def residuals(z: np.ndarray) -> np.ndarray:
        new, gain = unpack(z)
        return objective.residuals(new, gain)

    solution = least_squares(residuals, z0, bounds=(0.0, 1.0), diff_step=2e-3, x_scale=1.0,
                             max_nfev=max_evaluations, method="trf")
    new, gain = unpack(solution.x)
    return FitResult(new, gain, float(np.mean(solution.fun ** 2)), objective.evaluations - start_evaluations,
                     tuple(names), tuple(_standard_errors(solution, high - low)))


def _standard_errors(solution, widths: np.ndarray) -> np.ndarray:
    """Gauss-Newton 1-sigma errors: sqrt(diag((J^T J)^-1) * residual variance), in parameter units."""
    jacobian = np.atleast_2d(solution.jac)
    dof = max(len(solution.fun) - jacobian.shape[1], 1)
    variance = float(np.sum(solution.fun ** 2)) / dof
    covariance = np.linalg.pinv(jacobian.T @ jacobian) * variance
    return np.sqrt(np.clip(np.diag(covariance), 0.0, None)) * widths
