"""The paper's synchronous loop over NFQ, for many lanes at once: one episode per lane in a
simulator, its transitions added, one NFQ iteration (``learner.core.nfq.NFQ``), and again.

``train_lanes`` runs lanes that share the network size side by side (one batched network pass);
``train`` is one lane; ``learn_policy`` is the policy learner the gap diagnosis is handed
(``simulator.evaluation.PolicyLearner``). Each lane's generator seeds its starts, exploration and
hint rows, and the simulator's noise is drawn per lane from the lane's seed, so a run replays exactly
and a seed's run does not depend on the lanes trained beside it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch

from learner.core.lookahead import OwnModel, lookahead_chooser
from learner.core.nfq import NFQ
from learner.core.schedules import exploration_draws
from learner.core.settings import NFQSettings
from protocol.policy import GreedyPolicy, QNetwork
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.env import GolfCartVecEnv
from simulator.evaluation import Chooser, evaluations_of, greedy_episodes
from simulator.rollout import Episodes, run_episodes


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
    """The run's network (fan_in, fan_out) per layer: the last one, or with a population the one that
    validated best."""
    validation: dict | None = None
    """With a population: the chosen network's member, episode and validation figures."""
    model: OwnModel | None = None
    """With ``lookahead``: the run's own model the network acts through (as it was when that network
    was chosen); None: the network acts greedily."""

    def chooser(self, task: TaskSettings) -> Chooser | None:
        """How this run's network acts, for ``simulator.evaluation.greedy_episodes`` (None: greedily)."""
        return chooser_of([self], task)

    @property
    def train_successes(self) -> int:
        return sum(entry.success for entry in self.log)

    @property
    def transitions(self) -> int:
        return self.log[-1].transitions if self.log else 0


def chooser_of(results: list[LaneResult], task: TaskSettings) -> Chooser | None:
    """How these runs' networks act side by side (lane i: ``results[i]``), as they were validated: through
    each run's own model with ``lookahead`` where it chose a member that acts so, else greedily (None: every
    run acts greedily). The runs share ``lookahead``."""
    if all(r.model is None for r in results):
        return None
    first = results[0]
    return lookahead_chooser([r.model for r in results], first.settings.lookahead, task, first.settings.value_transform)


def played_as_validated(results: list[LaneResult], dynamics: Dynamics, task: TaskSettings,
                        starts: np.ndarray | None = None) -> Episodes:
    """Every run's network from every start (default: the fixed starts), acting as it was validated
    (``chooser_of``); wheel i*k + j is run i, start j."""
    return greedy_episodes([r.layers for r in results], dynamics, task, starts, [r.settings.input_scale for r in results],
                           results[0].settings.features, chooser_of(results, task))


ProgressCallback = Callable[[int, list[LaneResult]], None]


def member_seed(seed: int, member: int) -> int:
    """The seed of member ``member`` of a population grown from ``seed`` (member 0 keeps ``seed``)."""
    return seed if member == 0 else int(np.random.SeedSequence([seed, member]).generate_state(1)[0] >> 1)


def validation_starts(settings: NFQSettings, task: TaskSettings) -> np.ndarray:
    """A run's validation starts: uniform over the start range from the run's own seed (a generator no
    evaluation uses), so that what selects a network never sees the starts it is judged on."""
    rng = np.random.default_rng([settings.seed, 0x5A11D])
    return rng.uniform(-task.start_range, task.start_range, settings.validation_starts)


