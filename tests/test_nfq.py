"""NFQ: settings, pattern sets and targets, reproducible seeded runs, and a short run that learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learner.evaluate import evaluate, fixed_starts
from learner.fit import StackedMLP
from learner.network import ARCHITECTURES, init_weights
from learner.nfq import NFQSettings, PatternSet, compute_targets, train, train_lanes
from learner.rollout import run_episodes
from learner.schedules import epsilon
from protocol.task import TaskSettings
from simulator.env import GolfCartVecEnv

torch.set_num_threads(1)
TASK = TaskSettings()
TIMING_FIELDS = ("act_s", "fit_s")


def comparable_log(result) -> list[dict]:
    """The per-episode log without its wall-clock fields."""
    return [{k: v for k, v in dataclasses.asdict(entry).items() if k not in TIMING_FIELDS} for entry in result.log]


# --- settings -------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, choices", [
    ("exploration", "sometimes", "linear"), ("starts", "anywhere", "curriculum_exponential"),
    ("parameters", 50, "39, 61, 91, 121, 171"),
])
def test_unknown_setting_values_name_the_choices(field, value, choices):
    with pytest.raises(ValueError, match=str(value)) as error:
        NFQSettings(**{field: value})
    assert choices in str(error.value)


@pytest.mark.parametrize("changes", [{"episodes": 0}, {"max_epochs": 0}, {"reset_every": -1},
                                     {"hint_percent": 100}, {"gamma": 0.0}, {"gamma": 1.5}])
def test_out_of_range_settings_are_refused(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        NFQSettings(**changes)


def test_replace_rejects_unknown_fields_and_keeps_the_original():
    settings = NFQSettings()
    with pytest.raises(ValueError, match="unknown=?.*known: .*episodes"):
        settings.replace(unknown=1)
    changed = settings.replace(episodes=7)
    assert changed.episodes == 7 and settings.episodes == 300
    with pytest.raises(ValueError, match="exploration"):
        settings.replace(exploration="bogus")  # replace validates like the constructor


def test_faithful_runs_fixed_epochs():
    faithful = NFQSettings.faithful(episodes=5)
    assert faithful.tolerance == 0.0 and faithful.min_epochs == 0 and faithful.episodes == 5


# --- pattern set and targets ----------------------------------------------------------------------

def test_pattern_set_grows_and_keeps_its_rows():
    patterns = PatternSet(lanes=2, capacity=4)
    rng = np.random.default_rng(0)
    first = rng.uniform(-1, 1, (3, 4))
    patterns.append(0, first, rng.uniform(-1, 1, (3, 3)), np.full(3, 0.001), np.ones(3))
    second = rng.uniform(-1, 1, (5, 4))
    patterns.append(0, second, rng.uniform(-1, 1, (5, 3)), np.full(5, 0.002), np.zeros(5))
    patterns.append(1, first[:2], np.zeros((2, 3)), np.zeros(2), np.zeros(2), hint=True)
    assert patterns.capacity >= 8
    inputs, _, costs, bootstrap, weight = patterns.view()
    assert inputs.shape == (2, 4, 8)
    np.testing.assert_allclose(inputs[0, :, :3].numpy(), first.T, rtol=1e-6)
    np.testing.assert_allclose(inputs[0, :, 3:].numpy(), second.T, rtol=1e-6)
    np.testing.assert_allclose(costs[0].numpy(), [0.001] * 3 + [0.002] * 5, rtol=1e-6)
    np.testing.assert_array_equal(bootstrap[0].numpy(), [1] * 3 + [0] * 5)
    # each lane's rows weigh 1/rows, its padding 0
    np.testing.assert_allclose(weight.numpy(), [[1 / 8] * 8, [1 / 2] * 2 + [0] * 6], rtol=1e-6)
    assert list(patterns.transitions) == [8, 0] and list(patterns.hints) == [0, 2]


def test_targets_bootstrap_on_the_best_next_action():
    layers = init_weights(ARCHITECTURES[61], np.random.default_rng(1), lanes=2)
    net = StackedMLP(layers)
    rng = np.random.default_rng(2)
    next_states = torch.tensor(rng.uniform(-0.5, 0.5, (2, 3, 6)), dtype=torch.float32)
    costs = torch.full((2, 6), 0.001)
    bootstrap = torch.tensor([[1, 1, 1, 0, 0, 1]] * 2, dtype=torch.float32)
    gamma = torch.tensor([1.0, 0.5])
    targets = compute_targets(net, next_states, costs, bootstrap, gamma)
    q = [net.forward(torch.cat([next_states, torch.full((2, 1, 6), float(a))], dim=1)) for a in (0, 1)]
    expected = costs + gamma[:, None] * torch.minimum(q[0], q[1]) * bootstrap
    torch.testing.assert_close(targets, expected)
    torch.testing.assert_close(targets[:, 3:5], costs[:, 3:5])  # terminal (and hint) rows: just the cost


# --- whole runs -------------------------------------------------------------------------------------

SMALL = NFQSettings(episodes=6, parameters=39, exploration="linear", starts="uniform", max_epochs=30,
                    reset_every=3, hint_percent=5.0)


def test_a_seeded_run_reproduces_itself(knn):
    first = train(SMALL.replace(seed=5), knn)
    second = train(SMALL.replace(seed=5), knn)
    assert comparable_log(first) == comparable_log(second)
    for (w, b), (w2, b2) in zip(first.layers, second.layers):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    other = train(SMALL.replace(seed=6), knn)
    assert [e.start for e in other.log] != [e.start for e in first.log]
    assert not np.array_equal(other.layers[0][0], first.layers[0][0])


def test_the_log_follows_the_run(knn):
    result = train(SMALL.replace(seed=2), knn)
    assert [e.episode for e in result.log] == list(range(SMALL.episodes))
    assert [e.epsilon for e in result.log] == [epsilon(SMALL.exploration, e, SMALL.episodes) for e in range(SMALL.episodes)]
    # transitions grow by each episode's length; resets every 3 episodes but never after the last one
    np.testing.assert_array_equal([e.transitions for e in result.log], np.cumsum([e.length for e in result.log]))
    assert [e.reset for e in result.log] == [False, False, True, False, False, False]
    assert all(1 <= e.epochs <= SMALL.max_epochs and np.isfinite(e.loss) for e in result.log)
    assert all(abs(e.start) <= TASK.start_range and 1 <= e.length <= TASK.episode_steps for e in result.log)
    assert result.transitions == result.log[-1].transitions
    shapes = [(w.shape, b.shape) for w, b in result.layers]
    assert shapes == [((4, 4), (4,)), ((4, 3), (3,)), ((3, 1), (1,))]


def test_lanes_must_share_size_and_length(knn):
    with pytest.raises(ValueError, match="parameters"):
        train_lanes([SMALL, SMALL.replace(parameters=61)], knn)


def random_policy_evaluation(knn, starts: np.ndarray, seeds=(0, 1, 2)) -> tuple[float, float]:
    """Mean episode cost and failures of a uniformly random policy from ``starts``, over a few seeds."""
    costs, failures = [], []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        played = run_episodes(GolfCartVecEnv(knn, len(starts)), lambda states, t: rng.integers(0, 2, len(states)), starts)
        costs.append(played.total_cost.mean())
        failures.append(played.terminal.any(axis=0).sum())
    return float(np.mean(costs)), float(np.mean(failures))


def test_a_short_run_improves_on_a_random_policy(knn):
    """Three seeds of a 60-episode run (one batched call); the median seed must clearly beat random.

    Uniform starts (those of the evaluation) and exactly 150 epochs per iteration make 60 episodes
    enough. Checked on seed groups 0-2, 100-102 and 200-202: median failures 0/15/12 of 100 and
    median cost 0.19/0.43/0.34, against random 98 failures and cost 1.10; a learner fitting random
    targets instead of its own (a learner that ignores the targets) got 61/77/75 and 0.76/0.89/0.84.
    """
    starts = fixed_starts(task=TASK)
    settings = NFQSettings.faithful(episodes=60, parameters=61, starts="uniform", exploration="constant_10")
    results = train_lanes([settings.replace(seed=seed) for seed in range(3)], knn)
    learned = evaluate([r.layers for r in results], knn, TASK, starts=starts)
    random_cost, random_failures = random_policy_evaluation(knn, starts)
    median_cost = float(np.median([e.mean_cost for e in learned]))
    median_failures = float(np.median([e.failures for e in learned]))
    summary = f"learned {[(round(e.mean_cost, 3), e.failures) for e in learned]}, random {random_cost:.3f}/{random_failures}"
    assert median_failures <= 0.5 * random_failures, summary
    assert median_cost <= 0.6 * random_cost, summary
