"""Two faces of the physics plant: one wheel in continuous time, and n wheels per control step.

``Plant`` is what the virtual Arduino drives: hold a command for any duration, read the
encoder. ``PlantDynamics`` is the ``simulator.dynamics.Dynamics`` a learner trains on: one
20 ms step for many wheels in one vectorised call.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from simulator.noise import WheelNoise
from simulator.dynamics import Dynamics, StepResult
from simulator.plant import kernel
from simulator.plant.effects import PlantParams
from simulator.plant.kernel import WHEEL_POS
from simulator.plant.model import Coefficients, WheelState, integrate


class Plant:
    """One wheel: ``advance(voltage, duration_s)`` holds a normalised command, ``encoder_counts()`` reads it.

    With ``latency`` on, a command reaches the motor ``(steps + fraction) * control_period_s``
    seconds after it was given (the command before the first one is 0).
    """

    def __init__(self, params: PlantParams, seed: int | None = None):
        self.params = params
        self._co = Coefficients.from_params(params)
        kernel.warm_up()  # compiled here, before any real-time loop calls advance
        self._rng = np.random.default_rng(seed)
        self._state = WheelState(1)
        self._row = np.zeros(1, dtype=np.int64)
        self._delay_s = (self._co.latency_steps + self._co.latency_fraction) * self._co.period
        self._time = 0.0
        self._commands: deque[tuple[float, float]] = deque()
        self.reset()

    def reset(self, position_rev: float = 0.0) -> None:
        """At rest at ``position_rev`` with no command pending (chain slack centred)."""
        self._state.reset(slice(None), np.array([float(position_rev)]))
        self._time = 0.0
        self._commands = deque([(-np.inf, 0.0)])  # (time the command was given, command)

    @property
    def position_rev(self) -> float:
        """True wheel position (rev), before the encoder's quantisation and noise."""
        return float(self._state.wheel_pos[0])

    @property
    def motor_velocity_rev_s(self) -> float:
        """Motor-side speed in wheel rev/s."""
        return float(self._state.motor_vel[0])

    @property
    def time_s(self) -> float:
        """Simulated time since the last reset."""
        return self._time

    def encoder_counts(self) -> int:
        """The encoder's reading in counts (rounded to whole counts even with ``quantization`` off)."""
        co = self._co
        normal = float(self._rng.standard_normal()) if co.noise_counts > 0 else 0.0
        reading = kernel.encoder_reading(float(self._state.wheel_pos[0]), normal, co.noise_counts, co.counts_per_rev,
                                         co.quantize)
        return int(round(reading * co.counts_per_rev))

    def advance(self, voltage: float, duration_s: float) -> None:
        """Hold normalised command ``voltage`` in [-1, 1] for ``duration_s`` seconds."""
        voltage = float(voltage)
        duration_s = float(duration_s)
        if not -1.0 <= voltage <= 1.0:
            raise ValueError(f"Plant.advance: voltage must be in [-1, 1], got {voltage!r}")
        if not duration_s >= 0.0 or not np.isfinite(duration_s):
            raise ValueError(f"Plant.advance: duration_s must be a finite number >= 0, got {duration_s!r}")
        if self._commands[-1][1] != voltage:
            self._commands.append((self._time, voltage))
        end = self._time + duration_s
        while self._time < end - 1e-12:
            # The motor sees the command given delay_s ago, piecewise constant; integrate each piece.
            seen_at = self._time - self._delay_s
            while len(self._commands) > 1 and self._commands[1][0] <= seen_at + 1e-12:
                self._commands.popleft()
            applied = self._commands[0][1]
            piece_end = end
            if len(self._commands) > 1:
                piece_end = min(end, self._commands[1][0] + self._delay_s)
            integrate(self._state, applied, piece_end - self._time, self._co, self._row)
            self._time = piece_end


