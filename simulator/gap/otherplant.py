"""A second motor model, written apart from ``simulator.plant``, so the self-test is not only of the
library against itself: the same mechanisms by other laws, and a way to integrate them of its own.

| effect (library name) | this model's law | the library's |
|---|---|---|
| motor | second order: a coil lag of 2-6 ms before the first-order mechanics | first order |
| ``dead_zone`` | ``sign(u) max(abs(u) - w, 0)``, not rescaled | rescaled to reach 1 at full command |
| ``coulomb_friction`` | Gaussian Stribeck curve ``Fc + (Fs - Fc) exp(-(v / vs)^2)``; sticks below 1e-3 rev/s | exponential curve; sticks at a zero crossing |
| ``backlash`` | a stiff damped coupling (spring 4e4 /s^2) with a dead band | kinematic slack |
| ``latency`` | a delay of 24-45 ms, any fraction of a step | whole steps plus a fraction |
| ``cogging`` | periodic in the wheel's position, with a second harmonic | one sine of the motor's position |
| ``spring_load`` | saturating: ``k x0 tanh(x / x0)`` | linear plus cubic |
| ``tyre_windup`` | Dahl bristles: ``dz/dt = v - abs(v) z / z_max``, pull ``k z`` | play operator with a hard slide |
| ``end_stop`` | exponential stiffening beyond the lock, with damping | linear beyond the lock |

``OtherPlant`` is a ``simulator.dynamics.Dynamics`` over n wheels (semi-implicit Euler in 1 ms steps;
the encoder rounds to 11,208 counts/rev with 0.15 counts of noise). ``draw_other(effects, rng)``
draws one with values spread over plausible ranges.
"""

from __future__ import annotations

import math

import numpy as np

from simulator.noise import WheelNoise
from simulator.dynamics import Dynamics, StepResult

COUNTS = 11208
DT = 0.001
PERIOD = 0.02
OTHER_EFFECTS = ("dead_zone", "coulomb_friction", "backlash", "latency", "cogging", "spring_load", "tyre_windup",
                 "end_stop")

RANGES = {
    "motor": {"gain": (3.0, 6.0), "tau": (0.04, 0.12), "coil": (0.002, 0.006), "viscous": (0.5, 3.0),
              "limit": (0.8, 0.95)},
    "dead_zone": {"width": (0.1, 0.3)},
    "coulomb_friction": {"kinetic": (3.0, 10.0), "static": (1.3, 2.0), "stribeck": (0.05, 0.4)},
    "backlash": {"width": (0.006, 0.02)},
    "latency": {"delay": (0.024, 0.045)},
    "cogging": {"amplitude": (4.0, 12.0), "cycles": (6, 30), "phase": (-3.0, 3.0), "second": (0.2, 0.5)},
    "spring_load": {"stiffness": (8.0, 30.0), "x0": (0.2, 0.5)},
    "tyre_windup": {"stiffness": (200.0, 600.0), "travel": (0.01, 0.03)},
    "end_stop": {"position": (0.2, 0.4), "stiffness": (30.0, 120.0), "scale": (0.02, 0.06)},
}
"""Plausible values (friction's static level is a multiple of the kinetic; whole-number ranges are integers)."""


def draw_other(effects: tuple[str, ...], rng: np.random.Generator) -> dict:
    """The motor plus ``effects`` with values drawn from ``RANGES``."""
    values = {}
    for group in ("motor", *effects):
        drawn = {k: int(rng.integers(lo, hi + 1)) if isinstance(lo, int) else float(rng.uniform(lo, hi))
                 for k, (lo, hi) in RANGES[group].items()}
        if group == "coulomb_friction":
            drawn["static"] *= drawn["kinetic"]
        values[group] = drawn
    return values


