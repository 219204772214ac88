"""NFQ's settings: one dataclass, a docstring per field, and its presets.

``NFQSettings()`` is the paper's best simulation setting with our fitting schedule (the
``paper`` preset); ``NFQSettings.faithful()`` the authors' fitting schedule on top of it;
``NFQSettings.tuned()`` the preset that learns a controller that works (README: "A controller
that works"). A preset is only values of these fields: there is one NFQ.

Every field's value is checked against its annotation by msgspec (strict: no bool for a number,
no float for a whole number, a sequence where a tuple is due, bounds from ``Meta``) before the
checks that relate fields; lists become tuples, whole numbers floats where a float is due, numpy
scalars Python ones. A wrong value fails here, with the field named, not later inside torch.
"""

from __future__ import annotations

import ast
import functools
import math
import typing
from dataclasses import dataclass, fields
from typing import Annotated, Any

import msgspec
import numpy as np
import torch
from msgspec import Meta

from learner.core.fused import MAX_WIDTH
from learner.core.network import layer_sizes
from learner.core.schedules import EXPLORATIONS, STARTS
from protocol.policy import DEFAULT_FEATURES, VALUE_TRANSFORMS, feature_columns
from protocol.task import replace_fields

LOG_SPREAD = 1000.0
"""The log transform maps Q in [0, 1] to log(1 + 1000 Q) / log(1001): one step's cost (0.001) to 0.1."""


def to_network(q: torch.Tensor, transform: str) -> torch.Tensor:
    """A Q value (cost-to-go in [0, 1]) to the value the network's sigmoid output is fitted to."""
    q = q.clamp(0.0, 1.0)
    if transform == "sqrt":
        return q.sqrt()
    if transform == "log":
        return torch.log1p(LOG_SPREAD * q) / np.log1p(LOG_SPREAD)
    return q


def from_network(y: torch.Tensor, transform: str) -> torch.Tensor:
    """Inverse of to_network: the network's output back to a cost-to-go."""
    if transform == "sqrt":
        return y * y
    if transform == "log":
        return torch.expm1(y * np.log1p(LOG_SPREAD)) / LOG_SPREAD
    return y


