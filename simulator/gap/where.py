"""Where the gap lies: shares of the simulator's squared error by region, phase of motion, session and time.

Each held-out start falls in exactly one region of each map, so shares add up to one:

| map      | regions                                                                               |
|----------|---------------------------------------------------------------------------------------|
| phase    | far from data (1-NN only), saturated command, reversal, breakaway, at rest, cruising  |
| state    | a position x velocity grid (``POS_EDGES`` x ``VEL_EDGES``)                             |
| voltage  | bins of the applied command (``VOLTAGE_EDGES``)                                        |
| session  | the recording session                                                                 |
| time     | early in an episode (its first 50 steps) or later; first, middle or last third of a session |

Phases are read off the recording around the start, first match wins: *far from data*, the
1-NN model's nearest recorded state is over ``far_distance`` away; *saturated*, |command| >=
``saturated``; *reversal*, the command or the motion changed sign in the last ``reversal_steps``
steps (counting commands of at least ``reversal_command`` and speeds of at least ``reversal_speed``); *breakaway*, at rest with a command and moving within ``breakaway_steps`` steps; *at
rest*, not moving; *cruising*, the rest. A share's interval comes from a bootstrap over episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from simulator.gap.models import METRICS, Starts

POS_EDGES = np.array([-np.inf, -0.45, -0.25, -0.1, 0.0, 0.1, 0.25, 0.45, np.inf])
VEL_EDGES = np.array([-np.inf, -0.015, -0.005, -0.0005, 0.0005, 0.005, 0.015, np.inf])
VOLTAGE_EDGES = np.array([-np.inf, -0.85, -0.45, -0.05, 0.05, 0.45, 0.85, np.inf])
PHASES = ("far from data", "saturated command", "reversal", "breakaway", "at rest", "cruising")
PHASE_WORDS = {
    "far from data": "starts far from any recorded state the 1-NN model holds",
    "saturated command": "starts under a saturated command (|u| >= 0.9)",
    "reversal": "starts within a few steps of a reversal of command or motion",
    "breakaway": "starts at rest under a command, the wheel breaking away within a few steps",
    "at rest": "starts at rest",
    "cruising": "starts while the wheel cruises (moving, no recent reversal)",
}


@dataclass(frozen=True)
class WhereSettings:
    """Thresholds of the phases of motion (see the module docstring)."""

    far_distance: float = 0.01
    """1-NN distance (pos, vel, voltage units) beyond which a start is far from the recorded data."""
    saturated: float = 0.9
    """|command| at or above this is a saturated command."""
    reversal_steps: int = 5
    """A sign change of command or motion this many steps back or fewer makes a reversal."""
    reversal_command: float = 0.25
    """Only commands at least this large count for a reversal of command (a dither about 0 does not)."""
    reversal_speed: float = 3 / 11208
    """Only speeds at least this large (rev/step; 3 encoder counts) count for a reversal of motion
    (the encoder's +-1 count jitter at rest does not)."""
    breakaway_steps: int = 3
    """A wheel at rest that moves within this many steps is breaking away."""
    bootstrap: int = 300
    """Bootstrap resamples of episodes for the intervals."""
    confidence: float = 0.9
    """Two-sided level of the intervals."""
    seed: int = 0


def labels(starts: Starts, distance: np.ndarray | None, session_names: list[str], settings: WhereSettings
           ) -> dict[str, np.ndarray]:
    """Map name -> per-start region label (strings)."""
    episodes, rows, steps = starts.episodes, starts.rows, starts.steps
    column = steps + episodes.pad
    vel = episodes.vel
    pos_now, vel_now = episodes.pos[rows, column], vel[rows, column]
    vel_now = np.where(steps == 0, 0.0, vel_now)
    command = episodes.voltage[rows, column]
    back = column[:, None] - np.arange(settings.reversal_steps + 1)[None, :]
    past_command, past_motion = episodes.voltage[rows[:, None], back], vel[rows[:, None], back]
    past_command = np.where(np.abs(past_command) >= settings.reversal_command - 1e-9, np.sign(past_command), 0.0)
    past_motion = np.where(np.abs(past_motion) >= settings.reversal_speed - 1e-12, np.sign(past_motion), 0.0)
    reversal = _sign_changed(past_command) | _sign_changed(past_motion)
    ahead = column[:, None] + 1 + np.arange(settings.breakaway_steps)[None, :]
    moves_soon = np.any(vel[rows[:, None], ahead] != 0, axis=1)
    at_rest = vel_now == 0
    phase = np.full(len(rows), "cruising", dtype=object)
    for name, mask in reversed([
        ("far from data", distance > settings.far_distance if distance is not None else np.zeros(len(rows), bool)),
        ("saturated command", np.abs(command) >= settings.saturated - 1e-9),
        ("reversal", reversal),
        ("breakaway", at_rest & (command != 0) & moves_soon),
        ("at rest", at_rest),
    ]):
        phase[mask] = name
    pos_bin = np.digitize(pos_now, POS_EDGES[1:-1])
    vel_bin = np.digitize(vel_now, VEL_EDGES[1:-1])
    cell = np.array([f"pos {_edge(POS_EDGES, p)}, vel {_edge(VEL_EDGES, v)}" for p, v in zip(pos_bin, vel_bin)],
                    dtype=object)
    volt_bin = np.digitize(command, VOLTAGE_EDGES[1:-1])
    voltage = np.array([f"command {_edge(VOLTAGE_EDGES, b)}" for b in volt_bin], dtype=object)
    session = np.array([session_names[s] for s in starts.session], dtype=object)
    third = np.minimum((3 * starts.episode_rank) // np.maximum(starts.episodes_in_session, 1), 2)
    time = np.array([f"{'early' if s < 50 else 'later'} in episode, {('first', 'middle', 'last')[t]} third of session"
                     for s, t in zip(steps, third)], dtype=object)
    return {"phase": phase, "state": cell, "voltage": voltage, "session": session, "time": time,
            "_pos_bin": pos_bin, "_vel_bin": vel_bin}


def _sign_changed(signs: np.ndarray) -> np.ndarray:
    """Rows whose nonzero signs (column 0 newest) are not all the same."""
    positive = np.any(signs > 0, axis=1)
    negative = np.any(signs < 0, axis=1)
    return positive & negative


def _edge(edges: np.ndarray, index: int) -> str:
    low, high = edges[index], edges[index + 1]
    if np.isinf(low):
        return f"< {high:g}"
    if np.isinf(high):
        return f">= {low:g}"
    return f"{low:g}..{high:g}"


def shares(errors: dict[str, np.ndarray], region: np.ndarray, starts: Starts, settings: WhereSettings
           ) -> list[dict]:
    """Per region and metric: share of the summed squared error, its interval, share of starts, RMSE."""
    names = sorted(set(region))
    index = np.array([names.index(r) for r in region])
    episode_ids = np.unique(starts.rows, return_inverse=True)[1]
    n_episodes = episode_ids.max() + 1
    rng = np.random.default_rng(settings.seed)
    picks = rng.integers(0, n_episodes, (settings.bootstrap, n_episodes))
    tail = (1 - settings.confidence) / 2
    out = []
    for metric in METRICS:
        table = np.zeros((n_episodes, len(names)))
        np.add.at(table, (episode_ids, index), errors[metric])
        total = table.sum()
        resampled = table[picks].sum(axis=1)  # (bootstrap, regions)
        share_draws = resampled / np.maximum(resampled.sum(axis=1, keepdims=True), 1e-300)
        low, high = np.quantile(share_draws, [tail, 1 - tail], axis=0)
        for k, name in enumerate(names):
            member = index == k
            out.append({"region": name, "metric": metric, "share": float(table[:, k].sum() / total),
                        "ci": [float(low[k]), float(high[k])], "starts_share": float(member.mean()),
                        "rmse": float(np.sqrt(np.mean(errors[metric][member]))), "starts": int(member.sum())})
    return out


def where(errors: dict[str, np.ndarray], starts: Starts, distance: np.ndarray | None, session_names: list[str],
          settings: WhereSettings = WhereSettings()) -> dict:
    """Every map's shares, the position x velocity grid of the 50-step gap, and the top regions in words."""
    maps = labels(starts, distance, session_names, settings)
    result = {kind: shares(errors, maps[kind], starts, settings) for kind in ("phase", "state", "voltage", "session",
                                                                              "time")}
    result["grid"] = grid(errors["rollout_50"], maps["_pos_bin"], maps["_vel_bin"])
    result["top"] = top_regions(result)
    return result


def grid(values: np.ndarray, pos_bin: np.ndarray, vel_bin: np.ndarray) -> dict:
    """(velocity bins x position bins) share of the summed squared error and the mean squared error."""
    total = np.zeros((len(VEL_EDGES) - 1, len(POS_EDGES) - 1))
    count = np.zeros_like(total)
    np.add.at(total, (vel_bin, pos_bin), values)
    np.add.at(count, (vel_bin, pos_bin), 1)
    return {"share": (total / max(total.sum(), 1e-300)).tolist(), "starts": count.astype(int).tolist(),
            "mse": np.where(count > 0, total / np.maximum(count, 1), np.nan).tolist(),
            "pos_edges": [float(x) for x in POS_EDGES], "vel_edges": [float(x) for x in VEL_EDGES]}


def top_regions(result: dict, metric: str = "rollout_50", count: int = 3) -> list[str]:
    """The regions that hold most of the ``metric`` gap out of proportion to their starts, in words."""
    lines = []
    for kind in ("phase", "state", "voltage"):
        entries = [e for e in result[kind] if e["metric"] == metric and e["starts"] >= 20]
        entries.sort(key=lambda e: e["share"] - e["starts_share"], reverse=True)
        for entry in entries[:count if kind == "phase" else 1]:
            words = PHASE_WORDS.get(entry["region"], entry["region"])
            lines.append(f"{words}: {100 * entry['share']:.0f} % of the 50-step gap [{100 * entry['ci'][0]:.0f}, "
                         f"{100 * entry['ci'][1]:.0f}] on {100 * entry['starts_share']:.0f} % of the starts "
                         f"(RMSE {entry['rmse']:.4f} rev)")
    return lines


def session_label(source: str) -> str:
    return Path(source).stem
