"""Acting through a short lookahead: the learner's own 1-NN model of its transitions, then Q.

With ``NFQSettings.lookahead`` = d > 0, a run's controller is not the network's greedy action
but the first action of the cheapest of the 2^d action sequences, each rolled out d steps in the
run's own model and valued by the network at its end:

| part            | what it is                                                                          |
|-----------------|-------------------------------------------------------------------------------------|
| model           | ``OwnModel``: 1-NN (``simulator.knn.KnnDynamics``, the paper's simulator) over the   |
|                 | transitions the run itself has made so far, and nothing else: no recording, no      |
|                 | knowledge of the simulator it acts in                                               |
| rollout         | d steps per sequence: the model's next (pos, vel), the command's ramp and delay as  |
|                 | the task defines them (``protocol.task.ramp``), the task's step cost               |
|                 | (``classify``); a sequence that enters the forbidden set stops there at its cost    |
| value           | sum of the d step costs + min over actions of the network's Q at the last state     |
| loops           | a sequence back in a state it passed (outside the goal) is not taken unless all are |
| action          | the first action of the cheapest sequence (ties go to action 0)                     |
| before a model  | a lane that has not yet seen both actions acts greedily on the network               |
| greedy members  | with ``NFQSettings.greedy_members`` = g the first g members of each population have  |
|                 | no model and act greedily: the validation chooses the kind with the network          |
| saved           | ``dcmotor train`` writes the chosen member's model beside its policy file            |
|                 | (``OWN_MODEL_FILE``, named in the file's meta); ``dcmotor evaluate`` acts through it |

The network's greedy action trusts Q's small differences between actions (a fast approach looks
risky wherever the fit errs near the forbidden speed); d steps of the run's own experience
replace the first d of them. The runs act this way while they learn and the validation judges the
controller they will be used as, so the states the lookahead steers into are the ones the
network is fitted on (acting greedily while learning and looking ahead only afterwards steered
into stalls the network had never seen: RESULTS.md "a lookahead through the run's own model").
"""

from __future__ import annotations

import os
import zipfile
from typing import Callable

import numpy as np
import torch

from learner.core.settings import from_network
from protocol.golfcart import Recording
from protocol.policy import GreedyPolicy
from protocol.task import TaskSettings, classify, ramp
from simulator.evaluation import Chooser
from simulator.knn import KnnDynamics


OWN_MODEL_FILE = "own_model.npz"
"""Where ``dcmotor train`` writes the model its policy acts through, beside the policy file."""


