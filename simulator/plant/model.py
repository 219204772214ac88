"""The continuous-time motor + drivetrain: its state, its coefficients, and one control step.

State of each wheel (one row of ``WheelState.data``):

* ``motor_pos``/``motor_vel``: motor side of the chain, in wheel revolutions (rev, rev/s);
* ``wheel_pos``: the wheel and its encoder, which follow the motor through the chain slack
  (``backlash``): the wheel moves only once the motor has taken up the slack;
* ``stuck``: held by stiction (``coulomb_friction``) until the drive exceeds the breakaway;
* ``heat``: slowly low-passed squared coil current, which sags the motor gain (``thermal_drift``);
* ``surge``: the same current low-passed fast, which cuts the drive (``current_limit``);
* ``grip``: where the tyres' contact patch last gripped the ground (``tyre_windup``): the
  twisted tyre pulls the wheel back toward it, and the grip point is dragged along once the
  pull exceeds the wind-up's ``limit`` (the patch slides).

Equation of motion on the motor side (accelerations in rev/s^2), with u the effective
command after ``saturation`` and ``dead_zone``::

    dw/dt = (K g u - w) / tau - b w - c sign(w) - k (wheel - centre) - k_w (wheel - grip)
            - k_l sign(wheel - c_l) max(|wheel - c_l| - lock_position, 0)
            - a sin(2 pi f motor + phase)

K speed_per_volt, tau time_constant_s, g = max(0, 1 - c_t heat) max(0, 1 - c_i surge) with c_t
the ``thermal_drift`` and c_i the ``current_limit`` coefficient, b viscous, c kinetic Coulomb,
k ``spring_load`` (plus its cubic term), k_w ``tyre_windup``, k_l ``end_stop``, a/f cogging.
Each sub-step (<= 1 ms) integrates the linear part exactly (exponential), so no time constant
makes it unstable. The equations are written once, in ``simulator.plant.kernel``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields

import numpy as np

from simulator.plant import kernel
from simulator.plant.effects import PlantParams


@dataclass(frozen=True)
class Coefficients:
    """PlantParams flattened into floats, a disabled effect contributing nothing."""

    speed: float
    tau: float
    tau_coil: float
    period: float
    substep: float
    dead_zone: float
    saturation: float
    kinetic: float
    breakaway: float
    stiction: bool
    stribeck: float
    viscous: float
    backlash: float
    latency_steps: int
    latency_fraction: float
    cog_amplitude: float
    cog_frequency: float
    cog_phase: float
    spring: float
    spring_cubic: float
    centre: float
    windup: float
    windup_travel: float
    """Twist at which the contact patch slides (limit / stiffness of tyre_windup), rev."""
    lock_position: float
    lock: float
    lock_centre: float
    quantize: bool
    counts_per_rev: int
    noise_counts: float
    thermal: float
    thermal_tau: float
    limit: float
    limit_tau: float
    vector: np.ndarray = field(default=None, compare=False, repr=False)
    """The kernel's coefficient vector (``kernel.SPEED`` ...), filled in from the fields above."""

    def __post_init__(self) -> None:
        vector = np.zeros(kernel.COEFFICIENTS)
        for name in _KERNEL_FIELDS:
            vector[getattr(kernel, name.upper())] = float(getattr(self, name))
        vector.setflags(write=False)
        object.__setattr__(self, "vector", vector)

    @classmethod
    def from_params(cls, params: PlantParams) -> "Coefficients":
        on = params.enabled
        v = params.value

        def value(effect: str, name: str, off: float = 0.0) -> float:
            return v(effect, name) if on(effect) else off

        windup = value("tyre_windup", "stiffness")
        return cls(
            speed=params.motor["speed_per_volt"], tau=params.motor["time_constant_s"],
            tau_coil=params.motor["electrical_time_constant_s"],
            period=params.motor["control_period_s"], substep=params.motor["substep_s"],
            dead_zone=value("dead_zone", "width"), saturation=value("saturation", "limit", 1.0),
            kinetic=value("coulomb_friction", "kinetic"), breakaway=value("coulomb_friction", "breakaway"),
            stiction=on("coulomb_friction"), stribeck=value("coulomb_friction", "stribeck_speed"),
            viscous=value("viscous_friction", "coefficient"), backlash=value("backlash", "width"),
            latency_steps=int(value("latency", "steps")), latency_fraction=value("latency", "fraction"),
            cog_amplitude=value("cogging", "amplitude"),
            cog_frequency=2 * math.pi * v("cogging", "cycles_per_rev"), cog_phase=v("cogging", "phase"),
            spring=value("spring_load", "stiffness"), spring_cubic=value("spring_load", "cubic"),
            centre=v("spring_load", "centre"),
            windup=windup, windup_travel=v("tyre_windup", "limit") / windup if windup > 0 else 0.0,
            lock_position=v("end_stop", "position"), lock=value("end_stop", "stiffness"),
            lock_centre=v("end_stop", "centre"),
            quantize=on("quantization"), counts_per_rev=int(v("quantization", "counts_per_rev")),
            noise_counts=value("sensor_noise", "std_counts"),
            thermal=value("thermal_drift", "coefficient"), thermal_tau=v("thermal_drift", "time_constant_s"),
            limit=value("current_limit", "coefficient"), limit_tau=v("current_limit", "time_constant_s"),
        )

    def effective_command(self, command: np.ndarray) -> np.ndarray:
        """What the motor sees of normalised commands (any shape): saturation, then the dead zone."""
        command = np.asarray(command, dtype=np.float64)
        return kernel.effective_many(command.ravel(), self.vector).reshape(command.shape)


