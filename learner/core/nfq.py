"""Neural Fitted Q iteration (Riedmiller 2005) as the paper runs it, for many lanes at once.

One episode per lane, then one NFQ iteration per lane:

1. act for an episode: greedy on the current Q network, epsilon-random by the schedule;
2. add its transitions to the lane's pattern set (growing batch), and hint-to-goal rows
   (random goal states, any action, target 0) up to ``hint_percent`` of the transitions;
   a row that repeats an earlier one exactly is kept once with a count (``learner.core.patterns``:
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
- no reset after the last episode (it would hand back a network fitted once);
- with ``return_bound`` (the tuned preset) no target exceeds the cost the row's own episode went on
  to pay, where that episode ended in the goal or the forbidden set (over a repeated row, the lowest
  such cost): any run of actions bounds the optimal cost-to-go from above (exactly in a deterministic
  simulator, nearly on the noisy plant), so a manoeuvre that once reached the goal keeps a target
  the fit's errors elsewhere cannot raise (one half of He et al. 2017, "optimality tightening");
- with ``goal_margin`` (the tuned preset: 0.1) a landing in the goal set's outer band costs a step
  and hint rows lie inside it: the network's values are smooth across the goal's edge, and on the
  plant a greedy policy settled at rest a hair outside it, below the command that breaks it away.

Off by default, for experiments (measured in the README; none raised greedy success):
``iterations`` NFQ iterations per episode, ``action_gap`` (advantage learning), ``reset_until``.

A lane is one seed of one configuration; lanes that share the network size train together in
one batched network pass (see ``learner.core.fit``).

``NFQ`` is the learner itself, with no episode loop of its own (rows in, iterations, snapshots
out, every schedule counted over episodes received); ``train_lanes`` is the synchronous driver
above, and the learner process (``learner.service.process``) drives the same object from the wire.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from learner.core.fit import FitReport, RpropSettings, StackedMLP, StackedRprop, fit
from learner.core.network import init_weights
from learner.core.patterns import PatternSet
from learner.core.schedules import (
    epsilon,
    start_limit,
    start_position,
)
from learner.core.settings import NFQSettings, from_network, to_network
from protocol.policy import GreedyPolicy, feature_columns
from protocol.task import TaskSettings, classify


@torch.no_grad()
def compute_targets(net: StackedMLP, next_states: torch.Tensor, costs: torch.Tensor,
                    bootstrap: torch.Tensor, gamma: torch.Tensor, transform: str = "identity",
                    inputs: torch.Tensor | None = None, action_gap: float = 0.0,
                    bound: torch.Tensor | None = None) -> torch.Tensor:
    """c + gamma * min_b Q(s', b), both actions in one network pass; just c where not bootstrapped.

    Returned in the network's output space (see ``to_network``); the transforms are monotonic,
    so the greedy action (the smaller output) is the same in either space.
    """
    lanes, width, rows = next_states.shape
    both = torch.empty(lanes, width + 1, 2 * rows)
    both[:, :width, :rows] = next_states
    both[:, :width, rows:] = next_states
    both[:, width, :rows] = 0.0
    both[:, width, rows:] = 1.0
    q = net.forward(both)
    best_next = from_network(torch.minimum(q[:, :rows], q[:, rows:]), transform)
    target = costs + gamma.view(-1, 1) * best_next * bootstrap
    if action_gap and inputs is not None:
        # advantage learning (Baird 1999; Bellemare et al. 2016): push Q(s, a) of the worse
        # action up by a fraction of its gap to the best action, so that the fitted network's
        # errors flip fewer greedy choices. Hint and terminal rows keep their plain targets.
        both[:, :width, :rows] = inputs[:, :width]
        both[:, :width, rows:] = inputs[:, :width]
        here = from_network(net.forward(both), transform)
        own = torch.where(inputs[:, width] > 0.5, here[:, rows:], here[:, :rows])
        gap = own - torch.minimum(here[:, :rows], here[:, rows:])
        target = target + action_gap * gap * bootstrap
    if bound is not None:  # no target above a cost the row's own episode went on to pay
        target = torch.minimum(target, bound)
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
    synchronous loop) and the learner process (``learner.service.process``: rows arrive from actors over
    the wire, iterations run back to back). Everything that depends on the run's progress
    (exploration, start positions, resets) is counted over *episodes received*, so both
    drivers follow the same schedule whatever the order in which data arrive. Each lane owns a
    generator seeded by its settings (hint rows; the synchronous driver's starts and exploration),
    so a seed replays.
    """

    def __init__(self, lane_settings: list[NFQSettings], task: TaskSettings = TaskSettings(),
                 capacity: int | None = None):
        first = lane_settings[0]
        shared = ("parameters", "hidden", "features", "explore_run", "weigh_repeats", "mirror", "episodes",
                  "value_transform", "tolerance", "window", "min_epochs", "iterations", "action_gap", "fit_rows", "weight_decay",
                  "return_bound")
        for name in shared:
            if any(getattr(s, name) != getattr(first, name) for s in lane_settings):
                raise ValueError(f"lanes trained together must share {', '.join(shared)}; '{name}' differs")
        self.settings = list(lane_settings)
        self.task = task
        # the goal set each lane learns towards: the task's, ``goal_margin`` inside its edges
        self.goals = [replace(task, goal_pos=task.goal_pos * (1 - s.goal_margin), goal_vel=task.goal_vel * (1 - s.goal_margin))
                      for s in lane_settings]
        self.lanes = len(lane_settings)
        self.sizes = first.sizes
        self.features = tuple(first.features)
        self._columns = feature_columns(self.features)  # where the features sit in a FEATURES-ordered row
        self.rngs = [np.random.default_rng(s.seed) for s in lane_settings]
        self._init_rngs = [np.random.default_rng([s.seed, 1]) for s in lane_settings]
        self.net = StackedMLP(_fresh_layers(self.sizes, self._init_rngs, np.arange(self.lanes)))
        self.rprop = RpropSettings(max_epochs=max(max(s.max_epochs, s.reset_epochs) for s in lane_settings),
                                   tolerance=first.tolerance, window=first.window, min_epochs=first.min_epochs,
                                   weight_decay=first.weight_decay)
        self.optimizer = StackedRprop(self.net, self.rprop)
        self.patterns = PatternSet(self.lanes, capacity or min(first.episodes, 400) * task.episode_steps,
                                   width=len(self.features))
        self.scale = np.array([s.input_scale for s in lane_settings], dtype=np.float32)  # (lanes, features)
        self._gamma = torch.tensor([s.gamma for s in lane_settings])
        self._budget = np.array([s.max_epochs for s in lane_settings])
        self._reset_epochs = np.array([s.reset_epochs for s in lane_settings])
        self.episodes = np.zeros(self.lanes, dtype=np.int64)
        """Episodes received per lane (the clock of every schedule)."""
        self._episodes_at_fit = np.zeros(self.lanes, dtype=np.int64)
        self.iterations = 0  # calls of ``iterate`` so far
        self.source_weights: torch.Tensor | None = None
        """Optional factor per source index on every row's weight in the fit (None: all 1)."""
        self._draws = [torch.Generator().manual_seed(int(np.random.SeedSequence([s.seed, 2]).generate_state(1)[0]))
                       for s in lane_settings]  # each lane's draw of the rows a fit uses (``fit_rows``)
        self.last_draw: torch.Tensor | None = None  # rows (lanes, fit_rows) the last iteration drew; None: all

    # -- what the actors should do next ----------------------------------------------------

    def epsilon(self, lane: int = 0) -> float:
        """Exploration probability for the next episode of ``lane``."""
        s = self.settings[lane]
        return epsilon(s.exploration, int(self.episodes[lane]), s.episodes)

    def explore_run(self, lane: int = 0) -> int:
        """Longest run of one repeated random action when exploring (``learner.core.schedules.exploration_draws``)."""
        return int(self.settings[lane].explore_run)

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
                        next_states: np.ndarray, terminal: np.ndarray, source: int = 0, finished: bool = False) -> None:
        """Append transitions to a lane and top its hint rows up.

        States and next states are unscaled rows in ``protocol.policy.FEATURES`` order: 4 wide
        (pos, vel, voltage, pending; what the wire delivers) or 3 wide (the paper's state, for
        learners that do not read the pending command); the learner keeps its ``features``.
        ``source`` tags the rows (0 for hint rows and a synchronous run; ``source_weights``
        weighs sources against each other). ``finished``: the rows are one whole episode, in order,
        that ended in the goal set or the forbidden set (with ``return_bound`` its costs to go cap
        the rows' targets).
        """
        states, next_states = self._select(states), self._select(next_states)
        costs = np.asarray(costs, np.float64)
        if self.settings[lane].goal_margin > 0:
            costs, finished = self._inner_goal_costs(lane, next_states, costs, terminal, finished)
        factor = self.settings[lane].step_cost_factor
        if factor != 1.0:  # step costs only: goal rows cost 0, failures the task's forbidden cost
            costs = np.where((costs > 0) & (costs < self.task.forbidden_cost), costs * factor, costs)
        actions = np.asarray(actions, np.float64)
        bootstrap = (~np.asarray(terminal, bool)).astype(np.float64)
        bound = None
        if finished and self.settings[lane].return_bound:  # each row's cost-to-go along the episode, discounted
            gamma, bound, running = self.settings[lane].gamma, np.empty(len(costs)), 0.0
            for i in range(len(costs) - 1, -1, -1):
                running = costs[i] + gamma * running * bootstrap[i]
                bound[i] = running
        if self.settings[lane].mirror:
            # the wheel's mirror image: every feature changes sign and the other action ramps the
            # same way; cost and failure are symmetric about the target
            states, next_states = np.concatenate([states, -states]), np.concatenate([next_states, -next_states])
            actions, costs, bootstrap = np.concatenate([actions, 1 - actions]), np.tile(costs, 2), np.tile(bootstrap, 2)
            bound = None if bound is None else np.tile(bound, 2)
        scale = self.scale[lane]
        inputs = np.concatenate([states * scale, actions[:, None]], axis=1)
        self.patterns.append(lane, inputs, next_states * scale, costs, bootstrap, source=source, bound=bound)
        self._top_up_hints(lane)

    def _inner_goal_costs(self, lane: int, next_states: np.ndarray, costs: np.ndarray, terminal: np.ndarray,
                          finished: bool) -> tuple[np.ndarray, bool]:
        """Landings in the goal set's outer band cost a step (``goal_margin``); an episode that ended
        there did not end in the lane's goal set, so its costs to go bound nothing."""
        columns = [self.features.index(name) for name in ("pos", "vel", "voltage")]
        pos, vel, voltage = (next_states[:, c] for c in columns)
        costs = np.where(costs == 0, classify(pos, vel, voltage, self.goals[lane])[0], costs)
        ended_inside = len(costs) > 0 and (bool(np.asarray(terminal, bool)[-1]) or costs[-1] == 0)
        return costs, finished and ended_inside

    def _select(self, rows: np.ndarray) -> np.ndarray:
        rows = np.asarray(rows, dtype=np.float64)
        if rows.ndim != 2 or rows.shape[1] not in (3, 4) or rows.shape[1] <= self._columns.max():
            raise ValueError(f"NFQ.add_transitions: states must be (n, 4) rows (pos, vel, voltage, pending) or (n, 3) "
                             f"without pending; this learner reads {', '.join(self.features)}; got shape {rows.shape}")
        return rows if rows.shape[1] == len(self._columns) and (self._columns == np.arange(len(self._columns))).all() \
            else rows[:, self._columns]

    def end_episodes(self, lane: int, count: int = 1) -> None:
        """Count finished episodes of a lane (their transitions were added already)."""
        self.episodes[lane] += count

    def _top_up_hints(self, lane: int) -> None:
        settings, task, rng = self.settings[lane], self.goals[lane], self.rngs[lane]
        live = self.patterns.transitions[lane] - self.patterns.evicted[lane]
        wanted = int(round(settings.hint_percent / 100.0 * live))
        missing = wanted - int(self.patterns.hints[lane])
        if missing <= 0:
            return
        hint_states = np.stack([
            rng.uniform(-task.goal_pos, task.goal_pos, missing),
            rng.uniform(-task.goal_vel, task.goal_vel, missing),
            rng.uniform(-settings.hint_voltage, settings.hint_voltage, missing)], axis=1)
        action = rng.integers(0, 2, missing).astype(np.float64)
        if "pending" in self.features:  # a pending command one ramp step from the voltage, as the wheel makes
            step = np.where(rng.integers(0, 2, missing) == 1, task.voltage_step, -task.voltage_step)
            pending = np.clip(hint_states[:, 2] + step, -task.max_voltage, task.max_voltage)
            hint_states = np.column_stack([hint_states, pending])
        hint_inputs = np.column_stack([hint_states[:, self._columns] * self.scale[lane], action])
        zeros = np.zeros(missing)
        self.patterns.append(lane, hint_inputs, np.zeros((missing, len(self.features))), zeros, zeros, hint=True)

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

    def iterate(self, deadline: float | None = None, fit_rows: int | None = None) -> IterationReport:
        """``iterations`` NFQ iterations on every row so far: targets from the current network,
        a reset where due (after the first targets, as the authors do), then Rprop (which stops at
        ``deadline``, a ``time.monotonic()`` value, once ``min_epochs`` have run). ``fit_rows``, where
        given, draws that many rows in place of the settings' ``fit_rows``."""
        first = self.settings[0]
        self.last_draw = None
        inputs, next_states, costs, bootstrap, row_weight = self.patterns.view(self.source_weights, first.weigh_repeats)
        bound = self.patterns.bound[:, :inputs.shape[-1]] if first.return_bound else None
        draw = fit_rows or first.fit_rows
        if draw and inputs.shape[-1] > draw:
            inputs, next_states, costs, bootstrap, row_weight = self._draw_rows(
                draw, inputs, next_states, costs, bootstrap, row_weight)
            bound = None if bound is None else torch.gather(bound, 1, self.last_draw)
        reset = self.resets_due()
        epochs_run = np.zeros(self.lanes, dtype=np.int64)
        for iteration in range(first.iterations):
            targets = compute_targets(self.net, next_states, costs, bootstrap, self._gamma, first.value_transform,
                                      inputs, first.action_gap, bound)
            restart = reset & (iteration == 0)  # the targets above still come from the old network
            if restart.any():
                index = np.flatnonzero(restart)
                self.net.set_lanes(index, _fresh_layers(self.sizes, self._init_rngs, index, self.lanes))
                self.optimizer.reset_lanes(index)
            epochs_now = np.where(restart, self._reset_epochs, self._budget)
            report: FitReport = fit(self.net, self.optimizer, inputs, targets, row_weight, self.rprop, epochs_now,
                                    deadline)
            epochs_run += report.epochs
        self._episodes_at_fit = self.episodes.copy()
        self.iterations += 1
        return IterationReport(epochs_run, report.loss, reset)

    def _draw_rows(self, k: int, inputs: torch.Tensor, next_states: torch.Tensor, costs: torch.Tensor,
                   bootstrap: torch.Tensor, row_weight: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """``k`` rows per lane, drawn with replacement in proportion to their weight, each then weighing
        1/k: the fit's loss and gradient stay unbiased estimates of the whole pattern set's."""
        index = torch.stack([torch.multinomial(row_weight[lane], k, replacement=True, generator=self._draws[lane])
                             for lane in range(self.lanes)])                          # (lanes, k)
        self.last_draw = index
        per_feature = index[:, None, :]
        return (torch.gather(inputs, 2, per_feature.expand(-1, inputs.shape[1], -1)),
                torch.gather(next_states, 2, per_feature.expand(-1, next_states.shape[1], -1)),
                torch.gather(costs, 1, index), torch.gather(bootstrap, 1, index), torch.full((self.lanes, k), 1.0 / k))

    # -- what goes out ---------------------------------------------------------------------

    def stacked_layers(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Every lane's network, stacked: W (lanes, fan_in, fan_out), b (lanes, 1, fan_out)."""
        return self.net.numpy_layers()

    def layers(self, lane: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
        """One lane's network as (W (fan_in, fan_out), b (fan_out,)) per layer."""
        return [(w[lane], b[lane, 0]) for w, b in self.stacked_layers()]

    def policy(self) -> GreedyPolicy:
        """The greedy policy of every lane's current network, in numpy."""
        return GreedyPolicy(self.stacked_layers(), self.scale, self.features)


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