class Selection:
    """The best network each run's population has shown on its validation starts: the lowest mean
    cost (the task's own measure, which counts failures, stalls and slow approaches alike), or with
    ``select_margin`` the fastest of those within that margin of the best success."""

    def __init__(self, runs: list[NFQSettings], task: TaskSettings):
        self.runs, self.task = runs, task
        self.starts = [validation_starts(s, task) for s in runs]
        self.candidates: list[list[dict]] = [[] for _ in runs]

    def due(self, episode: int) -> bool:
        s = self.runs[0]
        return s.validate_every > 0 and episode + 1 >= s.validate_from * s.episodes and (
            (episode + 1) % s.validate_every == 0 or episode + 1 == s.episodes)

    def consider(self, learner: NFQ, dynamics: Dynamics, episode: int, models: list[OwnModel | None] | None = None) -> None:
        """Validate every member of every run now, as it acts (through ``models`` with a lookahead);
        keep what each network showed."""
        population = self.runs[0].population
        stacked = learner.stacked_layers()
        for run, settings in enumerate(self.runs):
            members = range(run * population, (run + 1) * population)
            networks = [[(w[m], b[m, 0]) for w, b in stacked] for m in members]
            own = None if models is None else [None if models[m] is None else models[m].snapshot() for m in members]
            chooser = None if own is None else lookahead_chooser(own, settings.lookahead, self.task, settings.value_transform)
            played = greedy_episodes(networks, dynamics, self.task, self.starts[run],
                                     [settings.input_scale] * population, settings.features, chooser)
            for member, figures in enumerate(evaluations_of(played, population, self.task)):
                self.candidates[run].append({"member": member, "episode": episode + 1, "layers": networks[member],
                                             "model": None if own is None else own[member], **figures.as_dict()})

    def best(self, run: int) -> dict | None:
        """The chosen candidate of run ``run`` (the earliest of equals), None before any validation."""
        shown = self.candidates[run]
        if not shown:
            return None
        by_cost, margin = min(shown, key=lambda c: c["mean_cost"]), self.runs[run].select_margin
        if not margin:
            return by_cost
        fastest = fastest_within(shown, margin)
        return by_cost if fastest is None else shown[fastest]


def fastest_within(figures: list[dict], margin: float) -> int | None:
    """The index of the fewest mean steps to goal among ``figures`` (evaluations as dicts) whose success
    is within ``margin`` of the best (0: the best itself) and above 0; None if none succeeded. Success
    rates are fractions of the starts, compared with a tolerance of 1e-9 (0.99 - 0.02 is not 0.97)."""
    floor = max(f["success_rate"] for f in figures) - margin - 1e-9
    near = [i for i, f in enumerate(figures) if f["success_rate"] >= floor and f["success_rate"] > 0]
    return min(near, key=lambda i: figures[i]["mean_steps_to_goal"]) if near else None


