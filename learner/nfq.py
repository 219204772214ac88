"""Neural Fitted Q iteration (Riedmiller 2005) as the paper runs it, for many lanes at once.

One episode per lane, then one NFQ iteration per lane:

1. act for an episode: greedy on the current Q network, epsilon-random by the schedule;
2. add its transitions to the lane's pattern set (growing batch), and hint-to-goal rows
   (random goal states, any action, target 0) up to ``hint_percent`` of the transitions;
   a row that repeats an earlier one exactly is kept once with a count (``learner.patterns``:
   the same loss over fewer rows);
3. targets ``c + gamma * min_b Q(s', b)`` for both actions in one pass, just ``c`` where s'
   is forbidden (terminal), 0 for hint rows;
4. every ``reset_every`` episodes, re-initialise the network and Rprop state (the targets
   were already computed by the old network, as the authors do);
5. full-batch Rprop on all rows, warm-started from the previous network, until the loss has
   converged or ``max_epochs`` (the faithful setting: exactly 150 epochs every time).

Where this departs from the authors' code, and why (``NFQSettings.faithful()`` undoes the
fitting changes):

- hint-to-goal rows are ``hint_percent`` of the transitions, as the paper says (their code
  adds a single row);
- the sigmoid output is fitted to ``log(1 + 1000 Q) / log(1001)`` rather than to Q: the Q
  values that decide the last steps into the goal are 0.001-0.02, below the floor (~0.015) a
  small sigmoid network reaches when it must also output 1 for failures, so near the goal
  both actions looked alike and greedy policies stalled there. The transform is monotonic,
  so greedy actions are read off the outputs directly;
- Rprop stops when the loss improves by less than 0.01 % over 10 epochs (after 20), and a
  fit right after a reset may run to 300 epochs;
- no reset after the last episode (it would hand back a network fitted once).

Off by default, for experiments (measured in the README; none raised greedy success):
``iterations`` NFQ iterations per episode, ``action_gap`` (advantage learning), ``reset_until``.

A lane is one seed of one configuration; lanes that share the network size train together in
one batched network pass (see ``learner.fit``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from learner.fit import FitReport, RpropSettings, StackedMLP, StackedRprop, fit
from learner.network import StackedGreedyPolicy, init_weights, layer_sizes
from learner.patterns import PatternSet
from learner.rollout import Episodes, run_episodes
from learner.schedules import EXPLORATIONS, STARTS, epsilon, start_position
from protocol.task import TaskSettings, replace_fields
from simulator.dynamics import Dynamics
from simulator.env import GolfCartVecEnv


@dataclass(frozen=True)
class NFQSettings:
    """One learning run; defaults are the paper's best simulation settings with our fitting schedule."""

    episodes: int = 300
    """Episodes to learn for (one NFQ iteration after each)."""
    parameters: int = 91
    """Q network size: 39, 61, 91, 121 or 171 parameters (4-4-3-1 ... 4-10-10-1)."""
    hint_percent: float = 2.0
    """Hint-to-goal rows, as a percentage of the transitions collected so far."""
    hint_voltage: float = 0.2
    """Hint states draw their voltage uniformly in [-hint_voltage, hint_voltage]."""
    exploration: str = "linear"
    """Exploration schedule: none, constant_2, constant_10, linear or exponential."""
    reset_every: int = 50
    """Re-initialise network and optimiser every this many episodes (0: never)."""
    reset_until: float = 1.0
    """No resets after this fraction of the run (1: reset all along, as the paper)."""
    starts: str = "curriculum_exponential"
    """Start positions: gaussian_0.15, gaussian_0.3, uniform, curriculum_linear, curriculum_exponential."""
    curriculum_full_at: float = 2 / 3
    """Fraction of the run after which a curriculum reaches the full start range."""
    curriculum_rate: float = 1.0
    """Growth of the exponential curriculum's range per episode, in e-folds (the authors: 1)."""
    gamma: float = 1.0
    """Discount factor (the authors' code: 1, a minimum-time task with a terminal failure)."""
    max_epochs: int = 150
    """Rprop epochs per NFQ iteration at most (the authors: exactly 150)."""
    tolerance: float = 1e-4
    """Stop Rprop when the loss fell by less than this fraction over ``window`` epochs; 0 = fixed epochs."""
    window: int = 10
    """Epochs over which convergence is judged."""
    min_epochs: int = 20
    """Epochs always run in an iteration before convergence may stop it."""
    reset_epochs: int = 300
    """Rprop epochs at most in the iteration right after a network reset (a fit from scratch)."""
    iterations: int = 1
    """NFQ iterations (new targets, then a fit) after each episode (the paper: 1)."""
    action_gap: float = 0.0
    """Advantage-learning factor in [0, 1): the worse action's target rises by this share of its gap (0: plain NFQ)."""
    value_transform: str = "log"
    """What the sigmoid output is fitted to: the Q value itself (the paper), its square root, or log(1+1000Q)."""
    input_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Factors on (pos, vel, voltage) before they enter the network (the paper: none)."""
    seed: int = 0
    """Seeds network initialisation, start positions, exploration and hint rows."""

    def __post_init__(self) -> None:
        layer_sizes(self.parameters)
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
        if not 0 < self.gamma <= 1:
            raise ValueError(f"NFQSettings.gamma must lie in (0, 1], got {self.gamma}")

    @classmethod
    def faithful(cls, **changes) -> "NFQSettings":
        """The authors' fitting schedule: exactly 150 Rprop epochs in every iteration."""
        return cls(**{"tolerance": 0.0, "min_epochs": 0, "reset_epochs": 150, "value_transform": "identity", **changes})

    def replace(self, **changes) -> "NFQSettings":
        """A copy with some fields changed; unknown field names raise a clear error."""
        return replace_fields(self, changes, "NFQ setting")


