"""The plant's parameters: a base DC motor plus an effect library, each effect switchable.

A parameter file is JSON::

    {"format": "dcmotor-plant/2",
     "motor": {"speed_per_volt": 1.3, "time_constant_s": 0.05, ...},
     "effects": {"dead_zone": {"enabled": true, "width": 0.2}, ...},
     "notes": {...}}                       # free-form, e.g. how the file was identified

Every effect of ``EFFECTS`` appears with its named parameters; an effect or parameter the
library does not know, a missing key or a value out of range fails with ``ParamsError``
naming the file and the key.

One physical mechanism per effect: the centring pull (``spring_load``), the tyres' twist
(``tyre_windup``), the steering lock (``end_stop``), the driver's over-current cut-out
(``current_limit``) and the coil's slow heating (``thermal_drift``) are separate effects.
Files of the first format (``dcmotor-plant/1``), where the twist and the lock sat inside
``spring_load`` and the cut-out inside ``thermal_drift``, are read and mapped onto them
(``upgrade_v1``): the same numbers, the same motion.
"""

from __future__ import annotations

import copy
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable

from protocol.commandline import read_json

FORMAT = "dcmotor-plant/2"
OLD_FORMAT = "dcmotor-plant/1"
DEFAULT_PARAMS_FILE = Path(__file__).resolve().parent / "golfcart_params.json"
"""The parameter file identified from the shared golf-cart sessions (the package default)."""

MOTOR_PARAMS: dict[str, tuple[float, float, float, str]] = {
    # name: (default, lower bound, upper bound, meaning)
    "speed_per_volt": (1.3, 1e-6, 100.0, "steady wheel speed at full effective command, rev/s"),
    "time_constant_s": (0.05, 1e-4, 10.0, "mechanical time constant of motor + wheel (back-EMF), s"),
    "electrical_time_constant_s": (0.0, 0.0, 1.0, "lag of the coil's drive behind the command (L/R), s; 0 = none"),
    "control_period_s": (0.02, 1e-4, 10.0, "one control step (latency is counted in these), s"),
    "substep_s": (0.001, 1e-5, 0.001, "integration sub-step, s (at most 1 ms)"),
}

