"""Look-alikes: effects that explain much the same gap, told apart by what only one of them does.

Held-out errors over every start can favour the wrong one of two look-alikes (a friction law the
library lacks, fitted as a tyre twist; a periodic torque taken up by friction and a dead zone).
Each group below names a *telling subset*: the starts where the two mechanisms part ways by
their physics, and the experiment that would fill it. Two candidates of a group that both gain
are compared there (their paired held-out errors on the subset, bootstrap over episodes); a
periodic torque is tested by the line it leaves in the residuals against position.

| group | telling starts | what differs | experiment to settle it |
|---|---|---|---|
| Coulomb friction / tyre wind-up / chain slack | at rest after a move | stiction holds until the breakaway, the twisted tyres spring the wheel back, the slack lets the motor run free first | stop after a move, then small commands both ways |
| dead zone / Coulomb friction | small commands (abs <= 0.2) | a dead zone drops small commands whatever the motion; friction brakes a coasting wheel | slow command ramps from rest and while coasting |
| centring pull / steering lock | beyond 0.3 rev | a stiffening pull grows smoothly, a lock stops the wheel at its position | starts beyond 0.35 rev |
| periodic torque / friction, dead zone | all (line in the residuals) | a torque periodic in position leaves a spectral line in the residuals | slow cruising over a whole revolution |
| cut-out / heating | late in long episodes | the heating sags over seconds, the cut-out within tenths | stalls of 2 s at 0.5, then rest |
| command limit / cut-out | a large command while the wheel runs fast with it | a command limit caps the speed a large command reaches, the cut-out (over-current) lets the wheel run up once its current falls | full commands held for 1 s from rest |
| latency / chain slack | just after a reversal of command | a delay shifts every response, slack only reversals | command reversals at speed |

``decide`` returns which of two candidates the telling subset favours (or neither), with a
sentence and, when neither, the experiment and about how many episodes of it would settle it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulator.gap.judge import SelectSettings, Trial, per_episode
from simulator.gap.models import Starts

COUNT = 1 / 11208
LINE_RATIO = 20.0
"""A residual line at least this many times the median power of the scan is a periodic torque: with
no periodic structure the largest of 80 powers is about 6x their median (exponential powers)."""
CYCLES = np.arange(1, 81)
MAX_EPISODES_QUOTED = 10
"""The episodes a tie would need are quoted up to this many times those held out: beyond, the
difference is too close to none for the count to mean anything (one case asked for 143,908)."""
LARGE_COMMAND = 0.5
"""A command at least this large is what a command limit cuts (the fits bound the limit to 0.3-1.0)."""
FAST_QUANTILE = 0.99
"""The recording's top speed, robust to a spike: this quantile of the held-out episodes' speeds."""


@dataclass(frozen=True)
class Group:
    members: frozenset
    subset: str
    horizon: int
    differs: str
    experiment: str


GROUPS = (
    Group(frozenset(("coulomb_friction", "tyre_windup", "backlash")), "rest_after_move", 10,
          "at rest after a move, stiction holds the wheel until the drive breaks away, twisted tyres spring it back "
          "against its last motion, chain slack lets the motor run free before the wheel follows",
          "episodes that stop the wheel after a move of about 0.1 rev, wait 0.3 s, then command 0.1-0.3 one way and "
          "then the other, each for 0.5 s"),
    Group(frozenset(("dead_zone", "coulomb_friction")), "small_command", 10,
          "under small commands a dead zone applies nothing whatever the motion, friction brakes a coasting wheel "
          "and yields to a command that exceeds it",
          "episodes of slow command ramps from 0 to 0.4 over 2 s, from rest and while the wheel coasts"),
    Group(frozenset(("spring_load", "end_stop")), "far", 25,
          "beyond 0.3 rev a stiffening centring pull grows smoothly, a steering lock stops the wheel at its position",
          "episodes starting beyond 0.35 rev (start range 0.35-0.6 rev either side) under small commands"),
    Group(frozenset(("cogging", "coulomb_friction", "dead_zone")), "slow_cruise", 10,
          "a torque periodic in position leaves a spectral line in the residuals against position, friction and a "
          "dead zone do not",
          "episodes of slow cruising (a constant command just above the breakaway) over a whole revolution"),
    Group(frozenset(("current_limit", "thermal_drift")), "late", 50,
          "heating sags the drive over seconds, the cut-out within tenths of a second",
          "episodes that hold the wheel stalled at 0.5 for 2 s, then rest 5 s, repeated"),
    Group(frozenset(("saturation", "current_limit")), "fast_run", 10,
          "with a large command and the wheel running fast with it, a command limit still caps the drive (and so "
          "the speed), the cut-out has let go (a running motor draws little current)",
          "episodes that hold commands of 0.6-1.0 for 1 s from rest, both ways"),
    Group(frozenset(("latency", "backlash")), "after_reversal", 10,
          "a delay shifts every response, chain slack only those after a reversal",
          "episodes of command reversals at speed (0.5 one way, then the other, every 0.5 s)"),
)


def groups_of(a: str, b: str) -> list[Group]:
    return [g for g in GROUPS if a in g.members and b in g.members]


def subset_mask(name: str, held: Starts) -> np.ndarray:
    """Which held-out starts are telling for ``name`` (see the module docstring)."""
    e, rows, column = held.episodes, held.rows, held.steps + held.episodes.pad
    vel, pos, volt = e.vel, e.pos, e.voltage
    if name == "rest_after_move":
        still = (np.abs(vel[rows, column]) <= COUNT) & (np.abs(vel[rows, column - 1]) <= COUNT)
        moved = np.abs(pos[rows, column] - pos[rows, np.maximum(column - 20, 0)]) >= 10 * COUNT
        return still & moved & (held.steps >= 5)
    if name == "small_command":
        return np.abs(volt[rows, column]) <= 0.2
    if name == "far":
        return np.abs(pos[rows, column]) > 0.3
    if name == "slow_cruise":
        return (np.abs(vel[rows, column]) > COUNT) & (np.abs(vel[rows, column]) < 20 * COUNT)
    if name == "late":
        return held.steps >= 100
    if name == "fast_run":
        speed = np.abs(vel[rows, column])
        top = np.quantile(np.abs(vel[held.rows]), FAST_QUANTILE)
        return (np.abs(volt[rows, column]) >= LARGE_COMMAND) & (vel[rows, column] * volt[rows, column] > 0) \
            & (speed >= 0.5 * top)
    if name == "after_reversal":
        flip = np.sign(volt[rows, column]) * np.sign(volt[rows, np.maximum(column - 3, 0)]) < 0
        return flip
    raise ValueError(f"unknown telling subset '{name}'")


@dataclass
class Decision:
    winner: str | None
    """The effect the telling starts favour, or None."""
    sentence: str
    experiment: str = ""
    episodes_needed: int | None = None


def decide(a: Trial, b: Trial, held: Starts, settings: SelectSettings) -> Decision | None:
    """Which of look-alikes ``a`` and ``b`` the telling starts favour; None when they form no group."""
    found = groups_of(a.effect, b.effect)
    if not found:
        return None
    group = found[0]
    if "cogging" in (a.effect, b.effect):
        line = periodic_line(a, b, held)
        if line is not None:
            return line
    mask = subset_mask(group.subset, held)
    metric = f"rollout_{group.horizon}"
    if mask.sum() < 20 or len(np.unique(held.rows[mask])) < 4:
        return Decision(None, f"{group.differs}; only {int(mask.sum())} held-out starts are of that kind",
                        group.experiment, None)
    ea = per_episode(np.where(mask, a.errors[metric], 0.0), held)
    eb = per_episode(np.where(mask, b.errors[metric], 0.0), held)
    total = ea.sum() + eb.sum()
    rng = np.random.default_rng(settings.seed + 3)
    picks = rng.integers(0, len(ea), (settings.bootstrap, len(ea)))
    difference = (eb[picks].sum(axis=1) - ea[picks].sum(axis=1)) / np.maximum(ea[picks].sum(axis=1) + eb[picks].sum(axis=1), 1e-300)
    tail = (1 - settings.confidence) / 2
    low, high = np.quantile(difference, [tail, 1 - tail])
    estimate = (eb.sum() - ea.sum()) / max(total, 1e-300)
    where = (f"on the {int(mask.sum())} held-out starts where they part ways ({group.differs}), the {group.horizon}-step "
             f"errors of {a.effect} and {b.effect} differ by {100 * estimate:+.0f} % [{100 * low:+.0f}, {100 * high:+.0f}]")
    if low > 0:
        return Decision(a.effect, f"{a.effect} rather than {b.effect}: {where}")
    if high < 0:
        return Decision(b.effect, f"{b.effect} rather than {a.effect}: {where}")
    n = len(ea)
    half = (high - low) / 2
    needed = None if abs(estimate) < 1e-9 else max(1, math.ceil(n * (half / abs(estimate)) ** 2) - n)
    if needed is not None and needed > MAX_EPISODES_QUOTED * n:
        needed = None  # a difference this close to none gives no count worth quoting: the experiment alone
    return Decision(None, f"cannot tell {a.effect} from {b.effect}: {where}", group.experiment, needed)


def periodic_line(a: Trial, b: Trial, held: Starts) -> Decision | None:
    """Cogging against a look-alike by the residual line against position: the model that leaves no
    line (and the data's line is real) wins; None when neither model's residuals show a line."""
    ratios = {t.effect: line_ratio(t, held) for t in (a, b)}
    cog, other = (a, b) if a.effect == "cogging" else (b, a)
    if ratios[other.effect] >= LINE_RATIO and ratios[cog.effect] < LINE_RATIO:
        return Decision("cogging", f"cogging rather than {other.effect}: with {other.effect} the one-step residuals "
                                   f"keep a line periodic in position {ratios[other.effect]:.0f}x the scan's median "
                                   f"power (no periodic structure gives about 6x); with cogging {ratios['cogging']:.0f}x")
    if ratios[cog.effect] >= LINE_RATIO and ratios[other.effect] < LINE_RATIO:
        return Decision(other.effect, f"{other.effect} rather than cogging: the cogging model leaves a periodic "
                                      f"line ({ratios['cogging']:.0f}x) that {other.effect} does not")
    return None


def line_ratio(trial: Trial, held: Starts) -> float:
    """The largest power over 1-80 cycles/rev of a model's one-step residuals against position, over the median."""
    e, rows, column = held.episodes, held.rows, held.steps + held.episodes.pad
    _, predicted = trial.model.predict(e, rows, held.steps, 1)
    residual = (e.pos[rows, column + 1] - e.pos[rows, column]) - predicted
    pos = e.pos[rows, column]
    power = np.abs(np.exp(2j * np.pi * CYCLES[:, None] * pos[None, :]) @ residual / len(residual)) ** 2
    return float(power.max() / max(np.median(power), 1e-300))


def tie_reason(best: Trial, ties: list[Trial], held: Starts, before: np.ndarray, settings: SelectSettings) -> str:
    """Why the data cannot tell the tied effects apart: the interval of their paired difference, how
    alike their predictions are, and (for look-alikes) what tells them apart and what to record."""
    remaining = math.sqrt(np.mean(best.errors["rollout_50"]))
    a, _ = best.model.predict(held.episodes, held.rows, held.steps)
    parts = []
    for other in ties:
        b, _ = other.model.predict(held.episodes, held.rows, held.steps)
        apart = math.sqrt(np.mean((a[:, -1] - b[:, -1]) ** 2))
        difference = (other.episode_errors.sum() - best.episode_errors.sum()) / before.sum()
        alike = (f"their 50-step predictions are {apart:.4f} rev apart RMS against a remaining error of "
                 f"{remaining:.4f} rev, so they predict alike" if apart < 0.3 * remaining else
                 f"their 50-step predictions are {apart:.4f} rev apart RMS against a remaining error of "
                 f"{remaining:.4f} rev: they explain different starts, equally well overall")
        text = (f"{best.effect} and {other.effect}: held-out errors differ by {100 * difference:+.1f} % of the gap, "
                f"within the bootstrap interval of no difference over {len(before)} held-out episodes; {alike}")
        decision = decide(best, other, held, settings)
        if decision is not None:
            text += f"; {decision.sentence}"
            if decision.experiment:
                count = f"about {decision.episodes_needed} " if decision.episodes_needed else ""
                text += f"; to settle it, record {count}{decision.experiment}"
        parts.append(text)
    return "; ".join(parts)