@dataclass(frozen=True)
class NFQSettings:
    """One learning run; defaults are the paper's best simulation settings with our fitting schedule."""

    episodes: int = 300
    """Episodes to learn for (one NFQ iteration after each)."""
    parameters: int = 91
    """Q network size: 39, 61, 91, 121 or 171 parameters (4-4-3-1 ... 4-10-10-1)."""
    hint_percent: float = 2.0
    """Hint-to-goal rows, as a percentage of the transitions collected so far."""
    hint_voltage: Annotated[float, Meta(ge=0, le=1)] = 0.2
    """Hint states draw their voltage uniformly in [-hint_voltage, hint_voltage]."""
    exploration: str = "linear"
    """Exploration schedule: none, constant_2, constant_10, linear or exponential."""
    explore_run: int = 1
    """Exploring steps come in runs of 1..explore_run repeats of one random action (1: plain epsilon-greedy)."""
    reset_every: int = 50
    """Re-initialise network and optimiser every this many episodes (0: never)."""
    reset_until: Annotated[float, Meta(ge=0, le=1)] = 1.0
    """No resets after this fraction of the run (1: reset all along, as the paper)."""
    starts: str = "curriculum_exponential"
    """Start positions: gaussian_0.15, gaussian_0.3, uniform, curriculum_linear, curriculum_exponential."""
    curriculum_full_at: Annotated[float, Meta(gt=0, le=1)] = 2 / 3
    """Fraction of the run after which a curriculum reaches the full start range."""
    curriculum_rate: Annotated[float, Meta(gt=0)] = 1.0
    """Growth of the exponential curriculum's range per episode, in e-folds (the authors: 1)."""
    gamma: float = 1.0
    """Discount factor (the authors' code: 1, a minimum-time task with a terminal failure)."""
    max_epochs: int = 150
    """Rprop epochs per NFQ iteration at most (the authors: exactly 150)."""
    tolerance: Annotated[float, Meta(ge=0)] = 1e-4
    """Stop Rprop when the loss fell by less than this fraction over ``window`` epochs; 0 = fixed epochs."""
    window: Annotated[int, Meta(ge=1)] = 10
    """Epochs over which convergence is judged."""
    min_epochs: Annotated[int, Meta(ge=0)] = 20
    """Epochs always run in an iteration before convergence may stop it."""
    reset_epochs: int = 300
    """Rprop epochs at most in the iteration right after a network reset (a fit from scratch)."""
    weight_decay: Annotated[float, Meta(ge=0, le=1)] = 0.0
    """L2 penalty on the network's weights in every fit (0: none, the paper). Without resets, thousands of
    warm-started fits let Rprop drive saturated units' weights to 10^5 and beyond."""
    step_cost_factor: float = 1.0
    """The learner weighs each step's cost (0.001, 0.002 moving away) by this factor; failure stays 1. Above 1
    a long stall costs as much as a failure, so stalling below the breakaway command stops being the safe choice."""
    goal_margin: Annotated[float, Meta(ge=0, lt=1)] = 0.0
    """The learner counts a landing as in the goal set only this fraction of ``goal_pos`` and
    ``goal_vel`` inside its edges (a landing in the band between costs a step; hint rows lie inside).
    A Q network is smooth across the goal's edge, so a greedy policy may settle a hair outside it,
    below the command that breaks the wheel away, and sit there (0: the task's goal set, the paper)."""
    mirror: bool = False
    """Also learn from every transition's mirror image (all features negated, the other action): the task is
    symmetric about the target, so the network sees both directions of every manoeuvre."""
    return_bound: bool = False
    """Cap each transition's target by the cost its own episode went on to pay (a whole episode that ended
    in the goal set or the forbidden one: a cost any policy can match, so an upper bound on the optimal
    Q); the lowest such cost of a repeated row. Off: plain NFQ targets (the paper)."""
    weigh_repeats: bool = True
    """A transition seen k times weighs k in the fit (the full batch); off: every distinct row weighs the same."""
    iterations: int = 1
    """NFQ iterations (new targets, then a fit) after each episode (the paper: 1)."""
    action_gap: float = 0.0
    """Advantage-learning factor in [0, 1): the worse action's target rises by this share of its gap (0: plain NFQ)."""
    value_transform: str = "log"
    """What the sigmoid output is fitted to: the Q value itself (the paper), its square root, or log(1+1000Q)."""
    input_scale: tuple[float, ...] = (1.0, 1.0, 1.0)
    """Factors on the state features (in ``features`` order) before they enter the network (the paper: none)."""
    features: tuple[str, ...] = DEFAULT_FEATURES
    """State features the network reads, from pos, vel, voltage, pending (the paper: the first three).
    ``pending`` is the command already sent: with the actuation delay, the state without it is not Markov."""
    hidden: tuple[int, ...] = ()
    """Hidden layer widths (at most ``learner.core.fused.MAX_WIDTH``, 32, each); empty: those of ``parameters``' paper shape."""
    fit_rows: Annotated[int, Meta(ge=256)] | None = None
    """Rows one fit uses at most: drawn anew at every iteration, in proportion to their weight, so
    that an iteration's cost stays bounded however many rows arrive (None: every row, the paper)."""
    population: Annotated[int, Meta(ge=1, le=64)] = 1
    """Networks learned side by side from one seed (each its own initialisation, hint rows and
    episodes); with ``validate_every`` the best any of them showed is the run's. Member 0's run is
    the run of a population of 1, bit for bit (lanes never couple)."""
    validate_every: Annotated[int, Meta(ge=0)] = 0
    """Every this many episodes each network is run greedily from validation starts of the run's own
    (never the evaluation's) and the best seen so far kept as the run's network (0: no validation,
    the run's network is its last: the paper)."""
    validate_from: Annotated[float, Meta(ge=0, le=1)] = 0.3
    """Fraction of the run before which no network is a candidate (early ones succeed by chance)."""
    select_margin: Annotated[float, Meta(ge=0, le=1)] = 0.0
    """How validation picks the run's network: 0, the lowest mean cost (the task's measure, where a
    start that fails outweighs 250 slow steps); above 0, the fewest mean steps to goal among the
    networks whose validation success is within this margin of the best success any showed."""
    validation_starts: Annotated[int, Meta(ge=1, le=10_000)] = 100
    """Starts of a validation, uniform over the start range, drawn from the run's own seed."""
    lookahead: Annotated[int, Meta(ge=0, le=6)] = 0
    """Act through a lookahead of this many steps (``learner.core.lookahead``): the first action of the
    cheapest of the 2^d action sequences rolled out in the run's own 1-NN model of its transitions,
    valued by the network at their end; the runs learn and validate that way (0: the network's greedy
    action, the paper)."""
    greedy_members: Annotated[int, Meta(ge=0, le=63)] = 0
    """With ``lookahead``: the first this many members of each run's population act (learn and
    validate) greedily all the same, so that the validation chooses between a network acting alone
    and one acting through its model, whichever the run's own starts favour (less than ``population``)."""
    seed: Annotated[int, Meta(ge=0)] = 0
    """Seeds network initialisation, start positions, exploration and hint rows."""

    def __post_init__(self) -> None:
        for name, annotation in _field_types().items():
            value = _plain(getattr(self, name))
            try:
                checked = msgspec.convert(value, annotation, strict=True)
            except msgspec.ValidationError as error:
                raise ValueError(_type_message(name, value, error)) from None
            for number in (checked if isinstance(checked, tuple) else (checked,)):
                if isinstance(number, float) and not math.isfinite(number):
                    raise ValueError(f"NFQSettings.{name} = {value!r}: expected finite numbers")
            object.__setattr__(self, name, checked)  # frozen: the checked (normalised) value replaces the given one
        layer_sizes(self.parameters)
        feature_columns(self.features)
        if len(self.input_scale) != len(self.features):
            raise ValueError(f"NFQSettings.input_scale needs one factor per feature ({', '.join(self.features)}), "
                             f"got {len(self.input_scale)}")
        if not 0 < self.step_cost_factor <= 100:
            raise ValueError(f"NFQSettings.step_cost_factor must lie in (0, 100], got {self.step_cost_factor}")
        if self.goal_margin > 0 and not {"pos", "vel", "voltage"} <= set(self.features):
            raise ValueError(f"NFQSettings.goal_margin = {self.goal_margin} needs the features pos, vel and voltage "
                             f"(the goal set and the step cost read them), got {', '.join(self.features)}")
        if self.explore_run < 1:
            raise ValueError(f"NFQSettings.explore_run must be >= 1, got {self.explore_run}")
        if any(not 1 <= int(width) <= MAX_WIDTH for width in self.hidden):  # the fit kernel's widest layer
            raise ValueError(f"NFQSettings.hidden widths must lie in 1..{MAX_WIDTH}, got {self.hidden}")
        if self.exploration not in EXPLORATIONS:
            raise ValueError(f"unknown exploration '{self.exploration}'; choose one of {', '.join(EXPLORATIONS)}")
        if self.value_transform not in VALUE_TRANSFORMS:
            raise ValueError(f"unknown value_transform '{self.value_transform}'; choose one of {', '.join(VALUE_TRANSFORMS)}")
        if self.starts not in STARTS:
            raise ValueError(f"unknown starts '{self.starts}'; choose one of {', '.join(STARTS)}")
        if self.episodes < 1 or self.iterations < 1 or self.max_epochs < 1 or self.reset_epochs < 1 or self.reset_every < 0 or not 0 <= self.hint_percent < 100:
            raise ValueError(f"NFQSettings out of range: episodes={self.episodes}, iterations={self.iterations}, max_epochs={self.max_epochs}, "
                             f"reset_every={self.reset_every}, hint_percent={self.hint_percent}")
        if not 0 <= self.action_gap < 1:
            raise ValueError(f"NFQSettings.action_gap must lie in [0, 1), got {self.action_gap}")
        if self.population > 1 and not self.validate_every:
            raise ValueError(f"NFQSettings.population = {self.population} needs validate_every > 0 (which member's "
                             f"network is the run's is decided by validation)")
        if self.greedy_members and (not self.lookahead or self.greedy_members >= self.population):
            raise ValueError(f"NFQSettings.greedy_members = {self.greedy_members} needs lookahead > 0 and a larger "
                             f"population (got lookahead={self.lookahead}, population={self.population}): some member "
                             f"must act through the lookahead (with a population of 1 or no lookahead, set greedy_members=0)")
        if not 0 < self.gamma <= 1:
            raise ValueError(f"NFQSettings.gamma must lie in (0, 1], got {self.gamma}")

    @classmethod
    def paper(cls, **changes) -> "NFQSettings":
        """The paper's best simulation settings (with our fitting schedule): the defaults."""
        return cls(**changes)

    @classmethod
    def tuned(cls, **changes) -> "NFQSettings":
        """The preset that learns a controller that works (``TUNED``; README: "A controller that works")."""
        return cls(**{**TUNED, **changes})

    @classmethod
    def preset(cls, name: str, **changes) -> "NFQSettings":
        """``paper`` or ``tuned``, with ``changes`` on top."""
        if name not in PRESETS:
            raise ValueError(f"unknown preset '{name}'; choose one of {', '.join(PRESETS)}")
        return cls.tuned(**changes) if name == "tuned" else cls.paper(**changes)

    @classmethod
    def faithful(cls, **changes) -> "NFQSettings":
        """The authors' fitting schedule: exactly 150 Rprop epochs in every iteration."""
        return cls(**{"tolerance": 0.0, "min_epochs": 0, "reset_epochs": 150, "value_transform": "identity", **changes})

    @property
    def sizes(self) -> tuple[int, ...]:
        """Layer sizes of the Q network: the features and the action in, hidden layers, one output."""
        hidden = tuple(int(width) for width in self.hidden) or layer_sizes(self.parameters)[1:-1]
        return (len(self.features) + 1, *hidden, 1)

    @property
    def parameter_count(self) -> int:
        """Weights and biases of the Q network (``parameters`` for the paper's shapes)."""
        return sum(fan_in * fan_out + fan_out for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:]))

    def replace(self, **changes) -> "NFQSettings":
        """A copy with some fields changed; unknown field names raise a clear error."""
        return replace_fields(self, changes, "NFQ setting")