EFFECTS: dict[str, dict[str, tuple[float, float, float, str]]] = {
    "dead_zone": {
        "width": (0.2, 0.0, 0.95, "commands with |u| below this apply nothing; above, (|u|-width)/(1-width)"),
    },
    "coulomb_friction": {
        "kinetic": (0.5, 0.0, 1e3, "friction deceleration while moving, rev/s^2"),
        "breakaway": (1.0, 0.0, 1e3, "drive needed to start moving from rest (stiction), rev/s^2"),
        "stribeck_speed": (0.0, 0.0, 100.0, "speed over which friction falls from breakaway to kinetic "
                                             "(exp(-|w|/this); 0 = at once), rev/s"),
    },
    "viscous_friction": {
        "coefficient": (1.0, 0.0, 1e3, "extra damping proportional to speed, 1/s"),
    },
    "backlash": {
        "width": (0.002, 0.0, 0.1, "total chain slack between motor side and wheel/encoder, rev"),
    },
    "latency": {
        "steps": (1, 0, 10, "extra whole control steps before a command reaches the motor"),
        "fraction": (0.0, 0.0, 0.99, "further delay as a fraction of a step (the PC's answer time), 0..1"),
    },
    "saturation": {
        "limit": (0.9, 0.05, 1.0, "largest command magnitude the driver passes on (normalised)"),
    },
    "cogging": {
        "amplitude": (0.5, 0.0, 1e3, "peak cogging torque as acceleration, rev/s^2"),
        "cycles_per_rev": (10.0, 0.0, 1e4, "cogging periods per wheel revolution (on the motor side)"),
        "phase": (0.0, -math.pi, math.pi, "cogging phase at motor position 0, rad"),
    },
    "spring_load": {
        "stiffness": (1.0, 0.0, 1e4, "self-aligning pull toward centre per rev of offset, 1/s^2"),
        "centre": (0.0, -1.0, 1.0, "wheel position the load pulls toward, rev"),
        "cubic": (0.0, 0.0, 1e5, "stiffening pull per rev^3 of offset, 1/(s^2 rev^2)"),
    },
    "tyre_windup": {
        "stiffness": (300.0, 0.0, 1e5, "pull back toward where the tyres' contact patch last gripped, per rev "
                                       "of twist, 1/s^2"),
        "limit": (5.0, 0.0, 1e3, "twist pull at which the contact patch slides and the grip point follows "
                                 "the wheel, rev/s^2"),
    },
    "end_stop": {
        "position": (0.5, 0.0, 1.0, "offset from centre beyond which the steering lock pushes back, rev"),
        "stiffness": (100.0, 0.0, 1e5, "pull per rev beyond position, 1/s^2"),
        "centre": (0.0, -1.0, 1.0, "wheel position the lock is symmetric about, rev"),
    },
    "quantization": {
        "counts_per_rev": (11208, 1, 10_000_000, "encoder counts per wheel revolution"),
    },
    "sensor_noise": {
        "std_counts": (0.5, 0.0, 1e4, "standard deviation of encoder reading noise, counts"),
    },
    "current_limit": {
        "coefficient": (1.0, 0.0, 3.0, "gain lost per unit of fast-filtered squared current (1 = stalled at "
                                       "full command): the driver's over-current cut-out; the gain stops at 0"),
        "time_constant_s": (0.2, 0.01, 5.0, "how fast the cut-out follows the current, s"),
    },
    "thermal_drift": {
        "coefficient": (0.1, 0.0, 3.0, "gain lost per unit of heat (heat = low-passed squared current; 1 = "
                                       "stalled at full command); the gain stops at 0"),
        "time_constant_s": (60.0, 0.1, 1e5, "coil heating/cooling time constant, s"),
    },
}
"""Effect name -> parameter name -> (default, lower, upper, meaning)."""

INTEGER_PARAMS = {("latency", "steps"), ("quantization", "counts_per_rev")}

FAST_SAG_S = 5.0
"""A ``dcmotor-plant/1`` thermal_drift faster than this (s) is the over-current cut-out: coil
heating takes tens of seconds to minutes; the shipped first-format file had 0.2 s."""


class ParamsError(ValueError):
    """A parameter file or a parameter change is invalid; the message names file and key."""