_KERNEL_FIELDS = tuple(f.name for f in fields(Coefficients)
                       if f.name not in ("period", "latency_steps", "latency_fraction", "quantize", "counts_per_rev",
                                         "noise_counts", "vector"))
"""Coefficients the kernel reads (the others act between control steps: latency, encoder)."""


class WheelState:
    """Hidden continuous state of n wheels (see the module docstring): one row of ``data`` each."""

    FIELDS = ("motor_pos", "motor_vel", "wheel_pos", "stuck", "heat", "surge", "coil", "grip")

    def __init__(self, n: int):
        self.data = np.zeros((n, kernel.STATE_COLUMNS))
        self.data[:, kernel.STUCK] = 1.0

    def __len__(self) -> int:
        return len(self.data)

    def reset(self, index: np.ndarray | slice, pos: np.ndarray, gap: np.ndarray | float = 0.0) -> None:
        """At rest at wheel position ``pos``, the motor ``gap`` rev ahead within the slack, the tyres untwisted."""
        rows = self.data[index]
        rows[:] = 0.0
        rows[:, kernel.WHEEL_POS] = pos
        rows[:, kernel.GRIP] = pos
        rows[:, kernel.MOTOR_POS] = pos + gap
        rows[:, kernel.STUCK] = 1.0
        self.data[index] = rows

    def take(self, index: np.ndarray) -> "WheelState":
        part = WheelState(0)
        part.data = self.data[index]
        return part

    def put(self, index: np.ndarray, part: "WheelState") -> None:
        self.data[index] = part.data


def _column(name: str, number: int, boolean: bool = False) -> property:
    """A view of one state column (``stuck`` reads as booleans, a copy)."""
    if boolean:
        return property(lambda self: self.data[:, number] > 0.5,
                        lambda self, value: self.data.__setitem__((slice(None), number), value))
    return property(lambda self: self.data[:, number],
                    lambda self, value: self.data.__setitem__((slice(None), number), value), doc=name)


for _number, _name in enumerate(WheelState.FIELDS):
    setattr(WheelState, _name, _column(_name, _number, _name == "stuck"))
assert WheelState.FIELDS.index("stuck") == kernel.STUCK and WheelState.FIELDS.index("grip") == kernel.GRIP


def integrate_step(state: WheelState, earlier: np.ndarray, applied: np.ndarray, co: Coefficients,
                   rows: np.ndarray | None = None) -> None:
    """One control step: ``earlier`` (the command one step older) for the fractional latency, then ``applied``."""
    rows = np.arange(len(state)) if rows is None else rows
    kernel.advance(state.data, rows, _commands(earlier, len(rows)), _commands(applied, len(rows)),
                   co.latency_fraction * co.period, co.period, co.vector)


def integrate(state: WheelState, command: np.ndarray | float, duration: float, co: Coefficients,
              rows: np.ndarray | None = None) -> None:
    """Hold normalised ``command`` for ``duration`` s, in equal sub-steps <= co.substep."""
    if duration <= 0:
        return
    rows = np.arange(len(state)) if rows is None else rows
    command = _commands(command, len(rows))
    kernel.advance(state.data, rows, command, command, 0.0, duration, co.vector)


def _commands(command: np.ndarray | float, n: int) -> np.ndarray:
    command = np.asarray(command, dtype=np.float64)
    return np.ascontiguousarray(command) if command.shape == (n,) else np.full(n, float(command))