def parse_overrides(pairs: list[str], settings: NFQSettings) -> NFQSettings:
    """``key=value`` pairs onto NFQSettings; values are Python literals or bare words (strings).

    Raises ValueError naming the pair or the field (NFQSettings checks every value's type)."""
    changes = {}
    for pair in pairs:
        if "=" not in pair:
            raise ValueError(f"--set expects key=value, got '{pair}'")
        key, raw = pair.split("=", 1)
        key = key.strip()
        if key in changes:
            raise ValueError(f"--set gives '{key}' twice")
        try:
            value = ast.literal_eval(raw.strip())
        except (ValueError, SyntaxError, MemoryError, RecursionError):
            value = raw
        changes[key] = value
    return settings.replace(**changes)


@functools.cache
def _field_types() -> dict[str, Any]:
    """Each NFQSettings field's annotation, resolved (``Annotated`` bounds kept) for msgspec."""
    hints = typing.get_type_hints(NFQSettings, include_extras=True)
    return {f.name: hints[f.name] for f in fields(NFQSettings)}


def _plain(value: Any) -> Any:
    """numpy scalars and arrays as Python numbers and tuples (accepted as ever), anything else as is."""
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return tuple(value.tolist())
    if isinstance(value, (list, tuple)):
        return tuple(_plain(item) for item in value)
    return value