def train_lanes(lane_settings: list[NFQSettings], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                progress: ProgressCallback | None = None) -> list[LaneResult]:
    """Run NFQ for every lane in the paper's loop: one episode per lane, then one NFQ iteration.

    Lanes share the network size, episode count and fitting schedule. With ``population`` P > 1 each
    given lane is a run of P members (P lanes side by side) and its result the network ``Selection``
    chose; its log is that of member 0.
    """
    population, depth = lane_settings[0].population, lane_settings[0].lookahead
    if any(s.population != population for s in lane_settings):
        raise ValueError("lanes trained together must share 'population'")
    if any((s.lookahead, s.greedy_members) != (depth, lane_settings[0].greedy_members) for s in lane_settings):
        raise ValueError("lanes trained together must share 'lookahead' and 'greedy_members'")
    members = [s.replace(seed=member_seed(s.seed, m)) for s in lane_settings for m in range(population)]
    learner = NFQ(members, task)
    lanes, episodes = learner.lanes, lane_settings[0].episodes
    # a stochastic simulator's noise (the plant's sensor) is drawn per lane, keyed by the lane's seed: a
    # run replays, and a seed's run is the same alone or beside any others
    env = GolfCartVecEnv(dynamics, lanes, task, seed=0, noise_keys=np.array([s.seed for s in members]))
    results = [LaneResult(s) for s in lane_settings]
    selection = Selection(lane_settings, task)
    uses_pending = "pending" in learner.features
    # each member's own transitions, the model a lookahead rolls out in (None: a member that acts greedily)
    greedy = lane_settings[0].greedy_members
    models = [None if m < greedy else OwnModel(task) for _ in lane_settings for m in range(population)] if depth else None
    chooser = None if models is None else lookahead_chooser(models, depth, task, lane_settings[0].value_transform)

    for episode in range(episodes):
        starts = np.array([learner.draw_start(lane, rng) for lane, rng in enumerate(learner.rngs)])
        eps = np.array([learner.epsilon(lane) for lane in range(lanes)])
        began = time.perf_counter()
        played = _play(env, learner.policy(), starts, eps, learner.rngs, task, uses_pending, lane_settings[0].explore_run,
                       chooser)
        acted = time.perf_counter()
        successes = played.success(task.episode_steps, task)
        for lane in range(lanes):
            rows = played.lane_rows(lane, uses_pending)
            # a whole episode that ended in the goal set or the forbidden set: its costs bound the optimum's
            finished = bool(successes[lane]) or bool(rows[4][-1])
            learner.add_transitions(lane, *rows, finished=finished)
            learner.end_episodes(lane)
            if models is not None and models[lane] is not None:
                models[lane].add(rows[0], rows[1], rows[3])
        report = learner.iterate()
        fitted = time.perf_counter()
        if selection.due(episode):
            selection.consider(learner, dynamics, episode, models)

        for run, result in enumerate(results):
            lane = run * population
            result.log.append(EpisodeLog(
                episode=episode, length=int(played.length[lane]), cost=float(played.total_cost[lane]),
                success=bool(successes[lane]), loss=float(report.loss[lane]), epochs=int(report.epochs[lane]),
                transitions=int(learner.patterns.transitions[lane]), start=float(starts[lane]), epsilon=float(eps[lane]),
                reset=bool(report.reset[lane]), act_s=acted - began, fit_s=fitted - acted))
        if progress is not None:
            progress(episode, results)

    final = learner.stacked_layers()
    for run, result in enumerate(results):
        best = selection.best(run)
        if best is None:
            result.layers = [(w[run * population], b[run * population, 0]) for w, b in final]
            result.model = None if models is None else models[run * population]
        else:
            result.layers, result.model = best.pop("layers"), best.pop("model")
            result.validation = best
    return results


def _play(env: GolfCartVecEnv, policy: GreedyPolicy, starts: np.ndarray, eps: np.ndarray,
          rngs: list[np.random.Generator], task: TaskSettings, with_pending: bool = False, run: int = 1,
          chooser: Chooser | None = None) -> Episodes:
    """One epsilon-greedy episode per lane (the greedy part as ``chooser`` says, if given); the random
    draws are made up front, per lane."""
    steps = task.episode_steps
    draws = [exploration_draws(rng, steps, e, run) for rng, e in zip(rngs, eps)]
    explore = np.stack([d[0] for d in draws], axis=1)                                     # (T, lanes)
    random_actions = np.stack([d[1] for d in draws], axis=1)
    columns = policy.columns

    def act(states: np.ndarray, t: int) -> np.ndarray:
        if chooser is not None:
            greedy = chooser(policy, states[:, None, :])[:, 0]
        else:
            greedy = policy((states[:, columns] if with_pending else states)[:, None, :])[:, 0]
        return np.where(explore[t], random_actions[t], greedy)

    return run_episodes(env, act, starts, with_pending or chooser is not None)


def train(settings: NFQSettings, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
          progress: ProgressCallback | None = None) -> LaneResult:
    """One learning run (a single lane)."""
    return train_lanes([settings], dynamics, task, progress)[0]


def learn_policy(dynamics: Dynamics, episodes: int, seed: int) -> QNetwork:
    """A ``simulator.evaluation.PolicyLearner``: the paper preset for ``episodes`` in ``dynamics``,
    one torch thread; its network, with the run's training successes in ``meta``."""
    torch.set_num_threads(1)
    settings = NFQSettings(episodes=episodes, seed=seed)
    result = train(settings, dynamics)
    return QNetwork(result.layers, tuple(settings.input_scale), tuple(settings.features),
                    {"training_successes": result.train_successes})
