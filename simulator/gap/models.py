"""The simulator under test (``--sim``) and the physics models the diagnosis fits, behind one face.

A ``Model`` predicts, from recorded starts of held-out episodes, the next velocity and the
open-loop positions 1..H steps on. ``knn:FILES`` is the paper's 1-NN model built from other
files; ``physics`` the plant identified on the fitting part with only the base effects;
``physics:PARAMS`` a given parameter file.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from protocol.golfcart import Recording
from simulator.gap.data import HORIZON, GapError, load_real
from simulator.knn import KnnDynamics
from simulator.plant import EFFECTS, ParamsError, PlantParams, load_params
from simulator.plant.fidelity import (
    DEFAULT_OBSERVER_GAIN,
    Episodes,
    build_episodes,
    knn_rollout,
    physics_rollout,
)
from simulator.plant.fitting import PRIOR_FIXED, FitResult, Objective, fit
from simulator.plant.identify import STARTING_VALUES, encoder_effects

BASE_EFFECTS = ("viscous_friction", "saturation", "quantization")
"""What ``--sim physics`` starts from: a first-order motor with damping, a command limit, an encoder."""

METRICS = ("one_step", "rollout_10", "rollout_25", "rollout_50")

COIL_LAG_STARTS = (0.001, 0.003, 0.006)
"""Coil lags (s) the base motor's fit starts from; the lowest fitting cost wins. A lag started at 0 is
not fitted at all, and one start finds the nearest minimum: a motor whose drive lags by a few
milliseconds, fitted without it, had a stiff tyre wind-up stand in for the lag (10-12 % of a gap of
0.0025 rev: a null case answered wrong). The fit may take the lag to 0 where the data show none."""


@dataclass(frozen=True)
class FitSettings:
    """How hard each physics fit works (least squares over open-loop rollouts, ``simulator.plant.fitting``)."""

    short_starts: int = 600
    """Recorded starts of the fitting part scored at 1-10 steps."""
    long_starts: int = 300
    """Recorded starts of the fitting part scored at 15-50 steps."""
    max_evaluations: int = 30
    """Least-squares evaluations per fit (each Jacobian costs one more per free parameter)."""
    seed: int = 0
    """Seeds the choice of fitting starts."""


@dataclass
class Model:
    """A simulator that can be scored on recorded starts."""

    name: str
    params: PlantParams | None = None
    observer_gain: float = DEFAULT_OBSERVER_GAIN
    knn: KnnDynamics | None = None
    note: str = ""
    fit_result: FitResult | None = field(default=None, repr=False)

    @property
    def is_physics(self) -> bool:
        return self.params is not None

    def predict(self, episodes: Episodes, rows: np.ndarray, steps: np.ndarray,
                horizon: int = HORIZON) -> tuple[np.ndarray, np.ndarray]:
        """(S, horizon) positions after 1..horizon steps and (S,) predicted next velocities."""
        if self.knn is not None:
            positions, speeds = knn_rollout(self.knn, episodes, rows, steps, horizon)
            return positions, speeds[:, 0]
        positions = physics_rollout(self.params, episodes, rows, steps, horizon, observer_gain=self.observer_gain)
        return positions, positions[:, 0] - episodes.pos[rows, steps + episodes.pad]

    def distance(self, episodes: Episodes, rows: np.ndarray, steps: np.ndarray) -> np.ndarray | None:
        """How far each start is from the nearest recorded state the 1-NN model holds (None for physics)."""
        if self.knn is None:
            return None
        columns = steps + episodes.pad
        vel = episodes.vel[rows, columns].copy()
        vel[steps == 0] = 0.0
        states = np.stack([episodes.pos[rows, columns], vel, episodes.voltage[rows, columns]], axis=1)
        return self.knn.query(states, episodes.action[rows, columns])[1]


MIN_HELD_EPISODES = 2
"""Held-out episodes with a 50-step start that a diagnosis needs: its intervals come from a bootstrap
over episodes, and over one episode every resample is the same."""


@dataclass(frozen=True)
class Starts:
    """Held-out recorded starts with ``HORIZON`` recorded steps after them, and where each comes from."""

    episodes: Episodes
    rows: np.ndarray
    steps: np.ndarray
    session: np.ndarray
    """Per start: index of its session in the recording's sources."""
    episode_rank: np.ndarray
    """Per start: its episode's rank within its session (0 = the session's first)."""
    episodes_in_session: np.ndarray
    """Per start: how many episodes its session holds in this part."""

    @classmethod
    def of(cls, transitions: Recording, max_starts: int | None, seed: int = 0) -> "Starts":
        episodes = build_episodes(transitions)
        rows, steps = episodes.starts(HORIZON)
        if len(rows) == 0:
            raise GapError(f"--real: no held-out episode has {HORIZON + 1} recorded steps; longer episodes are needed")
        count = len(np.unique(rows))
        if count < MIN_HELD_EPISODES:  # the bootstrap's units: one gives an interval of width 0
            raise GapError(f"--real: only {count} held-out episode has {HORIZON + 1} recorded steps; the intervals "
                           f"need at least {MIN_HELD_EPISODES} (an interval over one episode is no interval): record "
                           f"longer episodes, or more of them")
        if max_starts is not None and len(rows) > max_starts:
            keep = np.sort(np.random.default_rng(seed).choice(len(rows), max_starts, replace=False))
            rows, steps = rows[keep], steps[keep]
        session = transitions.session[transitions.episode_starts()]
        rank = np.zeros(len(session), dtype=int)
        size = np.zeros(len(session), dtype=int)
        for index in np.unique(session):
            members = session == index
            rank[members] = np.arange(members.sum())
            size[members] = members.sum()
        return cls(episodes, rows, steps, session[rows], rank[rows], size[rows])

    def __len__(self) -> int:
        return len(self.rows)