@dataclass
class EpisodeLog:
    """What happened in one episode of one lane."""

    episode: int
    length: int
    cost: float
    success: bool
    loss: float
    epochs: int
    transitions: int
    start: float
    epsilon: float
    reset: bool
    act_s: float
    """Wall time of the episode's acting (simulator and policy)."""
    fit_s: float
    """Wall time of the NFQ iteration (targets and Rprop)."""


@dataclass
class LaneResult:
    settings: NFQSettings
    log: list[EpisodeLog] = field(default_factory=list)
    layers: list[tuple[np.ndarray, np.ndarray]] | None = None
    """Final network (fan_in, fan_out) per layer."""

    @property
    def train_successes(self) -> int:
        return sum(entry.success for entry in self.log)

    @property
    def transitions(self) -> int:
        return self.log[-1].transitions if self.log else 0


VALUE_TRANSFORMS = ("identity", "sqrt", "log")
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


@torch.no_grad()
def compute_targets(net: StackedMLP, next_states: torch.Tensor, costs: torch.Tensor,
                    bootstrap: torch.Tensor, gamma: torch.Tensor, transform: str = "identity",
                    inputs: torch.Tensor | None = None, action_gap: float = 0.0) -> torch.Tensor:
    """c + gamma * min_b Q(s', b), both actions in one network pass; just c where not bootstrapped.

    Returned in the network's output space (see ``to_network``); the transforms are monotonic,
    so the greedy action (the smaller output) is the same in either space.
    """
    lanes, _, rows = next_states.shape
    both = torch.empty(lanes, 4, 2 * rows)
    both[:, :3, :rows] = next_states
    both[:, :3, rows:] = next_states
    both[:, 3, :rows] = 0.0
    both[:, 3, rows:] = 1.0
    q = net.forward(both)
    best_next = from_network(torch.minimum(q[:, :rows], q[:, rows:]), transform)
    target = costs + gamma.view(-1, 1) * best_next * bootstrap
    if action_gap and inputs is not None:
        # advantage learning (Baird 1999; Bellemare et al. 2016): push Q(s, a) of the worse
        # action up by a fraction of its gap to the best action, so that the fitted network's
        # errors flip fewer greedy choices. Hint and terminal rows keep their plain targets.
        both[:, :3, :rows] = inputs[:, :3]
        both[:, :3, rows:] = inputs[:, :3]
        here = from_network(net.forward(both), transform)
        own = torch.where(inputs[:, 3] > 0.5, here[:, rows:], here[:, :rows])
        gap = own - torch.minimum(here[:, :rows], here[:, rows:])
        target = target + action_gap * gap * bootstrap
    return to_network(target, transform)


