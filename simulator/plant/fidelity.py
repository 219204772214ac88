"""How well a simulator predicts held-out recordings: one-step velocity and open-loop rollouts.

Recorded episodes are laid out as padded arrays. A rollout starts from the recorded state at
step k of an episode and replays the recorded voltages (equivalently, the recorded actions)
for H steps without ever looking at the recording again; its error is predicted minus
recorded position after H steps. One-step error is the predicted minus recorded next velocity.

The physics plant has hidden state (motor speed, chain slack, stiction, latency buffer, tyre
twist, heat, over-current level) that a recorded (pos, vel, voltage) row does not hold. It is estimated by
**warm-up**: the plant is run over the ``warmup`` recorded steps before k, pulled onto the
recorded position after each step
(an observer: the position error also corrects the motor speed by ``observer_gain``); the
chain slack starts loaded on the side of the latest recorded motion; the tyres' grip point and
the coil's heat (``thermal_drift``) and the over-current level (``current_limit``) follow the recorded positions and commands from the
episode's start. Steps before an episode's start are the recorded start at rest with zero
command (the hardware let the wheel settle for half a second), so the warm-up never needs data
the rollout could not have.
The 1-NN and linear models are Markov in (pos, vel, voltage) and start from the recorded row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.golfcart import Recording
from simulator.knn import KnnDynamics
from simulator.plant.effects import PlantParams
from simulator.plant.model import Coefficients, WheelState, integrate_step

HORIZONS = (10, 25, 50)
DEFAULT_WARMUP = 10
DEFAULT_OBSERVER_GAIN = 1.0


@dataclass(frozen=True)
class Episodes:
    """Episodes as (E, pad + L_max + 1) arrays; column ``pad + j`` is episode step j."""

    pos: np.ndarray
    """Position at each step (recorded; before the start: the start position)."""
    voltage: np.ndarray
    """Command applied over each step (0 before the start and after the end)."""
    action: np.ndarray
    length: np.ndarray
    """Recording per episode."""
    approach: np.ndarray
    """Sign of the unrecorded move that brought the wheel to its start (0 if unknown)."""
    pad: int

    def grip_track(self, travel: float) -> np.ndarray:
        """Where the tyres last gripped at each column, for a slide-free twist of ``travel`` rev.

        The recorded positions drag the grip point along (a play operator); before the start the
        tyres are taken as fully twisted by the approach move.
        """
        grips = np.empty_like(self.pos)
        grip = self.pos[:, 0] - self.approach * travel
        for column in range(self.pos.shape[1]):
            grip = np.clip(grip, self.pos[:, column] - travel, self.pos[:, column] + travel)
            grips[:, column] = grip
        return grips

    def last_direction(self) -> np.ndarray:
        """Sign of the latest recorded motion up to each column (the approach before any): the chain's loaded side."""
        signs = np.sign(self.vel)
        signs[:, 0] = self.approach
        latest = np.where(signs != 0, np.arange(signs.shape[1]), 0)
        latest = np.maximum.accumulate(latest, axis=1)
        return np.take_along_axis(signs, latest, axis=1)

    @property
    def vel(self) -> np.ndarray:
        vel = np.zeros_like(self.pos)
        vel[:, 1:] = np.diff(self.pos, axis=1)
        return vel

    def starts(self, horizon: int) -> tuple[np.ndarray, np.ndarray]:
        """(episode, step) of every recorded state with ``horizon`` recorded steps after it."""
        rows, steps = [], []
        for e, length in enumerate(self.length):
            k = np.arange(0, length - horizon + 1)
            rows.append(np.full(len(k), e))
            steps.append(k)
        return np.concatenate(rows), np.concatenate(steps)