def _type_message(name: str, value: Any, error: msgspec.ValidationError) -> str:
    """msgspec's 'Expected `int`, got `float` - at `$[1]`' as 'NFQSettings.name[1] = value: expected ...'."""
    text, _, at = str(error).partition(" - at `$")
    text = text.replace("`array`", "a tuple")
    return f"NFQSettings.{name}{at.rstrip('`')} = {value!r}: {text[:1].lower()}{text[1:]}"


PRESETS = ("paper", "tuned")
TUNED: dict = {
    # the delay makes (pos, vel, voltage) non-Markov: the command already sent decides the next steps
    "features": ("pos", "vel", "voltage", "pending"),
    "input_scale": (1.0, 1.0, 1.0, 1.0),
    # the Q values that decide the breakaway differ by less than a small network's fit error: 32-32
    # (1,249 parameters) against 24-24 (769), 4 seeds, evaluation starts: plant steps to goal 1.28x ->
    # 1.17x the oracle's (fewer than bang-bang), 1-NN 2.14x -> 1.55x at about the same success; 24-24
    # had beaten 16-16 on the 1-NN model's success (0.863 -> 0.900 on tuning starts, seed 1001)
    "hidden": (32, 32),
    # the greedy policy swings from iteration to iteration (0.46 to 1.0 on validation starts within 50
    # episodes): the run's network is the best it showed on starts of its own (RESULTS.md)
    "validate_every": 10,
    # one random action held for up to 8 steps reaches the fast, far states a coin per step never does
    # (plant, 4 seeds, starts of seeds 1001 and 777: mean steps to goal 22.1/22.7 -> 21.3/20.4)
    "explore_run": 8,
    # a break-away that once reached the goal keeps its cost as a ceiling on its target (1-NN model, 8
    # seeds, tuning starts of seeds 7 / 1001: greedy success 0.895 / 0.887 -> 0.946 / 0.947);
    # RESULTS.md "the cost a run went on to pay"
    "return_bound": True,
    # 100 validation starts cannot see a network that fails from 1 start in 200 (the plant's stalls
    # just outside the goal): chosen by mean cost on 500 starts, 1,000 fresh starts per seed, 8 seeds
    # (tests/bench/selection.py): plant 0.9980 -> 0.9987 at 19.30 -> 19.35 steps, 1-NN 0.937 both ways
    # (RESULTS.md "validation that sees 1 in 200")
    "validation_starts": 500,
    # the plant's last failures were stalls at rest a hair outside the goal (the network is smooth across
    # its edge, stiction holds the wheel): learning towards a goal set 10 % narrower, 8 seeds
    # (controllers.py): plant 0.9988 / 0.9938 -> 0.9988 / 1.00 at 1.22x -> 1.12x the oracle's steps (fewer
    # than bang-bang's 1.18x), 1-NN 0.95 / 0.949 at 2.20x -> 0.93 / 0.928 at 1.75x, within its seeds'
    # spread (RESULTS.md "a goal set narrower for the learner")
    "goal_margin": 0.1,
    # seeds spread most in the 1-NN model (0.79-1.00 greedy success over 8): two members per run, the
    # validation choosing between their networks; a member's run is its own, so the first member's is
    # the run without a population (8 seeds, evaluation starts, fixed / seed 2612's: 1-NN 0.929 / 0.918 ->
    # 0.97 / 0.953 at 25.3 -> 23.0 steps; RESULTS.md "seeds that do not depend on their neighbours")
    # in the 1-NN model the greedy network's steps stayed long (1.70x the oracle's, more than bang-bang's):
    # three members, the first two as above and a third acting through a 3-step lookahead in the run's
    # own model, the validation choosing the network and its kind (8 seeds, evaluation starts, fixed /
    # seed 2612's: 1-NN 0.97 / 0.9525 at 1.70x / 1.78x -> 0.9625 / 0.955 at 1.36x / 1.37x, fewer steps
    # than bang-bang's; the plant's figures unchanged, 0.9988 / 1.00 at 1.10x / 1.13x; RESULTS.md "a
    # population of both kinds as the preset")
    "population": 3,
    "lookahead": 3,
    "greedy_members": 2,
}
"""What the ``tuned`` preset changes from the paper's settings (each change's share: README ablation)."""
