"""What switching each identified effect off costs on held-out data (no refit): the README's switch-off table."""

from __future__ import annotations

from simulator.plant import PlantParams
from simulator.plant.fidelity import (
    DEFAULT_OBSERVER_GAIN,
    Episodes,
    evaluate,
    physics_rollout,
)

READING_ONLY = ("quantization", "sensor_noise")
"""Encoder effects: rollouts predict the true position, so switching them off changes no figure."""
KEYS = ("one_step_rmse", "rollout_10", "rollout_25", "rollout_50")


def ablation(params: PlantParams, episodes: Episodes, max_starts: int | None = 6000) -> dict:
    """Per enabled effect: its values, the held-out figures with it off, and the relative worsening."""
    gain = float(params.notes.get("observer_gain", DEFAULT_OBSERVER_GAIN))

    def figures(trial: PlantParams) -> dict[str, float]:
        return evaluate(lambda rows, steps, h: physics_rollout(trial, episodes, rows, steps, h, observer_gain=gain),
                        episodes, max_starts=max_starts)

    base = figures(params)
    out = {"_all_on": base}
    for effect in params.enabled_effects:
        values = {k: v for k, v in params.effects[effect].items() if k != "enabled"}
        if effect in READING_ONLY:
            out[effect] = {"values": values, "reading_only": True}
            continue
        off = figures(params.with_effects(off=[effect]))
        out[effect] = {"values": values, **{f"{k}_off": off[k] for k in KEYS},
                       **{f"{k}_worsening": (off[k] - base[k]) / base[k] for k in KEYS}}
    return out