def squared_errors(model: Model, starts: Starts) -> dict[str, np.ndarray]:
    """Per start: squared next-velocity error and squared position error after 10, 25 and 50 steps."""
    episodes, rows, steps = starts.episodes, starts.rows, starts.steps
    positions, next_vel = model.predict(episodes, rows, steps)
    column = steps + episodes.pad
    truth = episodes.pos[rows[:, None], column[:, None] + np.arange(1, HORIZON + 1)]
    recorded_vel = truth[:, 0] - episodes.pos[rows, column]
    out = {"one_step": (next_vel - recorded_vel) ** 2}
    for horizon in (10, 25, 50):
        out[f"rollout_{horizon}"] = (positions[:, horizon - 1] - truth[:, horizon - 1]) ** 2
    return out


def combined(errors: dict[str, np.ndarray]) -> np.ndarray:
    """One number per start that weighs the horizons comparably: each squared error over its horizon,
    the one-step one 3x (the weights ``simulator.plant.fitting`` fits with)."""
    return 9.0 * errors["one_step"] + sum(errors[f"rollout_{h}"] / h for h in (10, 25, 50))


def base_params(transitions: Recording, effects: tuple[str, ...]) -> PlantParams:
    """Starting parameters with ``effects`` on (the encoder's read off the recordings) and plausible values."""
    unknown = [name for name in effects if name not in EFFECTS]
    if unknown:
        raise GapError(f"--base: unknown effect '{unknown[0]}'; known: {', '.join(EFFECTS)}")
    params, _ = encoder_effects(transitions, PlantParams())
    params = params.with_values(**STARTING_VALUES)
    encoder = {"quantization", "sensor_noise"}
    on = [name for name in effects if name not in encoder]
    params = params.with_effects(on=on, off=[name for name in EFFECTS if name not in effects and name not in encoder])
    if "quantization" not in effects:
        params = params.with_effects(off=["quantization"])
    return params.with_values(latency={"steps": 0, "fraction": 0.0})


HELD_FIXED = (*PRIOR_FIXED, ("viscous_friction", "coefficient"))
"""Never fitted here: the centres (see ``fitting.PRIOR_FIXED``), and the viscous damping, which
with a first-order motor is one number with 1/time_constant (a flat direction slows least squares)."""


def fit_model(name: str, params: PlantParams, fit_episodes: Episodes, settings: FitSettings,
              observer_gain: float = DEFAULT_OBSERVER_GAIN, objective: Objective | None = None,
              fit_observer: bool = False, fixed: tuple[tuple[str, str], ...] = ()) -> Model:
    """The enabled effects' parameters (and the motor's) fitted to the fitting part, but ``fixed``;
    the warm-up's observer gain only when asked (once, for the simulator under test)."""
    objective = objective or fitting_objective(fit_episodes, settings)
    result = fit(params, objective, observer_gain, settings.max_evaluations, fit_observer=fit_observer,
                 fixed=(*HELD_FIXED, *fixed))
    return Model(name, result.params, result.observer_gain, fit_result=result)


def fitting_objective(fit_episodes: Episodes, settings: FitSettings) -> Objective:
    try:
        return Objective(fit_episodes, settings.short_starts, settings.long_starts, seed=settings.seed + 1)
    except ValueError as error:
        raise GapError(f"--real: the fitting part cannot be fitted on ({error})") from error


def simulator_under_test(spec: str, fit_part: Recording, real_files: list[str], base: tuple[str, ...],
                         settings: FitSettings) -> Model:
    """The model ``--sim`` names; a spec that names no usable model is a GapError naming ``--sim``."""
    kind, _, rest = spec.partition(":")
    if kind == "knn":
        files = [item for item in rest.split(",") if item] if rest else []
        if not files:
            raise GapError("--sim knn:FILES: name the .npz files the 1-NN model is built from, e.g. knn:a.npz,b.npz")
        overlap = {Path(f).resolve() for f in files} & {Path(f).resolve() for f in real_files}
        if overlap:
            raise GapError(f"--sim knn: {sorted(overlap)[0]} is also in --real; the 1-NN model must be built from "
                           f"other files, or it is judged on its own data")
        recorded = load_real(files, option="--sim knn")
        try:
            knn = KnnDynamics(recorded)
        except ValueError as error:
            raise GapError(f"--sim knn: {error}") from error
        return Model(f"1-NN over {len(recorded)} transitions ({len(recorded.sources)} files)", knn=knn)
    if kind == "physics" and rest:
        try:
            params = load_params(rest)
        except ParamsError as error:
            raise GapError(f"--sim physics:PARAMS: {error}") from error
        gain = float(params.notes.get("observer_gain", DEFAULT_OBSERVER_GAIN))
        return Model(f"physics plant {Path(rest).name}", params, gain, note="as given (not refitted)")
    if kind == "physics":
        params = base_params(fit_part, base)
        episodes = build_episodes(fit_part)
        fits = [fit_model(f"physics plant, base effects ({', '.join(base)})",
                          params.with_values(motor={"electrical_time_constant_s": lag}), episodes, settings,
                          fit_observer=True) for lag in COIL_LAG_STARTS]
        model = min(fits, key=lambda m: m.fit_result.cost)
        model.note = "identified on the fitting part"
        return model
    raise GapError(f"--sim: '{spec}' names no simulator; use knn:FILES, physics or physics:PARAMS")