@dataclass(frozen=True)
class PlantParams:
    """Base motor parameters plus, per effect, whether it is on and its parameter values."""

    motor: dict[str, float] = field(default_factory=lambda: {k: v[0] for k, v in MOTOR_PARAMS.items()})
    effects: dict[str, dict[str, Any]] = field(default_factory=lambda: default_effects())
    notes: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        _validate(self.to_dict(), "<PlantParams>")

    # -- queries -------------------------------------------------------------------------
    def enabled(self, effect: str) -> bool:
        """Whether ``effect`` is switched on."""
        _check_effect_name(effect, "<PlantParams>")
        return bool(self.effects[effect]["enabled"])

    def value(self, effect: str, name: str) -> float:
        """Parameter ``name`` of ``effect`` (whether or not the effect is on)."""
        _check_effect_name(effect, "<PlantParams>")
        if name not in EFFECTS[effect]:
            raise ParamsError(f"<PlantParams>: effect '{effect}' has no parameter '{name}'; "
                              f"known: {', '.join(EFFECTS[effect])}")
        return self.effects[effect][name]

    @property
    def enabled_effects(self) -> list[str]:
        return [name for name in EFFECTS if self.effects[name]["enabled"]]

    # -- changes (each returns a new PlantParams) -----------------------------------------
    def with_effects(self, on: Iterable[str] = (), off: Iterable[str] = (), only: Iterable[str] | None = None) -> "PlantParams":
        """A copy with effects switched: ``on``/``off`` lists, or exactly ``only`` enabled."""
        effects = copy.deepcopy(self.effects)
        if only is not None:
            only = list(only)
            for name in only:
                _check_effect_name(name, "with_effects(only=...)")
            for name in effects:
                effects[name]["enabled"] = name in only
        for name in on:
            _check_effect_name(name, "with_effects(on=...)")
            effects[name]["enabled"] = True
        for name in off:
            _check_effect_name(name, "with_effects(off=...)")
            effects[name]["enabled"] = False
        return PlantParams(dict(self.motor), effects, copy.deepcopy(self.notes))

    def with_values(self, **changes: dict[str, float]) -> "PlantParams":
        """A copy with values changed: ``with_values(motor={...}, dead_zone={"width": 0.1})``."""
        motor = dict(self.motor)
        effects = copy.deepcopy(self.effects)
        for group, values in changes.items():
            target = motor if group == "motor" else effects.get(group)
            if target is None:
                _check_effect_name(group, "with_values")
            for key, value in values.items():
                known = MOTOR_PARAMS if group == "motor" else EFFECTS[group]
                if key not in known and key != "enabled":
                    raise ParamsError(f"with_values: '{group}' has no parameter '{key}'; known: {', '.join(known)}")
                target[key] = value
        return PlantParams(motor, effects, copy.deepcopy(self.notes))

    # -- files ---------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {"format": FORMAT, "motor": dict(self.motor), "effects": copy.deepcopy(self.effects),
                "notes": copy.deepcopy(self.notes)}

    def save(self, path: str | os.PathLike) -> None:
        """Write the parameters as JSON (``load_params(path)`` reads them back identically)."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2) + "\n")


def default_effects() -> dict[str, dict[str, Any]]:
    """Every effect off, with its default parameter values."""
    return {name: {"enabled": False, **{k: v[0] for k, v in spec.items()}} for name, spec in EFFECTS.items()}


def load_params(path: str | os.PathLike | None = None) -> PlantParams:
    """Read a parameter file; ``None`` reads the package default identified from the real sessions."""
    path = Path(DEFAULT_PARAMS_FILE if path is None else path)
    return params_from_document(read_json(path, "plant parameter file", ParamsError), str(path))


def params_from_document(data: Any, where: str = "parameter document") -> PlantParams:
    """A parameter file's document (``PlantParams.to_dict``, e.g. from a ``model`` message), validated
    as a file is; ``where`` names it in a ParamsError."""
    if isinstance(data, dict) and data.get("format") == OLD_FORMAT:
        data = upgrade_v1(data)
    _validate(data, where)
    return PlantParams(dict(data["motor"]), copy.deepcopy(data["effects"]), dict(data.get("notes", {})))


def upgrade_v1(data: dict[str, Any]) -> dict[str, Any]:
    """A ``dcmotor-plant/1`` document in the current format, every value kept.

    spring_load's ``windup_*`` become ``tyre_windup``, its ``lock_*`` ``end_stop`` (each on when
    spring_load was on and its stiffness above 0; keys written before they existed read as off);
    a thermal_drift faster than ``FAST_SAG_S`` becomes ``current_limit``. Malformed parts are
    left for validation to name.
    """
    data = copy.deepcopy(data)
    data["format"] = FORMAT
    effects = data.get("effects")
    if not isinstance(effects, dict):
        return data
    spring = effects.get("spring_load")
    if isinstance(spring, dict):
        on = spring.get("enabled") is True
        windup = {"stiffness": spring.pop("windup_stiffness", 0.0), "limit": spring.pop("windup_limit", 0.0)}
        lock = {"position": spring.pop("lock_position", EFFECTS["end_stop"]["position"][0]),
                "stiffness": spring.pop("lock_stiffness", 0.0), "centre": spring.get("centre", 0.0)}
        effects.setdefault("tyre_windup", {"enabled": on and _positive(windup["stiffness"]), **windup})
        effects.setdefault("end_stop", {"enabled": on and _positive(lock["stiffness"]), **lock})
    thermal = effects.get("thermal_drift")
    fast = (isinstance(thermal, dict) and isinstance(thermal.get("time_constant_s"), (int, float))
            and thermal["time_constant_s"] < FAST_SAG_S)
    if fast:
        effects["current_limit"] = {"enabled": thermal.get("enabled") is True,
                                    "coefficient": thermal.get("coefficient"),
                                    "time_constant_s": max(thermal["time_constant_s"],
                                                           EFFECTS["current_limit"]["time_constant_s"][1])}
        effects["thermal_drift"] = {"enabled": False, **{k: v[0] for k, v in EFFECTS["thermal_drift"].items()}}
    else:
        effects.setdefault("current_limit", {"enabled": False,
                                             **{k: v[0] for k, v in EFFECTS["current_limit"].items()}})
    notes = data.setdefault("notes", {})
    if isinstance(notes, dict):
        notes.setdefault("upgraded_from", OLD_FORMAT)
    return data


def _positive(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0


def _check_effect_name(name: str, where: str) -> None:
    if name not in EFFECTS:
        raise ParamsError(f"{where}: unknown effect '{name}'; known: {', '.join(EFFECTS)}")


def _check_number(value: Any, key: str, spec: tuple[float, float, float, str], integer: bool, where: str) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ParamsError(f"{where}: '{key}' must be a finite number, got {value!r}")
    if integer and int(value) != value:
        raise ParamsError(f"{where}: '{key}' must be a whole number, got {value!r}")
    low, high = spec[1], spec[2]
    if not low <= value <= high:
        raise ParamsError(f"{where}: '{key}' = {value!r} is outside [{low}, {high}] ({spec[3]})")


def _validate(data: Any, where: str) -> None:
    if not isinstance(data, dict):
        raise ParamsError(f"{where}: the top level must be a JSON object, got {type(data).__name__}")
    unknown = sorted(set(data) - {"format", "motor", "effects", "notes"})
    if unknown:
        raise ParamsError(f"{where}: unknown top-level key(s) {', '.join(unknown)}; known: format, motor, effects, notes")
    if data.get("format") != FORMAT:
        raise ParamsError(f"{where}: 'format' must be '{FORMAT}', got {data.get('format')!r}")
    for section in ("motor", "effects"):
        if not isinstance(data.get(section), dict):
            raise ParamsError(f"{where}: '{section}' must be a JSON object")
    if not isinstance(data.get("notes", {}), dict):
        raise ParamsError(f"{where}: 'notes' must be a JSON object")
    motor = data["motor"]
    for key in sorted(set(motor) - set(MOTOR_PARAMS)):
        raise ParamsError(f"{where}: unknown motor parameter 'motor.{key}'; known: {', '.join(MOTOR_PARAMS)}")
    for key, spec in MOTOR_PARAMS.items():
        if key not in motor:
            raise ParamsError(f"{where}: missing motor parameter 'motor.{key}'")
        _check_number(motor[key], f"motor.{key}", spec, False, where)
    effects = data["effects"]
    for name in effects:
        _check_effect_name(name, where)
    for name, spec in EFFECTS.items():
        if name not in effects:
            raise ParamsError(f"{where}: missing effect 'effects.{name}'")
        entry = effects[name]
        if not isinstance(entry, dict):
            raise ParamsError(f"{where}: 'effects.{name}' must be a JSON object")
        if not isinstance(entry.get("enabled"), bool):
            raise ParamsError(f"{where}: 'effects.{name}.enabled' must be true or false")
        for key in sorted(set(entry) - set(spec) - {"enabled"}):
            raise ParamsError(f"{where}: unknown parameter 'effects.{name}.{key}'; known: {', '.join(spec)}")
        for key, key_spec in spec.items():
            if key not in entry:
                raise ParamsError(f"{where}: missing parameter 'effects.{name}.{key}'")
            _check_number(entry[key], f"effects.{name}.{key}", key_spec, (name, key) in INTEGER_PARAMS, where)
    coulomb = effects["coulomb_friction"]
    if coulomb["breakaway"] < coulomb["kinetic"]:
        raise ParamsError(f"{where}: 'effects.coulomb_friction.breakaway' ({coulomb['breakaway']}) must be "
                          f">= 'kinetic' ({coulomb['kinetic']})")
