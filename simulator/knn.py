"""The paper's simulator: 1-nearest-neighbour over recorded hardware transitions.

One KD-tree per action over (pos, vel, voltage). Queried with a state and an action, it
finds the recorded transition of that action whose state is nearest (Euclidean) and returns
that transition's next position and velocity. The next voltage is not taken from the
recording: it follows from the actions actually taken (see ``protocol.task``), as in the
authors' simulator. Queried exactly at a recorded state it reproduces that transition.
"""

from __future__ import annotations

import os
from typing import Iterable

import numpy as np
from scipy.spatial import cKDTree

from protocol.golfcart import Recording, load_transitions
from protocol.task import N_ACTIONS
from simulator.dynamics import Dynamics, StepResult

MEMO_LIMIT = 200_000
"""Cached single-wheel queries at most (about 80 MB); the cache starts over beyond it."""


class KnnDynamics(Dynamics):
    """1-NN dynamics; stateless, so any number of wheels can share it."""

    def __init__(self, transitions: Recording):
        if len(transitions) == 0:
            raise ValueError("KnnDynamics needs at least one transition")
        self.transitions = transitions
        states = transitions.states
        self._trees: list[cKDTree] = []
        self._next: list[np.ndarray] = []
        for action in range(N_ACTIONS):
            rows = transitions.action == action
            if not rows.any():
                raise ValueError(f"the recordings hold no transition with action {action}; "
                                 f"1-NN needs both actions ({', '.join(transitions.sources)})")
            # A state recorded twice (the wheel at rest) maps to one of its recorded
            # successors; a query at a recorded state is always at distance 0.
            self._trees.append(cKDTree(states[rows], balanced_tree=True, compact_nodes=True))
            self._next.append(np.stack([transitions.next_pos[rows], transitions.next_vel[rows]], axis=1))
        # Single-wheel queries repeat (a deterministic model revisits recorded states), and a
        # dict lookup is ~50x cheaper than a tree query; bounded so memory cannot run away.
        self._memo: dict[tuple[bytes, int], tuple[np.ndarray, np.ndarray]] = {}

    @classmethod
    def from_files(cls, data: str | os.PathLike | Iterable[str | os.PathLike] | None = None) -> "KnnDynamics":
        """Build from golf-cart .npz files or a directory of them."""
        return cls(load_transitions(data))

    def __len__(self) -> int:
        return len(self.transitions)

    def query(self, states: np.ndarray, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(next (pos, vel) of the neighbour, distance to it) for each (state, action) row."""
        states = np.atleast_2d(np.asarray(states, dtype=np.float64))
        actions = np.asarray(actions).reshape(-1)
        if len(actions) == 1 and len(states) > 1:
            actions = np.full(len(states), actions[0])
        # (a >> 1) is zero exactly for 0 and 1, negatives included: the cheapest exact check
        if len(actions) != len(states) or (actions.astype(np.int64) >> 1).any():
            raise ValueError(f"KnnDynamics.query: need one action (0 or 1) per state; got {len(actions)} "
                             f"action(s) {np.unique(actions)[:5]} for {len(states)} state(s)")
        if len(states) == 1:  # the common single-wheel case, without masking overhead
            nxt, distance = self._lookup(states[0], int(actions[0]))
            return nxt.copy(), distance.copy()
        out = np.empty((len(states), 2))
        distance = np.empty(len(states))
        for action in range(N_ACTIONS):
            mask = actions == action
            if mask.any():
                distance[mask], rows = self._trees[action].query(states[mask])
                out[mask] = self._next[action][rows]
        return out, distance

    def _lookup(self, state: np.ndarray, action: int) -> tuple[np.ndarray, np.ndarray]:
        """Memoised single query; the cached arrays are read-only, so no caller can corrupt them."""
        key = (state.tobytes(), action)
        hit = self._memo.get(key)
        if hit is None:
            distance, row = self._trees[action].query(state)
            if len(self._memo) >= MEMO_LIMIT:
                self._memo.clear()
            nxt, dist = self._next[action][row][None, :], np.array([distance])
            nxt.setflags(write=False)
            dist.setflags(write=False)
            hit = self._memo[key] = (nxt, dist)
        return hit

    def step(self, states: np.ndarray, actions: np.ndarray, index: np.ndarray) -> StepResult:
        if len(states) == 1:  # the environment has checked the action already
            nxt, distance = self._lookup(np.asarray(states[0], dtype=np.float64), int(actions[0]))
            return StepResult(nxt[:, 0], nxt[:, 1], distance)
        nxt, distance = self.query(states, actions)
        return StepResult(nxt[:, 0], nxt[:, 1], distance)