class OwnModel:
    """1-NN over one run's own transitions, rebuilt when it is queried after new ones arrived."""

    def __init__(self, task: TaskSettings):
        self.task = task
        self._chunks: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        self._knn: KnnDynamics | None = None
        self._stale = False

    def snapshot(self) -> "OwnModel":
        """The model as it is now, unchanged by rows added later (the chunks are shared, not copied)."""
        frozen = OwnModel(self.task)
        frozen._chunks = list(self._chunks)
        frozen._knn, frozen._stale = (None, True) if self._stale else (self._knn, False)
        return frozen

    def add(self, states: np.ndarray, actions: np.ndarray, next_states: np.ndarray) -> None:
        """Rows in ``protocol.policy.FEATURES`` order (pos as the error to the target): at least
        (pos, vel, voltage) for the states, (pos, vel) for the next states."""
        self._chunks.append((np.asarray(states, np.float64)[:, :3], np.asarray(actions, np.int64),
                             np.asarray(next_states, np.float64)[:, :2]))
        self._stale = True

    @property
    def rows(self) -> int:
        return sum(len(c[1]) for c in self._chunks)

    def save(self, path: str | os.PathLike) -> None:
        """The model's rows as ``states`` (n, 3), ``actions`` (n,), ``next_states`` (n, 2) in one npz."""
        states, actions, next_states = self._rows()
        with open(path, "wb") as file:   # np.savez would add '.npz' to a name without it
            np.savez_compressed(file, states=states, actions=actions, next_states=next_states)

    @classmethod
    def load(cls, path: str | os.PathLike, task: TaskSettings) -> "OwnModel":
        """A model ``save`` wrote; ValueError naming the file and what is wrong with it."""
        try:
            with np.load(path, allow_pickle=False) as archive:
                states, actions, next_states = (np.asarray(archive[k]) for k in ("states", "actions", "next_states"))
        except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as error:
            raise ValueError(f"{path}: not a model of a run's own transitions ({error})") from None
        n = len(actions)
        if states.shape != (n, 3) or next_states.shape != (n, 2) or actions.ndim != 1 or not np.isin(actions, (0, 1)).all():
            raise ValueError(f"{path}: expected states (n, 3), actions (n,) of 0/1 and next_states (n, 2), got "
                             f"{states.shape}, {actions.shape}, {next_states.shape}")
        if not (np.isfinite(states).all() and np.isfinite(next_states).all()):
            raise ValueError(f"{path}: states hold values that are not finite")
        model = cls(task)
        model.add(states, actions, next_states)
        return model

    def ready(self) -> bool:
        """Both actions seen: the model can answer any query."""
        if self._stale:
            self._rebuild()
        return self._knn is not None

    def _rows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if not self._chunks:
            return np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros((0, 2))
        return tuple(np.concatenate([chunk[i] for chunk in self._chunks]) for i in range(3))

    def _rebuild(self) -> None:
        self._stale = False
        states, actions, nxt = self._rows()
        if not ((actions == 0).any() and (actions == 1).any()):
            return
        zeros, target = np.zeros(len(actions)), self.task.target
        self._knn = KnnDynamics(Recording(
            pos=states[:, 0] + target, vel=states[:, 1], voltage=states[:, 2], action=actions, cost=zeros,
            next_pos=nxt[:, 0] + target, next_vel=nxt[:, 1], next_voltage=zeros, failed=zeros.astype(bool),
            episode=zeros.astype(np.int64), step=zeros.astype(np.int64), session=zeros.astype(np.int64),
            sources=("the run's own transitions",)))

    def step(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Next (pos, vel) as errors to the target for (m, 3+) rows and (m,) actions."""
        if not self.ready():
            raise RuntimeError("OwnModel.step before the run has taken both actions")
        absolute = np.array(states[:, :3], np.float64)
        absolute[:, 0] += self.task.target
        nxt, _ = self._knn.query(absolute, actions)
        return nxt[:, 0] - self.task.target, nxt[:, 1]


def lookahead_actions(rows: np.ndarray, policy: GreedyPolicy, models: list[OwnModel | None], depth: int,
                      task: TaskSettings, transform: str) -> np.ndarray:
    """(L, k) actions for (L, k, 4) rows (pos, vel, voltage, pending): lane l's network in ``policy``
    and its model ``models[l]`` (None, or not yet ready: the network's greedy action)."""
    greedy = policy(rows[:, :, policy.columns])
    lanes = [lane for lane, model in enumerate(models) if model is not None and model.ready()]
    if depth == 0 or not lanes:
        return greedy
    looked = np.isin(np.arange(len(rows)), lanes)[:, None]
    packed, unpack = _distinct_roots(rows)
    return np.where(looked, unpack(_chosen(packed, policy, models, lanes, depth, task, transform)), greedy)


def _distinct_roots(rows: np.ndarray) -> tuple[np.ndarray, Callable[[np.ndarray], np.ndarray]]:
    """(L, k', 4) rows with each lane's repeats dropped (padded with the lane's first), and the map of
    (L, k') choices back to (L, k). A root's choice depends on its row alone, and in a deterministic
    model many wheels share a row (the 1-NN simulator's recorded states: at rest in the goal most of a
    validation does)."""
    L, k, _ = rows.shape
    if k == 1:
        return rows, lambda chosen: chosen
    keyed = np.column_stack([np.repeat(np.arange(L), k), rows.reshape(L * k, -1)])
    distinct, inverse = np.unique(keyed, axis=0, return_inverse=True)
    lane_of = distinct[:, 0].astype(np.int64)
    first = np.searchsorted(lane_of, np.arange(L))
    local = np.arange(len(distinct)) - first[lane_of]
    packed = np.repeat(distinct[first, None, 1:], np.bincount(lane_of, minlength=L).max(), axis=1)
    packed[lane_of, local] = distinct[:, 1:]
    return packed, lambda chosen: chosen[lane_of, local][inverse.reshape(-1)].reshape(L, k)


def _chosen(rows: np.ndarray, policy: GreedyPolicy, models: list[OwnModel | None], lanes: list[int], depth: int,
            task: TaskSettings, transform: str) -> np.ndarray:
    """(L, k) first actions of the cheapest sequences (meaningful in ``lanes``, whose models are ready)."""
    L, k, _ = rows.shape
    s = rows[:, :, None, :]                                        # (L, k, sequences, 4)
    total, alive, looped = np.zeros((L, k, 1)), np.ones((L, k, 1), bool), np.zeros((L, k, 1), bool)
    path = [s]                                                     # the states each sequence has passed
    for _ in range(depth):
        s, total, alive, looped = (np.repeat(x, 2, axis=2) for x in (s, total, alive, looped))
        path = [np.repeat(x, 2, axis=2) for x in path]
        m = s.shape[2]
        actions = np.broadcast_to(np.tile([0, 1], m // 2), (L, k, m))
        pos, vel = s[..., 0].copy(), s[..., 1].copy()             # lanes without a model keep theirs
        for lane in lanes:
            p, v = models[lane].step(s[lane].reshape(-1, 4), actions[lane].reshape(-1))
            pos[lane], vel[lane] = p.reshape(k, m), v.reshape(k, m)
        voltage = s[..., 3]                                        # the pending command is applied next
        cost, forbidden, _ = classify(pos, vel, voltage, task)
        total = total + np.where(alive, cost, 0.0)
        s = np.where(alive[..., None], np.stack([pos, vel, voltage, ramp(voltage, actions, task)], axis=-1), s)
        alive = alive & ~forbidden
        looped |= alive & (cost > 0) & np.any([_same(s, earlier) for earlier in path], axis=0)
        path.append(s)
    out = policy.q_values(s.reshape(L, -1, 4)[:, :, policy.columns])
    leaf = from_network(torch.from_numpy(np.asarray(out, np.float64)), transform).numpy().min(axis=2)
    total = total + np.where(alive, leaf.reshape(total.shape), 0.0)
    # a sequence back in a state it passed, outside the goal, paid steps to get nowhere: with every step
    # outside the goal costing, the optimum never holds such a loop (cut out, the rest costs less), and a
    # deterministic model's loop is one a stationary controller would go round for good (the 1-NN
    # simulator's recorded states: a wheel dithering 0, 1, 0, 1 below its breakaway). Taken only where
    # every sequence loops.
    total = np.where(looped & ~looped.all(axis=2, keepdims=True), np.inf, total)
    half = total.shape[2] // 2
    return (total[..., half:].min(axis=2) < total[..., :half].min(axis=2)).astype(np.int64)


def _same(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Rows equal to within 1e-9: the same state reached along two paths (``ramp`` snaps commands to
    their grid and the model answers recorded values, so this is equality with room for rounding)."""
    return (np.abs(a - b) <= 1e-9).all(axis=-1)


def lookahead_chooser(models: list[OwnModel | None], depth: int, task: TaskSettings, transform: str) -> Chooser:
    """For ``simulator.evaluation.greedy_episodes``: lane l acts through ``models[l]``."""
    return lambda policy, rows: lookahead_actions(rows, policy, models, depth, task, transform)