ProgressCallback = Callable[[int, list[LaneResult]], None]


def train_lanes(lane_settings: list[NFQSettings], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                progress: ProgressCallback | None = None) -> list[LaneResult]:
    """Run NFQ for every lane; lanes share the network size, episode count and fitting schedule."""
    first = lane_settings[0]
    shared = ("parameters", "episodes", "value_transform", "tolerance", "window", "min_epochs", "iterations", "action_gap")
    for name in shared:
        if any(getattr(s, name) != getattr(first, name) for s in lane_settings):
            raise ValueError(f"lanes trained together must share {', '.join(shared)}; '{name}' differs")
    lanes = len(lane_settings)
    episodes = first.episodes
    sizes = layer_sizes(first.parameters)
    rngs = [np.random.default_rng(s.seed) for s in lane_settings]
    init_rngs = [np.random.default_rng([s.seed, 1]) for s in lane_settings]
    net = StackedMLP(_fresh_layers(sizes, init_rngs, np.arange(lanes)))
    rprop = RpropSettings(max_epochs=max(max(s.max_epochs, s.reset_epochs) for s in lane_settings), tolerance=first.tolerance,
                          window=first.window, min_epochs=first.min_epochs)
    optimizer = StackedRprop(net, rprop)
    patterns = PatternSet(lanes, capacity=min(episodes, 400) * task.episode_steps)
    gamma = torch.tensor([s.gamma for s in lane_settings])
    # seeded from the lanes' seeds: a stochastic simulator (the plant's sensor noise) replays too
    env = GolfCartVecEnv(dynamics, lanes, task, seed=int(np.random.SeedSequence([s.seed for s in lane_settings]).generate_state(1)[0]))
    results = [LaneResult(s) for s in lane_settings]
    budget = np.array([s.max_epochs for s in lane_settings])
    scale = np.array([s.input_scale for s in lane_settings], dtype=np.float32)  # (lanes, 3)

    for episode in range(episodes):
        starts = np.array([start_position(s.starts, episode, episodes, rng, task.start_range,
                                          s.curriculum_full_at, s.curriculum_rate)
                           for s, rng in zip(lane_settings, rngs)])
        eps = np.array([epsilon(s.exploration, episode, episodes) for s in lane_settings])
        began = time.perf_counter()
        played = _play(env, net, starts, eps, rngs, task, scale)
        acted = time.perf_counter()
        successes = played.success(task.episode_steps, task)
        for lane in range(lanes):
            _collect(patterns, lane, played, lane_settings[lane], rngs[lane], task, scale[lane])

        inputs, next_states, costs, bootstrap, row_weight = patterns.view()
        # never after the last episode: that would hand back a network fitted only once
        reset = np.array([s.reset_every > 0 and (episode + 1) % s.reset_every == 0 and episode + 1 < episodes
                          and episode + 1 <= s.reset_until * episodes for s in lane_settings])
        epochs_run = np.zeros(lanes, dtype=np.int64)
        for iteration in range(first.iterations):
            targets = compute_targets(net, next_states, costs, bootstrap, gamma, first.value_transform,
                                      inputs, first.action_gap)
            restart = reset & (iteration == 0)  # the targets above still come from the old network
            if restart.any():
                index = np.flatnonzero(restart)
                net.set_lanes(index, _fresh_layers(sizes, init_rngs, index, lanes))
                optimizer.reset_lanes(index)
            epochs_now = np.where(restart, [s.reset_epochs for s in lane_settings], budget)
            report: FitReport = fit(net, optimizer, inputs, targets, row_weight, rprop, epochs_now)
            epochs_run += report.epochs
        fitted = time.perf_counter()

        for lane, result in enumerate(results):
            result.log.append(EpisodeLog(
                episode=episode, length=int(played.length[lane]), cost=float(played.total_cost[lane]),
                success=bool(successes[lane]), loss=float(report.loss[lane]), epochs=int(epochs_run[lane]),
                transitions=int(patterns.transitions[lane]), start=float(starts[lane]), epsilon=float(eps[lane]),
                reset=bool(reset[lane]), act_s=acted - began, fit_s=fitted - acted))
        if progress is not None:
            progress(episode, results)

    final = net.numpy_layers()
    for lane, result in enumerate(results):
        result.layers = [(w[lane], b[lane, 0]) for w, b in final]
    return results