class PlantDynamics(Dynamics):
    """n wheels of the physics plant, one 20 ms control step per ``step`` call.

    ``states[:, 2]`` is the command applied over the step (the environment's actuation delay);
    ``latency`` adds whole steps on top. The position returned is the encoder's reading
    (quantised/noisy as the effects say); hidden per slot: motor speed, chain slack, stiction,
    heat, the latency buffer and the encoder's rounding remainder. ``n`` is the initial number
    of slots; more are added when an environment addresses them.
    """

    def __init__(self, params: PlantParams, n: int = 1, seed: int | None = None):
        if n < 1:
            raise ValueError(f"PlantDynamics needs n >= 1 slots, got {n}")
        self.params = params
        self.n = n
        self._co = Coefficients.from_params(params)
        kernel.warm_up()
        self._noise = WheelNoise(seed, n)
        self._state = WheelState(n)
        self._buffer = np.zeros((n, self._co.latency_steps + 2))
        self._remainder = np.zeros(n)  # true wheel position minus what the encoder last read

    def set_params(self, params: PlantParams) -> None:
        """Run ``params`` from the next step on, every wheel's hidden state kept (a recalibrated model
        of the same wheel: the motor's values moved, its effects and latency the same). A model
        whose latency differs would leave the command buffer wrong: it is a ValueError."""
        coefficients = Coefficients.from_params(params)
        if coefficients.latency_steps != self._co.latency_steps:
            raise ValueError(f"PlantDynamics.set_params: latency of {coefficients.latency_steps} steps, the running "
                             f"model has {self._co.latency_steps}; build a new PlantDynamics instead")
        self.params, self._co = params, coefficients

    def _ensure_slots(self, index: np.ndarray) -> None:
        """Grow to hold slot ``max(index)``: an environment may step more wheels than ``n`` said."""
        needed = int(index.max()) + 1 if index.size else 0
        if needed <= self.n:
            return
        grown = WheelState(needed)
        grown.put(np.arange(self.n), self._state.take(np.arange(self.n)))
        self._state = grown
        self._buffer = np.vstack([self._buffer, np.zeros((needed - self.n, self._buffer.shape[1]))])
        self._remainder = np.r_[self._remainder, np.zeros(needed - self.n)]
        self.n = needed

    def reset(self, index: np.ndarray, pos: np.ndarray, noise: WheelNoise) -> None:
        """Wheels at rest at ``pos``; from now on slot ``i``'s noise comes from wheel ``i``'s stream of
        ``noise`` (the environment's), so a seeded environment replays exactly, wheel by wheel."""
        self._noise = noise
        index = np.asarray(index)
        self._ensure_slots(index)
        pos = np.broadcast_to(np.asarray(pos, dtype=np.float64), index.shape)
        half = 0.5 * self._co.backlash
        gap = noise.uniform(index, -half, half) if half > 0 else 0.0
        self._state.reset(index, pos, gap)
        self._buffer[index] = 0.0
        self._remainder[index] = 0.0

    def wheel_positions(self, index: np.ndarray) -> np.ndarray:
        """The true wheel positions of slots ``index`` (rev), before the encoder's rounding and noise."""
        return self._state.data[np.asarray(index, dtype=np.int64), WHEEL_POS].copy()

    def step(self, states: np.ndarray, actions: np.ndarray, index: np.ndarray) -> StepResult:
        states = np.asarray(states, dtype=np.float64)
        index = np.asarray(index, dtype=np.int64)
        self._ensure_slots(index)
        co = self._co
        normals = self._noise.normal(index) if co.noise_counts > 0 else _NO_NORMALS
        reading = np.empty(len(index))
        # one compiled call: the latency buffer, the motion, the encoder (``kernel.control_step``)
        kernel.control_step(self._state.data, self._buffer, self._remainder, index, np.ascontiguousarray(states[:, 0]),
                            np.ascontiguousarray(states[:, 2]), normals, co.noise_counts, float(co.counts_per_rev),
                            co.quantize, co.latency_fraction * co.period, co.period, co.vector, reading)
        return StepResult(reading, reading - states[:, 0], np.zeros(len(index)))


_NO_NORMALS = np.zeros(0)
