"""The plant's equations, written once: a numba kernel that advances any number of wheels.

One wheel (the virtual Arduino, a single Gymnasium environment) and a thousand (a learner's
batch, the identification's rollouts) run the same compiled loop: per wheel, per sub-step of
at most 1 ms, the effects in the order the module docstring of ``simulator.plant.model``
gives. Nothing here allocates, so a call for one wheel costs about a microsecond of dispatch.

A wheel's state is one row of a float64 array, columns ``MOTOR_POS`` ... ``GRIP``; the
coefficients are one float64 vector, entries ``SPEED`` ... ``LIMIT_TAU`` (a disabled effect
holds the value that makes it vanish, see ``model.Coefficients``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# State columns of one wheel.
MOTOR_POS, MOTOR_VEL, WHEEL_POS, STUCK, HEAT, SURGE, COIL, GRIP = range(8)
STATE_COLUMNS = 8

# Coefficient entries.
(SPEED, TAU, TAU_COIL, SUBSTEP, DEAD_ZONE, SATURATION, KINETIC, BREAKAWAY, STICTION, STRIBECK, VISCOUS,
 BACKLASH, COG_AMPLITUDE, COG_FREQUENCY, COG_PHASE, SPRING, SPRING_CUBIC, CENTRE, WINDUP, WINDUP_TRAVEL,
 LOCK_POSITION, LOCK, LOCK_CENTRE, THERMAL, THERMAL_TAU, LIMIT, LIMIT_TAU) = range(27)
COEFFICIENTS = 27


@njit(cache=True, inline="always")
def _sign(value: float) -> float:
    return float((value > 0) - (value < 0))


@njit(cache=True)
def effective(command: float, co: np.ndarray) -> float:
    """What the motor sees of a normalised command: ``saturation``, then the ``dead_zone``."""
    u = min(max(command, -co[SATURATION]), co[SATURATION])
    width = co[DEAD_ZONE]
    if width > 0:
        u = _sign(u) * max(abs(u) - width, 0.0) / (1.0 - width)
    return u


@njit(cache=True)
def effective_many(commands: np.ndarray, co: np.ndarray) -> np.ndarray:
    """``effective`` of every entry of a 1-d array."""
    out = np.empty_like(commands)
    for i in range(commands.shape[0]):
        out[i] = effective(commands[i], co)
    return out


@njit(cache=True)
def advance(state: np.ndarray, rows: np.ndarray, earlier: np.ndarray, applied: np.ndarray, split: float,
            duration: float, co: np.ndarray) -> None:
    """Wheel ``rows[i]`` holds ``earlier[i]`` for ``split`` s, then ``applied[i]`` until ``duration`` s."""
    for i in range(rows.shape[0]):
        _hold_two(state, rows[i], earlier[i], applied[i], split, duration, co)


@njit(cache=True, inline="always")
def _hold_two(state: np.ndarray, row: int, earlier: float, applied: float, split: float, duration: float,
              co: np.ndarray) -> None:
    """Hold ``earlier`` for ``split`` s, then ``applied`` until ``duration`` s (the latency's fraction)."""
    if split > 0:
        _hold(state, row, earlier, split, co)
    if duration - split > 0:
        _hold(state, row, applied, duration - split, co)


@njit(cache=True)
def encoder_reading(wheel_pos: float, normal: float, noise_counts: float, counts_per_rev: float,
                    quantize: bool) -> float:
    """What the encoder reports, in rev: the wheel position plus ``noise_counts`` times a standard
    normal, rounded to whole counts (half to even, as numpy rounds) where ``quantize``."""
    counts = wheel_pos * counts_per_rev
    if noise_counts > 0:
        counts = counts + noise_counts * normal
    if quantize:
        counts = np.rint(counts)
    return counts / counts_per_rev


@njit(cache=True)
def control_step(state: np.ndarray, buffer: np.ndarray, remainder: np.ndarray, rows: np.ndarray,
                 pos: np.ndarray, command: np.ndarray, normals: np.ndarray, noise_counts: float,
                 counts_per_rev: float, quantize: bool, split: float, period: float, co: np.ndarray,
                 reading: np.ndarray) -> None:
    """One 20 ms step of wheel ``rows[i]``, whose last reading was ``pos[i]``, given ``command[i]``
    (``PlantDynamics.step``): the command joins the wheel's latency buffer (oldest first; the motor
    holds column 0 for ``split`` s, then column 1), the wheel moves, the encoder reads it (with
    ``normals[i]`` where the plant has noise) into ``reading[i]``, and the remainder between the
    true position and the reading is kept."""
    width = buffer.shape[1]
    for i in range(rows.shape[0]):
        row = rows[i]
        for k in range(width - 1):
            buffer[row, k] = buffer[row, k + 1]
        buffer[row, width - 1] = min(max(command[i], -1.0), 1.0)
        # the caller's position is the encoder's last reading; the true wheel is a remainder away
        shift = pos[i] + remainder[row] - state[row, WHEEL_POS]
        state[row, WHEEL_POS] += shift
        state[row, MOTOR_POS] += shift
        state[row, GRIP] += shift
        _hold_two(state, row, buffer[row, 0], buffer[row, 1], split, period, co)
        wheel = state[row, WHEEL_POS]
        reading[i] = encoder_reading(wheel, normals[i] if noise_counts > 0 else 0.0, noise_counts,
                                     counts_per_rev, quantize)
        remainder[row] = wheel - reading[i]


def warm_up() -> None:
    """Compile the kernel (or load it from numba's cache) now, not in the middle of a real-time loop:
    a cold compile takes a few seconds, a cached load a few tenths."""
    state = np.zeros((1, STATE_COLUMNS))
    rows, command = np.zeros(1, dtype=np.int64), np.zeros(1)
    co = np.zeros(COEFFICIENTS)
    co[SPEED] = co[TAU] = co[SUBSTEP] = co[SATURATION] = co[THERMAL_TAU] = co[LIMIT_TAU] = 1.0
    co.setflags(write=False)  # as Coefficients.vector is: numba compiles read-only arrays apart
    advance(state, rows, command, command, 0.0, 1e-3, co)
    control_step(state, np.zeros((1, 3)), np.zeros(1), rows, command, command, command, 0.0, 1.0, False, 0.0,
                 1e-3, co, np.zeros(1))
    encoder_reading(0.0, 0.0, 0.0, 1.0, False)


@njit(cache=True)
def _hold(state: np.ndarray, row: int, command: float, duration: float, co: np.ndarray) -> None:
    """Hold one command for ``duration`` s in equal sub-steps of at most ``co[SUBSTEP]``."""
    steps = max(1, math.ceil(duration / co[SUBSTEP] - 1e-9))
    dt = duration / steps
    command_now = effective(command, co)
    u = command_now
    damping = 1.0 / co[TAU] + co[VISCOUS]
    decay = math.exp(-damping * dt)
    lag = (1.0 - decay) / damping  # integral of the decay over one sub-step
    gain = co[SPEED] / co[TAU]
    half_slack = 0.5 * co[BACKLASH]
    heat_rate = dt / co[THERMAL_TAU]
    surge_rate = dt / co[LIMIT_TAU]
    tau_coil = co[TAU_COIL]
    coil_decay = math.exp(-dt / tau_coil) if tau_coil > 0 else 0.0
    x, w, p = state[row, MOTOR_POS], state[row, MOTOR_VEL], state[row, WHEEL_POS]
    stuck = state[row, STUCK] > 0.5
    heat, surge, coil, grip = state[row, HEAT], state[row, SURGE], state[row, COIL], state[row, GRIP]
    for _ in range(steps):
        if tau_coil > 0:  # the coil's drive lags the command
            coil = command_now + (coil - command_now) * coil_decay
            u = coil
        # Gain sags (slow heating, fast over-current cut-out) act on the drive, never reverse it.
        sag = 1.0
        if co[THERMAL] > 0 or co[LIMIT] > 0:
            current = u - w / co[SPEED]
            if co[THERMAL] > 0:
                sag *= max(1.0 - co[THERMAL] * heat, 0.0)
                heat += heat_rate * (current * current - heat)
            if co[LIMIT] > 0:
                sag *= max(1.0 - co[LIMIT] * surge, 0.0)
                surge += surge_rate * (current * current - surge)
        drive = gain * sag * u
        if co[COG_AMPLITUDE] > 0:  # cogging is on the motor side
            drive -= co[COG_AMPLITUDE] * math.sin(co[COG_FREQUENCY] * x + co[COG_PHASE])
        motor_drive = drive
        if co[SPRING] > 0 or co[SPRING_CUBIC] > 0:
            offset = p - co[CENTRE]
            drive -= (co[SPRING] + co[SPRING_CUBIC] * offset * offset) * offset
        if co[LOCK] > 0:
            offset = p - co[LOCK_CENTRE]
            beyond = abs(offset) - co[LOCK_POSITION]
            if beyond > 0:
                drive -= co[LOCK] * _sign(offset) * beyond
        if co[WINDUP] > 0:
            drive -= co[WINDUP] * (p - grip)
        x_before, w_before = x, w
        if co[STICTION] > 0:
            x, w, stuck = _coulomb(x, w, stuck, drive, damping, decay, lag, dt, co)
        else:
            target = drive / damping
            x += target * dt + (w - target) * lag  # exact for the linear part
            w = target + (w - target) * decay
        if half_slack > 0:
            direction = _sign(w_before)
            if direction == 0:
                direction = _sign(motor_drive)
            if (x_before - p) * direction < half_slack * (1.0 - 1e-9):  # in the slack: no wheel load
                target = motor_drive * (1.0 / damping)
                difference = w_before - target
                x = x_before + target * dt + difference * lag
                stuck = False
                w = target + difference * decay
            p = min(max(p, x - half_slack), x + half_slack)
        else:
            p = x
        if co[WINDUP] > 0:  # the contact patch slides once the twist exceeds its limit
            grip = min(max(grip, p - co[WINDUP_TRAVEL]), p + co[WINDUP_TRAVEL])
    state[row, MOTOR_POS], state[row, MOTOR_VEL], state[row, WHEEL_POS] = x, w, p
    state[row, STUCK] = 1.0 if stuck else 0.0
    state[row, HEAT], state[row, SURGE], state[row, GRIP] = heat, surge, grip
    state[row, COIL] = coil if tau_coil > 0 else command_now


@njit(cache=True, inline="always")
def _coulomb(x: float, w: float, stuck: bool, drive: float, damping: float, decay: float, lag: float,
             dt: float, co: np.ndarray) -> tuple[float, float, bool]:
    """One sub-step with kinetic friction and stiction: stop at zero speed unless the drive breaks away.

    Friction falls from breakaway to kinetic as the speed builds up (Stribeck); it opposes the
    motion, or at rest the drive, and cannot reverse the motion: crossing zero means stopping
    (and sticking unless driven past the breakaway).
    """
    breaks = abs(drive) > co[BREAKAWAY]
    direction = _sign(w)
    if direction == 0:
        direction = _sign(drive)
    friction = co[KINETIC]
    if co[STRIBECK] > 0:
        friction = co[KINETIC] + (co[BREAKAWAY] - co[KINETIC]) * math.exp(abs(w) * (-1.0 / co[STRIBECK]))
    target = (drive - friction * direction) * (1.0 / damping)
    difference = w - target
    w_new = target + difference * decay
    travel = target * dt + difference * lag
    crossed = direction * w_new < 0
    hold = (not breaks) and (stuck or crossed)
    if crossed:
        travel = 0.5 * dt * w  # stopped within the sub-step: about half the way
        w_new = 0.0
    if hold and stuck:
        travel = 0.0
    if hold:
        w_new = 0.0
    return x + travel, w_new, hold