def _fresh_layers(sizes: tuple[int, ...], init_rngs: list[np.random.Generator], index: np.ndarray,
                  lanes: int | None = None) -> list[tuple[np.ndarray, np.ndarray]]:
    """New initial weights for the lanes in ``index`` (others zero), each from its own generator."""
    lanes = len(index) if lanes is None else lanes
    stacked = [(np.zeros((lanes, i, o), np.float32), np.zeros((lanes, 1, o), np.float32))
               for i, o in zip(sizes[:-1], sizes[1:])]
    for lane in index:
        for (w, b), (new_w, new_b) in zip(stacked, init_weights(sizes, init_rngs[lane], 1)):
            w[lane], b[lane] = new_w[0], new_b[0]
    return stacked


def _play(env: GolfCartVecEnv, net: StackedMLP, starts: np.ndarray, eps: np.ndarray,
          rngs: list[np.random.Generator], task: TaskSettings, scale: np.ndarray) -> Episodes:
    """One epsilon-greedy episode per lane; the random draws are made up front, per lane."""
    steps = task.episode_steps
    explore = np.stack([rng.random(steps) < e for rng, e in zip(rngs, eps)], axis=1)      # (T, lanes)
    random_actions = np.stack([rng.integers(0, 2, steps) for rng in rngs], axis=1)
    policy = StackedGreedyPolicy(net.numpy_layers(), scale)

    def act(states: np.ndarray, t: int) -> np.ndarray:
        greedy = policy(states[:, None, :])[:, 0]
        return np.where(explore[t], random_actions[t], greedy)

    return run_episodes(env, act, starts)


def _collect(patterns: PatternSet, lane: int, played: Episodes, settings: NFQSettings,
             rng: np.random.Generator, task: TaskSettings, scale: np.ndarray) -> None:
    """Append one lane's new transitions and top its hint rows up to hint_percent."""
    states, actions, costs, next_states, terminal = played.lane_rows(lane)
    inputs = np.concatenate([states * scale, actions[:, None].astype(np.float64)], axis=1)
    patterns.append(lane, inputs, next_states * scale, costs, (~terminal).astype(np.float64))
    wanted = int(round(settings.hint_percent / 100.0 * patterns.transitions[lane]))
    missing = wanted - int(patterns.hints[lane])
    if missing > 0:
        hint_inputs = np.stack([
            rng.uniform(-task.goal_pos, task.goal_pos, missing),
            rng.uniform(-task.goal_vel, task.goal_vel, missing),
            rng.uniform(-settings.hint_voltage, settings.hint_voltage, missing),
            rng.integers(0, 2, missing).astype(np.float64)], axis=1)
        hint_inputs[:, :3] *= scale
        zeros = np.zeros(missing)
        patterns.append(lane, hint_inputs, np.zeros((missing, 3)), zeros, zeros, hint=True)


def train(settings: NFQSettings, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
          progress: ProgressCallback | None = None) -> LaneResult:
    """One learning run (a single lane)."""
    return train_lanes([settings], dynamics, task, progress)[0]
