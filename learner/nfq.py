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

``NFQ`` is the learner itself, with no episode loop of its own (rows in, iterations, snapshots
out, every schedule counted over episodes received); ``train_lanes`` is the synchronous driver
above, and the learner process (``learner.service``) drives the same object from the wire.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from learner.fit import FitReport, RpropSettings, StackedMLP, StackedRprop, fit
from learner.network import init_weights, layer_sizes
from protocol.policy import VALUE_TRANSFORMS, GreedyPolicy
from learner.patterns import PatternSet
from learner.rollout import Episodes, run_episodes
from learner.schedules import EXPLORATIONS, STARTS, epsilon, start_limit, start_position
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


@dataclass
class IterationReport:
    """What one call of ``NFQ.iterate`` did, per lane."""

    epochs: np.ndarray
    """Rprop epochs run, summed over the iterations of this call."""
    loss: np.ndarray
    """Each lane's training loss at its last epoch."""
    reset: np.ndarray
    """The lane's network and optimiser were re-initialised before this fit."""


class NFQ:
    """The NFQ learner, without an episode loop: rows come in from any source, iterations go out.

    Two drivers use it: ``train_lanes`` below (act for an episode, add it, iterate: the paper's
    synchronous loop) and the learner process (``learner.service``: rows arrive from actors over
    the wire, iterations run back to back). Everything that depends on the run's progress
    (exploration, start positions, resets) is counted over *episodes received*, so both
    drivers follow the same schedule whatever the order in which data arrive.

    Each lane owns a generator seeded by its settings; the learner draws its hint rows from it,
    and the synchronous driver draws its starts and exploration from it too, so a seed replays.
    """

    def __init__(self, lane_settings: list[NFQSettings], task: TaskSettings = TaskSettings(),
                 capacity: int | None = None):
        first = lane_settings[0]
        shared = ("parameters", "episodes", "value_transform", "tolerance", "window", "min_epochs", "iterations", "action_gap")
        for name in shared:
            if any(getattr(s, name) != getattr(first, name) for s in lane_settings):
                raise ValueError(f"lanes trained together must share {', '.join(shared)}; '{name}' differs")
        self.settings = list(lane_settings)
        self.task = task
        self.lanes = len(lane_settings)
        self.sizes = layer_sizes(first.parameters)
        self.rngs = [np.random.default_rng(s.seed) for s in lane_settings]
        self._init_rngs = [np.random.default_rng([s.seed, 1]) for s in lane_settings]
        self.net = StackedMLP(_fresh_layers(self.sizes, self._init_rngs, np.arange(self.lanes)))
        self.rprop = RpropSettings(max_epochs=max(max(s.max_epochs, s.reset_epochs) for s in lane_settings),
                                   tolerance=first.tolerance, window=first.window, min_epochs=first.min_epochs)
        self.optimizer = StackedRprop(self.net, self.rprop)
        self.patterns = PatternSet(self.lanes, capacity or min(first.episodes, 400) * task.episode_steps)
        self.scale = np.array([s.input_scale for s in lane_settings], dtype=np.float32)  # (lanes, 3)
        self._gamma = torch.tensor([s.gamma for s in lane_settings])
        self._budget = np.array([s.max_epochs for s in lane_settings])
        self._reset_epochs = np.array([s.reset_epochs for s in lane_settings])
        self.episodes = np.zeros(self.lanes, dtype=np.int64)
        """Episodes received per lane (the clock of every schedule)."""
        self._episodes_at_fit = np.zeros(self.lanes, dtype=np.int64)
        self.iterations = 0
        """Calls of ``iterate`` so far."""
        self.source_weights: torch.Tensor | None = None
        """Optional factor per source index on every row's weight in the fit (None: all 1)."""

    # -- what the actors should do next ----------------------------------------------------

    def epsilon(self, lane: int = 0) -> float:
        """Exploration probability for the next episode of ``lane``."""
        s = self.settings[lane]
        return epsilon(s.exploration, int(self.episodes[lane]), s.episodes)

    def start_limit(self, lane: int = 0) -> float:
        """Half-width of the start range the curriculum allows for the next episode."""
        s = self.settings[lane]
        return start_limit(s.starts, int(self.episodes[lane]), s.episodes, self.task.start_range,
                           s.curriculum_full_at, s.curriculum_rate)

    def draw_start(self, lane: int, rng: np.random.Generator) -> float:
        """One start position (error to the target) for the next episode of ``lane``."""
        s = self.settings[lane]
        return start_position(s.starts, int(self.episodes[lane]), s.episodes, rng, self.task.start_range,
                              s.curriculum_full_at, s.curriculum_rate)

    # -- data in ---------------------------------------------------------------------------

    def add_transitions(self, lane: int, states: np.ndarray, actions: np.ndarray, costs: np.ndarray,
                        next_states: np.ndarray, terminal: np.ndarray, source: int = 0) -> None:
        """Append transitions (unscaled (n, 3) states) to a lane and top its hint rows up.

        ``source`` tags the rows (0 for hint rows and a synchronous run; ``source_weights``
        weighs sources against each other)."""
        scale = self.scale[lane]
        inputs = np.concatenate([states * scale, np.asarray(actions, np.float64)[:, None]], axis=1)
        self.patterns.append(lane, inputs, next_states * scale, costs, (~np.asarray(terminal, bool)).astype(np.float64),
                             source=source)
        self._top_up_hints(lane)

    def end_episodes(self, lane: int, count: int = 1) -> None:
        """Count finished episodes of a lane (their transitions were added already)."""
        self.episodes[lane] += count

    def _top_up_hints(self, lane: int) -> None:
        settings, task, rng = self.settings[lane], self.task, self.rngs[lane]
        live = self.patterns.transitions[lane] - self.patterns.evicted[lane]
        wanted = int(round(settings.hint_percent / 100.0 * live))
        missing = wanted - int(self.patterns.hints[lane])
        if missing <= 0:
            return
        hint_inputs = np.stack([
            rng.uniform(-task.goal_pos, task.goal_pos, missing),
            rng.uniform(-task.goal_vel, task.goal_vel, missing),
            rng.uniform(-settings.hint_voltage, settings.hint_voltage, missing),
            rng.integers(0, 2, missing).astype(np.float64)], axis=1)
        hint_inputs[:, :3] *= self.scale[lane]
        zeros = np.zeros(missing)
        self.patterns.append(lane, hint_inputs, np.zeros((missing, 3)), zeros, zeros, hint=True)

    # -- the iteration ---------------------------------------------------------------------

    def resets_due(self) -> np.ndarray:
        """Lanes whose episode count crossed a multiple of ``reset_every`` since the last fit.

        Never at or after the run's last scheduled episode (that would hand back a network
        fitted once), nor past ``reset_until`` of the run.
        """
        due = np.zeros(self.lanes, dtype=bool)
        for lane, s in enumerate(self.settings):
            if s.reset_every <= 0:
                continue
            crossed = int(self.episodes[lane]) // s.reset_every * s.reset_every  # the last multiple reached
            due[lane] = (crossed > self._episodes_at_fit[lane] and crossed < s.episodes
                         and crossed <= s.reset_until * s.episodes)
        return due

    def iterate(self) -> IterationReport:
        """``iterations`` NFQ iterations on every row so far: targets from the current network,
        a reset where due (after the first targets, as the authors do), then Rprop."""
        first = self.settings[0]
        inputs, next_states, costs, bootstrap, row_weight = self.patterns.view(self.source_weights)
        reset = self.resets_due()
        epochs_run = np.zeros(self.lanes, dtype=np.int64)
        for iteration in range(first.iterations):
            targets = compute_targets(self.net, next_states, costs, bootstrap, self._gamma, first.value_transform,
                                      inputs, first.action_gap)
            restart = reset & (iteration == 0)  # the targets above still come from the old network
            if restart.any():
                index = np.flatnonzero(restart)
                self.net.set_lanes(index, _fresh_layers(self.sizes, self._init_rngs, index, self.lanes))
                self.optimizer.reset_lanes(index)
            epochs_now = np.where(restart, self._reset_epochs, self._budget)
            report: FitReport = fit(self.net, self.optimizer, inputs, targets, row_weight, self.rprop, epochs_now)
            epochs_run += report.epochs
        self._episodes_at_fit = self.episodes.copy()
        self.iterations += 1
        return IterationReport(epochs_run, report.loss, reset)

    # -- what goes out ---------------------------------------------------------------------

    def stacked_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every lane's network, stacked: W (lanes, fan_in, fan_out), b (lanes, 1, fan_out)."""
        return self.net.numpy_layers()

    def layers(self, lane: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """One lane's network as (W (fan_in, fan_out), b (fan_out,)) per layer."""
        return [(w[lane], b[lane, 0]) for w, b in self.stacked_layers()]

    def policy(self) -> GreedyPolicy:
        """The greedy policy of every lane's current network, in numpy."""
        return GreedyPolicy(self.stacked_layers(), self.scale)


ProgressCallback = Callable[[int, list[LaneResult]], None]


def train_lanes(lane_settings: list[NFQSettings], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                progress: ProgressCallback | None = None) -> list[LaneResult]:
    """Run NFQ for every lane in the paper's loop: one episode per lane, then one NFQ iteration.

    Lanes share the network size, episode count and fitting schedule.
    """
    learner = NFQ(lane_settings, task)
    lanes, episodes = learner.lanes, lane_settings[0].episodes
    # seeded from the lanes' seeds: a stochastic simulator (the plant's sensor noise) replays too
    env = GolfCartVecEnv(dynamics, lanes, task, seed=int(np.random.SeedSequence([s.seed for s in lane_settings]).generate_state(1)[0]))
    results = [LaneResult(s) for s in lane_settings]

    for episode in range(episodes):
        starts = np.array([learner.draw_start(lane, rng) for lane, rng in enumerate(learner.rngs)])
        eps = np.array([learner.epsilon(lane) for lane in range(lanes)])
        began = time.perf_counter()
        played = _play(env, learner.policy(), starts, eps, learner.rngs, task)
        acted = time.perf_counter()
        successes = played.success(task.episode_steps, task)
        for lane in range(lanes):
            learner.add_transitions(lane, *played.lane_rows(lane))
            learner.end_episodes(lane)
        report = learner.iterate()
        fitted = time.perf_counter()

        for lane, result in enumerate(results):
            result.log.append(EpisodeLog(
                episode=episode, length=int(played.length[lane]), cost=float(played.total_cost[lane]),
                success=bool(successes[lane]), loss=float(report.loss[lane]), epochs=int(report.epochs[lane]),
                transitions=int(learner.patterns.transitions[lane]), start=float(starts[lane]), epsilon=float(eps[lane]),
                reset=bool(report.reset[lane]), act_s=acted - began, fit_s=fitted - acted))
        if progress is not None:
            progress(episode, results)

    final = learner.stacked_layers()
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


def _play(env: GolfCartVecEnv, policy: GreedyPolicy, starts: np.ndarray, eps: np.ndarray,
          rngs: list[np.random.Generator], task: TaskSettings) -> Episodes:
    """One epsilon-greedy episode per lane; the random draws are made up front, per lane."""
    steps = task.episode_steps
    explore = np.stack([rng.random(steps) < e for rng, e in zip(rngs, eps)], axis=1)      # (T, lanes)
    random_actions = np.stack([rng.integers(0, 2, steps) for rng in rngs], axis=1)

    def act(states: np.ndarray, t: int) -> np.ndarray:
        greedy = policy(states[:, None, :])[:, 0]
        return np.where(explore[t], random_actions[t], greedy)

    return run_episodes(env, act, starts)


def train(settings: NFQSettings, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
          progress: ProgressCallback | None = None) -> LaneResult:
    """One learning run (a single lane)."""
    return train_lanes([settings], dynamics, task, progress)[0]