def build_episodes(transitions: Recording, pad: int = DEFAULT_WARMUP + 4) -> Episodes:
    """Padded episode arrays from recorded transitions (pad >= warm-up + largest latency)."""
    first = transitions.episode_starts()
    ends = np.r_[first[1:], len(transitions)]
    lengths = ends - first
    width = pad + lengths.max() + 1
    count = len(first)
    pos = np.zeros((count, width))
    voltage = np.zeros((count, width))
    action = np.zeros((count, width), dtype=np.int8)
    approach = np.zeros(count)
    for e, (a, b) in enumerate(zip(first, ends)):
        n = b - a
        track = np.r_[transitions.pos[a:b], transitions.next_pos[b - 1]]
        pos[e, :pad] = track[0]
        pos[e, pad:pad + n + 1] = track
        pos[e, pad + n + 1:] = track[-1]
        voltage[e, pad:pad + n] = transitions.voltage[a:b]
        action[e, pad:pad + n] = transitions.action[a:b]
        if e > 0 and transitions.session[a] == transitions.session[a - 1]:
            approach[e] = np.sign(transitions.pos[a] - transitions.next_pos[a - 1])
    return Episodes(pos, voltage, action, lengths, approach, pad)


def physics_rollout(params: PlantParams, episodes: Episodes, rows: np.ndarray, steps: np.ndarray, horizon: int,
                    warmup: int = DEFAULT_WARMUP, observer_gain: float = DEFAULT_OBSERVER_GAIN,
                    ) -> np.ndarray:
    """(S, horizon) predicted positions at steps k+1..k+H, after warming up over ``warmup`` steps.

    Sensor noise and quantisation are left out: the rollout predicts the wheel's true position.
    """
    co = Coefficients.from_params(params)
    if warmup + co.latency_steps + 1 > episodes.pad:
        raise ValueError(f"warm-up {warmup} + latency {co.latency_steps} exceeds the episode padding {episodes.pad}")
    columns = steps + episodes.pad
    first = columns - warmup
    pos, volt, vel = episodes.pos, episodes.voltage, episodes.vel
    state = WheelState(len(rows))
    start_pos = pos[rows, first]
    start_vel = vel[rows, first]
    in_episode = first > episodes.pad
    direction = episodes.last_direction()[rows, first] if co.backlash > 0 else 0.0
    state.reset(slice(None), start_pos, 0.5 * co.backlash * direction)
    state.motor_vel = np.where(in_episode, start_vel / co.period, 0.0)
    state.stuck = start_vel == 0
    if co.windup > 0:
        state.grip = episodes.grip_track(co.windup_travel)[rows, first]
    if co.thermal > 0:
        state.heat = current_track(episodes, co, co.thermal_tau)[rows, first]
    if co.limit > 0:
        state.surge = current_track(episodes, co, co.limit_tau)[rows, first]
    period = co.period
    out = np.empty((len(rows), horizon))
    for offset in range(warmup + horizon):
        column = first + offset
        applied = column - co.latency_steps
        integrate_step(state, volt[rows, applied - 1], volt[rows, applied], co)
        if offset < warmup:  # observer: pull onto the recorded position, correct the speed
            error = pos[rows, column + 1] - state.wheel_pos
            state.wheel_pos += error
            state.motor_pos += error
            state.motor_vel = state.motor_vel + observer_gain * error / period
            if co.windup > 0:
                np.clip(state.grip, state.wheel_pos - co.windup_travel, state.wheel_pos + co.windup_travel,
                        out=state.grip)
            moving = state.motor_vel != 0
            state.stuck = state.stuck & ~moving
        else:
            out[:, offset - warmup] = state.wheel_pos
    return out


def current_track(episodes: Episodes, co: Coefficients, time_constant: float) -> np.ndarray:
    """The squared coil current low-passed with ``time_constant`` (the coil's heat for
    ``thermal_drift``, the cut-out's level for ``current_limit``) at each column, from the episode's
    recorded commands and speeds since its start (taken as cool: the wheel settled at rest before it)."""
    heat = np.zeros_like(episodes.pos)
    # Over step j the command is voltage[j] and the motion pos[j+1] - pos[j] = vel[j+1].
    current = co.effective_command(episodes.voltage[:, :-1]) - episodes.vel[:, 1:] / (co.period * co.speed)
    rate = 1.0 - np.exp(-co.period / time_constant)
    level = np.zeros(len(heat))
    for column in range(1, heat.shape[1]):
        level = level + rate * (current[:, column - 1] ** 2 - level)
        heat[:, column] = level
    return heat


