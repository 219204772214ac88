"""The paper's 1-NN simulator reproduces the recordings exactly and finds true nearest neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.golfcart import load_transitions
from simulator.dynamics import StepResult
from simulator.knn import KnnDynamics
from tests.conftest import real_data_files


def assert_reproduces(knn: KnnDynamics, transitions) -> None:
    nxt, distance = knn.query(transitions.states, transitions.action)
    assert nxt.shape == (len(transitions), 2) and distance.shape == (len(transitions),)
    assert (distance == 0).all(), f"{(distance > 0).sum()} recorded states are not found at distance 0"
    own = (nxt[:, 0] == transitions.next_pos) & (nxt[:, 1] == transitions.next_vel)
    # a state recorded twice with the same action may map to either of its successors
    keys = np.column_stack([transitions.states, transitions.action])
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    involved = np.isin(group, group[~own])
    recorded: set[tuple] = set(zip(group[involved], transitions.next_pos[involved], transitions.next_vel[involved]))
    for row in np.flatnonzero(~own):
        assert (group[row], nxt[row, 0], nxt[row, 1]) in recorded, f"row {row}: {nxt[row]} is no recorded successor"


def test_every_recorded_transition_is_reproduced(knn, real_transitions):
    assert len(knn) == len(real_transitions)
    assert_reproduces(knn, real_transitions)


def test_built_from_a_subset_of_files(data_dir):
    files = real_data_files()
    subset = load_transitions(files[1:3])
    knn = KnnDynamics.from_files(files[1:3])
    assert len(knn) == len(subset)
    assert_reproduces(knn, subset)
    # queried at states of other sessions, it answers with successors from its own files only
    others = load_transitions(files[3:4])
    nxt, _ = knn.query(others.states[:500], others.action[:500])
    recorded = set(map(tuple, np.column_stack([subset.next_pos, subset.next_vel])))
    assert all(tuple(row) in recorded for row in nxt)


def test_answers_are_the_true_nearest_neighbours(knn, real_transitions):
    rng = np.random.default_rng(7)
    queries = np.column_stack([rng.uniform(-0.6, 0.6, 40), rng.uniform(-0.03, 0.03, 40),
                               np.round(rng.uniform(-1, 1, 40), 1)])
    actions = rng.integers(0, 2, 40)
    nxt, distance = knn.query(queries, actions)
    states = real_transitions.states
    for query, action, got, got_distance in zip(queries, actions, nxt, distance):
        rows = real_transitions.action == action
        brute = np.linalg.norm(states[rows] - query, axis=1)
        best = np.argmin(brute)
        assert got_distance == pytest.approx(brute[best], rel=1e-12)
        nearest = np.flatnonzero(brute == brute[best])  # ties: any of them
        candidates = np.column_stack([real_transitions.next_pos[rows][nearest], real_transitions.next_vel[rows][nearest]])
        assert any((got == candidate).all() for candidate in candidates)


def test_batched_query_equals_single_queries(knn):
    rng = np.random.default_rng(3)
    queries = np.column_stack([rng.uniform(-0.7, 0.7, 64), rng.uniform(-0.04, 0.04, 64),
                               np.round(rng.uniform(-1, 1, 64), 1)])
    actions = rng.integers(0, 2, 64)
    batched, batched_distance = knn.query(queries, actions)
    for row in range(len(queries)):
        single, single_distance = knn.query(queries[row], actions[row])
        np.testing.assert_array_equal(single[0], batched[row])
        assert single_distance[0] == batched_distance[row]


def test_repeated_single_queries_come_from_the_memo_unchanged(knn):
    state = np.array([0.123, -0.004, 0.3])
    first, first_distance = knn.query(state, 0)
    first[0, 0] = 99.0  # a caller writing into its answer must not change later answers
    again, again_distance = knn.query(state.copy(), 0)
    tree_distance, row = knn._trees[0].query(state)
    np.testing.assert_array_equal(again[0], knn._next[0][row])
    assert again_distance[0] == tree_distance == first_distance[0]
    other, _ = knn.query(state, 1)  # the action is part of the key
    np.testing.assert_array_equal(other[0], knn._next[1][knn._trees[1].query(state)[1]])


def test_one_action_broadcasts_over_a_batch(knn):
    queries = np.array([[0.1, 0.0, 0.0], [-0.2, 0.01, 0.3]])
    together, _ = knn.query(queries, 1)
    apart, _ = knn.query(queries, np.array([1, 1]))
    np.testing.assert_array_equal(together, apart)


def test_step_is_the_query(knn, real_transitions):
    rows = np.arange(0, len(real_transitions), 997)
    result = knn.step(real_transitions.states[rows], real_transitions.action[rows], np.arange(len(rows)))
    assert isinstance(result, StepResult)
    nxt, distance = knn.query(real_transitions.states[rows], real_transitions.action[rows])
    np.testing.assert_array_equal(result.next_pos, nxt[:, 0])
    np.testing.assert_array_equal(result.next_vel, nxt[:, 1])
    np.testing.assert_array_equal(result.distance, distance)


def test_needs_both_actions(write_session):
    only_up = write_session("up.npz", action=np.ones(12, dtype=np.int8))
    with pytest.raises(ValueError, match="action 0.*up.npz"):
        KnnDynamics.from_files(only_up)


def test_needs_transitions(write_session):
    transitions = load_transitions(write_session())
    with pytest.raises(ValueError, match="at least one"):
        KnnDynamics(transitions.select(np.zeros(len(transitions), dtype=bool)))


def test_works_on_a_synthetic_session(write_session):
    # no shared data needed: the exactness holds for any archive in the format
    transitions = load_transitions(write_session())
    assert_reproduces(KnnDynamics(transitions), transitions)


@pytest.mark.parametrize("actions", [2, -1, [0, 2, 1]])
def test_actions_outside_zero_one_are_refused(knn, actions):
    # a batched query used to leave such rows as uninitialised memory (np.empty), a single one raised IndexError
    states = np.zeros((3, 3)) if isinstance(actions, list) else np.zeros(3)
    with pytest.raises(ValueError, match="action"):
        knn.query(states, np.asarray(actions))
