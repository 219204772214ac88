"""The same equations as ``model.integrate`` for one wheel, in plain Python floats.

numpy costs about a microsecond per operation however small the array, so one wheel (the
virtual Arduino, a single Gymnasium environment) runs several times faster on floats. The
arithmetic mirrors ``model`` operation for operation; tests check both give the same track.
"""

from __future__ import annotations

import math

from simulator.plant.model import Coefficients, WheelState, sliding_target


def _sign(value: float) -> float:
    return float((value > 0) - (value < 0))


def effective_command(command: float, co: Coefficients) -> float:
    u = min(max(command, -co.saturation), co.saturation)
    if co.dead_zone > 0:
        u = _sign(u) * max(abs(u) - co.dead_zone, 0.0) / (1.0 - co.dead_zone)
    return u


def integrate_one(state: WheelState, command: float, duration: float, co: Coefficients) -> None:
    """``model.integrate`` for a WheelState of one wheel."""
    if duration <= 0:
        return
    steps = max(1, math.ceil(duration / co.substep - 1e-9))
    dt = duration / steps
    command_now = u = effective_command(float(command), co)
    damping = 1.0 / co.tau + co.viscous
    decay = math.exp(-damping * dt)
    lag = (1.0 - decay) / damping
    gain = co.speed / co.tau
    half_slack = 0.5 * co.backlash
    heat_rate = dt / co.thermal_tau
    coil_decay = math.exp(-dt / co.tau_coil) if co.tau_coil > 0 else 0.0
    x, w, p = float(state.motor_pos[0]), float(state.motor_vel[0]), float(state.wheel_pos[0])
    stuck, heat, coil = bool(state.stuck[0]), float(state.heat[0]), float(state.coil[0])
    grip = float(state.grip[0])
    for _ in range(steps):
        if co.tau_coil > 0:
            coil = command_now + (coil - command_now) * coil_decay
            u = coil
        if co.thermal > 0:
            drive = gain * max(1.0 - co.thermal * heat, 0.0) * u
            current = u - w / co.speed
            heat += heat_rate * (current * current - heat)
        else:
            drive = gain * u
        if co.cog_amplitude > 0:
            drive = drive - co.cog_amplitude * math.sin(co.cog_frequency * x + co.cog_phase)
        motor_drive = drive
        if co.spring > 0 or co.spring_cubic > 0:
            offset = p - co.centre
            drive = drive - (co.spring + co.spring_cubic * offset * offset) * offset
        if co.lock > 0:
            offset = p - co.centre
            beyond = abs(offset) - co.lock_position
            if beyond > 0:
                drive = drive - co.lock * math.copysign(beyond, offset)
        if co.windup > 0:
            drive = drive - co.windup * (p - grip)
        x_before, w_before = x, w
        if co.stiction:
            x, w, stuck = _coulomb_one(x, w, stuck, drive, damping, decay, lag, dt, co)
        else:
            target = drive / damping
            x += target * dt + (w - target) * lag
            w = target + (w - target) * decay
        if half_slack > 0:
            direction = _sign(w_before) or _sign(motor_drive)
            if (x_before - p) * direction < half_slack * (1.0 - 1e-9):  # in the slack: no wheel load
                target = motor_drive * (1.0 / damping)
                difference = w_before - target
                x = x_before + target * dt + difference * lag
                stuck = False
                w = target + difference * decay
            p = min(max(p, x - half_slack), x + half_slack)
        else:
            p = x
        if co.windup > 0:
            grip = min(max(grip, p - co.windup_travel), p + co.windup_travel)
    state.motor_pos[0], state.motor_vel[0], state.wheel_pos[0] = x, w, p
    state.stuck[0], state.heat[0], state.grip[0] = stuck, heat, grip
    state.coil[0] = coil if co.tau_coil > 0 else command_now


def _coulomb_one(x: float, w: float, stuck: bool, drive: float, damping: float, decay: float, lag: float,
                 dt: float, co: Coefficients) -> tuple[float, float, bool]:
    breaks = abs(drive) > co.breakaway
    direction = _sign(w) or _sign(drive)
    target = sliding_target(w, drive, direction, damping, co, math.exp)
    difference = w - target
    w_new = target + difference * decay
    travel = target * dt + difference * lag
    crossed = direction * w_new < 0
    hold = not breaks and (stuck or crossed)
    if crossed:
        travel = 0.5 * dt * w
        w_new = 0.0
    if hold and stuck:
        travel = 0.0
    if hold:
        w_new = 0.0
    return x + travel, w_new, hold
