"""The continuous-time motor + drivetrain, integrated for many wheels at once.

State of each wheel (arrays of length n):

* ``motor_pos``/``motor_vel``: motor side of the chain, in wheel revolutions (rev, rev/s);
* ``wheel_pos``: the wheel and its encoder, which follow the motor through the chain slack
  (``backlash``): the wheel moves only once the motor has taken up the slack;
* ``stuck``: held by stiction (``coulomb_friction``) until the drive exceeds the breakaway;
* ``heat``: low-passed squared coil current, which sags the motor gain (``thermal_drift``);
* ``grip``: where the tyres' contact patch last gripped the ground (``spring_load`` wind-up):
  the twisted tyre pulls the wheel back toward it, and the grip point is dragged along once
  the pull exceeds ``windup_limit`` (the patch slides).

Equation of motion on the motor side (accelerations in rev/s^2), with u the effective
command after ``saturation`` and ``dead_zone``::

    dw/dt = (K g u - w) / tau - b w - c sign(w) - k (wheel - centre) - k_w (wheel - grip)
            - k_l sign(wheel - centre) max(|wheel - centre| - lock_position, 0)
            - a sin(2 pi f motor + phase)

K speed_per_volt, tau time_constant_s, g = max(0, 1 - thermal coefficient * heat), b viscous,
c kinetic Coulomb, k spring_load (plus its cubic term), k_w its tyre wind-up, k_l its steering
lock's end stop, a/f cogging. Each sub-step
(<= 1 ms) integrates the linear part exactly (exponential), so no time constant makes it unstable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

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
    """Twist at which the contact patch slides (windup_limit / windup_stiffness), rev."""
    lock_position: float
    lock: float
    quantize: bool
    counts_per_rev: int
    noise_counts: float
    thermal: float
    thermal_tau: float

    @classmethod
    def from_params(cls, params: PlantParams) -> "Coefficients":
        on = params.enabled
        v = params.value
        return cls(
            speed=params.motor["speed_per_volt"], tau=params.motor["time_constant_s"],
            tau_coil=params.motor["electrical_time_constant_s"],
            period=params.motor["control_period_s"], substep=params.motor["substep_s"],
            dead_zone=v("dead_zone", "width") if on("dead_zone") else 0.0,
            saturation=v("saturation", "limit") if on("saturation") else 1.0,
            kinetic=v("coulomb_friction", "kinetic") if on("coulomb_friction") else 0.0,
            breakaway=v("coulomb_friction", "breakaway") if on("coulomb_friction") else 0.0,
            stiction=on("coulomb_friction"),
            stribeck=v("coulomb_friction", "stribeck_speed") if on("coulomb_friction") else 0.0,
            viscous=v("viscous_friction", "coefficient") if on("viscous_friction") else 0.0,
            backlash=v("backlash", "width") if on("backlash") else 0.0,
            latency_steps=int(v("latency", "steps")) if on("latency") else 0,
            latency_fraction=v("latency", "fraction") if on("latency") else 0.0,
            cog_amplitude=v("cogging", "amplitude") if on("cogging") else 0.0,
            cog_frequency=2 * math.pi * v("cogging", "cycles_per_rev"),
            cog_phase=v("cogging", "phase"),
            spring=v("spring_load", "stiffness") if on("spring_load") else 0.0,
            spring_cubic=v("spring_load", "cubic") if on("spring_load") else 0.0,
            centre=v("spring_load", "centre"),
            windup=v("spring_load", "windup_stiffness") if on("spring_load") else 0.0,
            windup_travel=(v("spring_load", "windup_limit") / v("spring_load", "windup_stiffness")
                           if on("spring_load") and v("spring_load", "windup_stiffness") > 0 else 0.0),
            lock_position=v("spring_load", "lock_position"),
            lock=v("spring_load", "lock_stiffness") if on("spring_load") else 0.0,
            quantize=on("quantization"), counts_per_rev=int(v("quantization", "counts_per_rev")),
            noise_counts=v("sensor_noise", "std_counts") if on("sensor_noise") else 0.0,
            thermal=v("thermal_drift", "coefficient") if on("thermal_drift") else 0.0,
            thermal_tau=v("thermal_drift", "time_constant_s"),
        )

    def effective_command(self, command: np.ndarray) -> np.ndarray:
        """What the motor sees of a normalised command: saturation, then the dead zone."""
        u = np.clip(command, -self.saturation, self.saturation)
        if self.dead_zone > 0:
            u = np.sign(u) * np.maximum(np.abs(u) - self.dead_zone, 0.0) / (1.0 - self.dead_zone)
        return u


class WheelState:
    """Hidden continuous state of n wheels (see the module docstring)."""

    FIELDS = ("motor_pos", "motor_vel", "wheel_pos", "stuck", "heat", "coil", "grip")

    def __init__(self, n: int):
        self.motor_pos = np.zeros(n)
        self.motor_vel = np.zeros(n)
        self.wheel_pos = np.zeros(n)
        self.stuck = np.ones(n, dtype=bool)
        self.heat = np.zeros(n)
        self.coil = np.zeros(n)
        self.grip = np.zeros(n)

    def reset(self, index: np.ndarray | slice, pos: np.ndarray, gap: np.ndarray | float = 0.0) -> None:
        """At rest at wheel position ``pos``, the motor ``gap`` rev ahead within the slack, the tyres untwisted."""
        self.wheel_pos[index] = pos
        self.grip[index] = pos
        self.motor_pos[index] = pos + gap
        self.motor_vel[index] = 0.0
        self.stuck[index] = True
        self.heat[index] = 0.0
        self.coil[index] = 0.0

    def take(self, index: np.ndarray) -> "WheelState":
        part = WheelState(0)
        for name in self.FIELDS:
            setattr(part, name, getattr(self, name)[index].copy())
        return part

    def put(self, index: np.ndarray, part: "WheelState") -> None:
        for name in self.FIELDS:
            getattr(self, name)[index] = getattr(part, name)


def integrate_step(state: WheelState, earlier: np.ndarray, applied: np.ndarray, co: Coefficients) -> None:
    """One control step: ``earlier`` (the command one step older) for the fractional latency, then ``applied``."""
    if co.latency_fraction > 0:
        integrate(state, earlier, co.latency_fraction * co.period, co)
        integrate(state, applied, (1.0 - co.latency_fraction) * co.period, co)
    else:
        integrate(state, applied, co.period, co)


def integrate(state: WheelState, command: np.ndarray, duration: float, co: Coefficients) -> None:
    """Hold normalised ``command`` (n,) for ``duration`` s, in equal sub-steps <= co.substep."""
    if duration <= 0:
        return
    steps = max(1, math.ceil(duration / co.substep - 1e-9))
    dt = duration / steps
    u = co.effective_command(np.asarray(command, dtype=np.float64))
    damping = 1.0 / co.tau + co.viscous
    decay = math.exp(-damping * dt)
    lag = (1.0 - decay) / damping  # integral of the decay over one sub-step
    gain = co.speed / co.tau
    half_slack = 0.5 * co.backlash
    heat_rate = dt / co.thermal_tau
    coil_decay = math.exp(-dt / co.tau_coil) if co.tau_coil > 0 else 0.0
    command_now = u
    w, x = state.motor_vel, state.motor_pos
    for _ in range(steps):
        if co.tau_coil > 0:  # the coil's drive lags the command
            state.coil = command_now + (state.coil - command_now) * coil_decay
            u = state.coil
        if co.thermal > 0:
            drive = gain * np.maximum(1.0 - co.thermal * state.heat, 0.0) * u  # a sag cannot reverse the drive
            current = u - w / co.speed
            state.heat += heat_rate * (current * current - state.heat)
        else:
            drive = gain * u
        if co.cog_amplitude > 0:  # cogging is on the motor side
            drive = drive - co.cog_amplitude * np.sin(co.cog_frequency * x + co.cog_phase)
        motor_drive = drive
        if co.spring > 0 or co.spring_cubic > 0:
            offset = state.wheel_pos - co.centre
            drive = drive - (co.spring + co.spring_cubic * offset * offset) * offset
        if co.lock > 0:  # the steering lock's end stop
            offset = state.wheel_pos - co.centre
            drive = drive - co.lock * np.sign(offset) * np.maximum(np.abs(offset) - co.lock_position, 0.0)
        if co.windup > 0:
            drive = drive - co.windup * (state.wheel_pos - state.grip)
        if half_slack > 0:
            x_before, w_before = x.copy(), w
        if co.stiction:
            w = _coulomb_step(state, w, drive, damping, decay, lag, dt, co)
        else:
            target = drive / damping
            x += target * dt + (w - target) * lag  # exact for the linear part
            w = target + (w - target) * decay
        if half_slack > 0:
            w = _free_in_slack(state, x_before, w_before, w, motor_drive, half_slack, damping, decay, lag, dt)
            np.clip(state.wheel_pos, x - half_slack, x + half_slack, out=state.wheel_pos)
        else:
            state.wheel_pos[:] = x
        if co.windup > 0:  # the contact patch slides once the twist exceeds its limit
            np.clip(state.grip, state.wheel_pos - co.windup_travel, state.wheel_pos + co.windup_travel,
                    out=state.grip)
    state.motor_vel = w
    state.motor_pos = x
    if co.tau_coil == 0:
        state.coil = np.broadcast_to(command_now, w.shape).copy()


def _free_in_slack(state: WheelState, x_before: np.ndarray, w_before: np.ndarray, w: np.ndarray,
                   motor_drive: np.ndarray, half_slack: float, damping: float, decay: float, lag: float,
                   dt: float) -> np.ndarray:
    """Inside the chain slack the motor carries no wheel load (friction, spring): it runs free.

    The chain is loaded when the motor sits at one end of the slack moving (or, at rest, driven)
    outward; everywhere else this sub-step is redone without the load.
    """
    direction = np.sign(w_before)
    at_rest = direction == 0
    direction[at_rest] = np.sign(motor_drive[at_rest])
    free = np.flatnonzero((x_before - state.wheel_pos) * direction < half_slack * (1.0 - 1e-9))
    if free.size == 0:
        return w
    target = motor_drive[free] * (1.0 / damping)
    difference = w_before[free] - target
    state.motor_pos[free] = x_before[free] + target * dt + difference * lag
    state.stuck[free] = False
    w = w.copy()
    w[free] = target + difference * decay
    return w


def sliding_target(w, drive, direction, damping: float, co: Coefficients, exp):
    """The speed the wheel settles toward while it slides: drive minus friction, over the damping.

    Friction falls from breakaway to kinetic as the speed builds up (Stribeck). Works on arrays
    (``exp=np.exp``, the batched plant) and on floats (``exp=math.exp``, the single wheel) alike.
    """
    friction = (co.kinetic + (co.breakaway - co.kinetic) * exp(abs(w) * (-1.0 / co.stribeck)) if co.stribeck > 0
                else co.kinetic)
    return (drive - friction * direction) * (1.0 / damping)


def _coulomb_step(state: WheelState, w: np.ndarray, drive: np.ndarray, damping: float, decay: float,
                  lag: float, dt: float, co: Coefficients) -> np.ndarray:
    """One sub-step with kinetic friction and stiction: stop at zero speed unless the drive breaks away.

    A stuck wheel has zero speed, so friction opposes the motion, or at rest the drive.
    """
    breaks = np.abs(drive) > co.breakaway
    direction = np.sign(w)
    at_rest = direction == 0
    direction[at_rest] = np.sign(drive[at_rest])
    target = sliding_target(w, drive, direction, damping, co, np.exp)
    difference = w - target
    w_new = target + difference * decay
    travel = target * dt + difference * lag
    # Friction cannot reverse the motion: crossing zero means stopping (and sticking unless driven hard).
    crossed = direction * w_new < 0
    hold = ~breaks & (state.stuck | crossed)
    if crossed.any():
        travel[crossed] = 0.5 * dt * w[crossed]  # stopped within the sub-step: about half the way
        w_new[crossed] = 0.0
    stay = hold & state.stuck
    travel[stay] = 0.0
    w_new[hold] = 0.0
    state.motor_pos += travel
    state.stuck = hold
    return w_new


def read_encoder(wheel_pos: np.ndarray, co: Coefficients, rng: np.random.Generator) -> np.ndarray:
    """What the encoder reports, in rev: the wheel position plus noise, quantised to counts."""
    counts = wheel_pos * co.counts_per_rev
    if co.noise_counts > 0:
        counts = counts + rng.normal(0.0, co.noise_counts, np.shape(counts))
    if co.quantize:
        counts = np.round(counts)
    return counts / co.counts_per_rev