class OtherPlant(Dynamics):
    """n wheels of the second motor model (see the module docstring)."""

    def __init__(self, values: dict, n: int = 1, seed: int | None = None):
        self.values, self.n = values, n
        self.noise = WheelNoise(seed, n)
        self._delay = int(round(values.get("latency", {}).get("delay", 0.0) / DT))
        self._state = np.zeros((n, 6))  # motor pos, motor vel, wheel pos, wheel vel, coil drive, bristle twist
        self._history = np.zeros((n, self._delay + int(PERIOD / DT) + 1))
        self._remainder = np.zeros(n)  # true position minus the encoder's last reading

    def wheel_positions(self, index: np.ndarray) -> np.ndarray:
        return self._state[np.asarray(index, dtype=np.int64), 2].copy()

    def reset(self, index: np.ndarray, pos: np.ndarray, noise: WheelNoise) -> None:
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        self.noise = noise
        self._state[index] = 0.0
        self._state[index, 0] = self._state[index, 2] = np.broadcast_to(pos, index.shape)
        self._history[index] = 0.0
        self._remainder[index] = 0.0

    def step(self, states: np.ndarray, actions: np.ndarray, index: np.ndarray) -> StepResult:
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        states = np.asarray(states, dtype=np.float64)
        s = self._state[index]
        reading_before = states[:, 0]
        shift = reading_before + self._remainder[index] - s[:, 2]  # the caller's position is the last reading
        s[:, 0] += shift
        s[:, 2] += shift
        history = self._history[index]
        command = np.clip(states[:, 2], -1.0, 1.0)
        for _ in range(int(round(PERIOD / DT))):
            history = np.roll(history, -1, axis=1)
            history[:, -1] = command
            self._substep(s, history[:, -1 - self._delay])
        self._state[index], self._history[index] = s, history
        true = s[:, 2]
        reading = np.round(true * COUNTS + 0.15 * self.noise.normal(index)) / COUNTS
        self._remainder[index] = true - reading
        return StepResult(reading, reading - reading_before, np.zeros(len(index)))

    def _substep(self, s: np.ndarray, command: np.ndarray) -> None:
        v, m = self.values, self.values["motor"]
        u = np.clip(command, -m["limit"], m["limit"])
        if "dead_zone" in v:
            u = np.sign(u) * np.maximum(np.abs(u) - v["dead_zone"]["width"], 0.0)
        s[:, 4] += DT / m["coil"] * (u - s[:, 4])
        x, w, p, pv = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
        drive = m["gain"] / m["tau"] * s[:, 4] - (1.0 / m["tau"] + m["viscous"]) * w
        load = np.zeros(len(x))  # torques on the wheel side, as accelerations (rev/s^2)
        if "cogging" in v:
            c = v["cogging"]
            angle = 2 * math.pi * c["cycles"] * p + c["phase"]
            load += c["amplitude"] * (np.sin(angle) + c["second"] * np.sin(2 * angle + 1.0))
        if "spring_load" in v:
            k = v["spring_load"]
            load += k["stiffness"] * k["x0"] * np.tanh(p / k["x0"])
        if "end_stop" in v:
            e = v["end_stop"]
            beyond = np.maximum(np.abs(p) - e["position"], 0.0)
            load += np.sign(p) * e["stiffness"] * e["scale"] * np.expm1(np.minimum(beyond / e["scale"], 8.0))
            load += np.where(beyond > 0, 20.0 * pv, 0.0)
        if "tyre_windup" in v:
            t = v["tyre_windup"]
            s[:, 5] += DT * (pv - np.abs(pv) * s[:, 5] / t["travel"])
            load += t["stiffness"] * s[:, 5]
        if "backlash" in v:  # motor and wheel apart, joined by a stiff damped coupling with a dead band
            half = v["backlash"]["width"] / 2
            gap = x - p
            stretch = np.sign(gap) * np.maximum(np.abs(gap) - half, 0.0)
            coupling = 4e4 * stretch + np.where(stretch != 0, 200.0 * (w - pv), 0.0)
            w_new = w + DT * (drive - 0.3 * coupling)
            pv_new = pv + DT * (0.7 * coupling - load - 2.0 * pv)
            pv_new = self._friction(pv_new, pv, 0.7 * coupling - load)
        else:
            w_new = w + DT * (drive - load)
            w_new = self._friction(w_new, w, drive - load)
            pv_new = w_new
        s[:, 1], s[:, 3] = w_new, pv_new
        s[:, 0] = x + DT * w_new
        s[:, 2] = p + DT * pv_new if "backlash" in v else s[:, 0]

    def _friction(self, new: np.ndarray, old: np.ndarray, push: np.ndarray) -> np.ndarray:
        """Coulomb friction with a Gaussian Stribeck curve; a wheel slower than 1e-3 rev/s sticks
        unless pushed past the static level."""
        if "coulomb_friction" not in self.values:
            return new
        f = self.values["coulomb_friction"]
        level = f["kinetic"] + (f["static"] - f["kinetic"]) * np.exp(-(old / f["stribeck"]) ** 2)
        direction = np.where(old != 0, np.sign(old), np.sign(push))
        slowed = new - DT * level * direction
        crossed = np.sign(slowed) != np.sign(new)
        stuck = (np.abs(old) < 1e-3) & (np.abs(push) <= f["static"])
        return np.where(stuck | crossed, 0.0, slowed)