def knn_rollout(knn: KnnDynamics, episodes: Episodes, rows: np.ndarray, steps: np.ndarray,
                horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, horizon) positions and velocities the 1-NN model predicts from the recorded states.

    The model returns its neighbour's absolute next position and next velocity, which need not
    differ by the query's position; both are kept, as the environment keeps them.
    """
    columns = steps + episodes.pad
    p = episodes.pos[rows, columns].copy()
    v = episodes.vel[rows, columns].copy()
    v[steps == 0] = 0.0
    out, speeds = np.empty((len(rows), horizon)), np.empty((len(rows), horizon))
    for h in range(horizon):
        states = np.stack([p, v, episodes.voltage[rows, columns + h]], axis=1)
        nxt, _ = knn.query(states, episodes.action[rows, columns + h])
        p, v = nxt[:, 0], nxt[:, 1]
        out[:, h], speeds[:, h] = p, v
    return out, speeds


class LinearModel:
    """Least squares next_vel = w . (pos, vel, voltage, action, 1), fitted on recorded transitions."""

    def __init__(self, transitions: Recording):
        features = self._features(transitions.pos, transitions.vel, transitions.voltage, transitions.action)
        self.weights, *_ = np.linalg.lstsq(features, transitions.next_vel, rcond=None)

    @staticmethod
    def _features(pos, vel, voltage, action) -> np.ndarray:
        return np.stack([pos, vel, voltage, np.asarray(action, dtype=np.float64), np.ones_like(pos)], axis=1)

    def rollout(self, episodes: Episodes, rows: np.ndarray, steps: np.ndarray, horizon: int) -> np.ndarray:
        columns = steps + episodes.pad
        p = episodes.pos[rows, columns].copy()
        v = episodes.vel[rows, columns].copy()
        v[steps == 0] = 0.0
        out = np.empty((len(rows), horizon))
        for h in range(horizon):
            v = self._features(p, v, episodes.voltage[rows, columns + h], episodes.action[rows, columns + h]) @ self.weights
            p = p + v
            out[:, h] = p
        return out


def rmse(values: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def evaluate(predict, episodes: Episodes, horizons: tuple[int, ...] = HORIZONS, max_starts: int | None = None,
             seed: int = 0) -> dict[str, float]:
    """one_step_rmse (next velocity) and rollout_H (position after H steps) for ``predict(rows, steps, H)``.

    ``predict`` returns (S, H) positions, or (positions, velocities) for a model whose velocity
    is not the change of its position (the 1-NN); otherwise velocity is the position change.

    Every recorded state with enough steps after it is a start, unless ``max_starts`` caps them
    (a seeded random subset).
    """
    rng = np.random.default_rng(seed)
    results = {}
    for horizon in (1, *horizons):
        rows, steps = episodes.starts(horizon)
        if max_starts is not None and len(rows) > max_starts:
            keep = np.sort(rng.choice(len(rows), max_starts, replace=False))
            rows, steps = rows[keep], steps[keep]
        predicted = predict(rows, steps, horizon)
        predicted_vel = None
        if isinstance(predicted, tuple):
            predicted, predicted_vel = predicted[0], predicted[1][:, 0]
        truth = episodes.pos[rows, steps + episodes.pad + horizon]
        if horizon == 1:
            recorded_vel = truth - episodes.pos[rows, steps + episodes.pad]
            if predicted_vel is None:
                predicted_vel = predicted[:, 0] - episodes.pos[rows, steps + episodes.pad]
            results["one_step_rmse"] = rmse(predicted_vel - recorded_vel)
        else:
            results[f"rollout_{horizon}"] = rmse(predicted[:, -1] - truth)
    return results
