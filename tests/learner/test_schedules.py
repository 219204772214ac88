"""Exploration schedules and start-position strategies: their values, ranges and errors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import integrate, stats

from learner.core.schedules import EXPLORATIONS, FINAL_EPSILON, STARTS, epsilon, start_limit, start_position

EPISODES = 101  # an odd count has a true middle episode (50)


@pytest.mark.parametrize("schedule, first, middle, last", [
    ("none", 0.0, 0.0, 0.0),
    ("constant_2", 0.02, 0.02, 0.02),
    ("constant_10", 0.10, 0.10, 0.10),
    ("linear", 1.0, 1.0 - (1.0 - FINAL_EPSILON) / 2, FINAL_EPSILON),
    ("exponential", 1.0, FINAL_EPSILON ** 0.5, FINAL_EPSILON),
])
def test_epsilon_at_first_middle_and_last_episode(schedule, first, middle, last):
    values = [epsilon(schedule, e, EPISODES) for e in (0, EPISODES // 2, EPISODES - 1)]
    np.testing.assert_allclose(values, [first, middle, last], rtol=1e-12, atol=0)


def test_decaying_schedules_go_from_one_to_five_percent():
    assert FINAL_EPSILON == 0.05
    for schedule in ("linear", "exponential"):
        values = np.array([epsilon(schedule, e, 300) for e in range(300)])
        assert values[0] == 1.0 and values[-1] == pytest.approx(0.05)
        assert (np.diff(values) < 0).all()
    # linear falls by equal steps, exponential by equal ratios
    linear = np.array([epsilon("linear", e, 300) for e in range(300)])
    exponential = np.array([epsilon("exponential", e, 300) for e in range(300)])
    np.testing.assert_allclose(np.diff(linear), np.diff(linear)[0])
    np.testing.assert_allclose(exponential[1:] / exponential[:-1], exponential[1] / exponential[0])
    assert exponential[150] < linear[150]


def test_a_one_episode_run_has_a_defined_epsilon():
    for schedule in EXPLORATIONS:
        value = epsilon(schedule, 0, 1)
        assert 0.0 <= value <= 1.0


def test_unknown_schedule_names_the_choices():
    with pytest.raises(ValueError, match="bogus") as error:
        epsilon("bogus", 0, 10)
    for name in EXPLORATIONS:
        assert name in str(error.value)


@pytest.mark.parametrize("strategy", STARTS)
def test_starts_stay_within_the_range(strategy):
    rng = np.random.default_rng(0)
    episodes = 300
    draws = np.array([start_position(strategy, e % episodes, episodes, rng) for e in range(3000)])
    assert (np.abs(draws) <= 0.5).all()
    assert np.unique(draws).size > 100  # they are draws, not a constant


@pytest.mark.parametrize("strategy, std", [("gaussian_0.15", 0.15), ("gaussian_0.3", 0.3)])
def test_gaussian_starts_have_the_named_spread(strategy, std):
    rng = np.random.default_rng(1)
    draws = np.array([start_position(strategy, 0, 300, rng) for _ in range(10000)])
    # draws are clipped at +-0.5, so the spread is that of a normal censored at the range's edges
    inside = integrate.quad(lambda x: x * x * stats.norm.pdf(x, scale=std), -0.5, 0.5)[0]
    expected = np.sqrt(inside + 0.25 * 2 * stats.norm.sf(0.5, scale=std))
    assert np.std(draws) == pytest.approx(expected, rel=0.03)
    assert abs(np.mean(draws)) < 4 * std / np.sqrt(len(draws))
    assert np.mean(np.abs(draws) == 0.5) == pytest.approx(2 * stats.norm.sf(0.5, scale=std), abs=0.01)


def test_uniform_starts_cover_the_range():
    rng = np.random.default_rng(2)
    draws = np.array([start_position("uniform", e, 300, rng) for e in range(10000)])
    assert np.std(draws) == pytest.approx(1 / np.sqrt(12), rel=0.03)
    assert draws.min() < -0.49 and draws.max() > 0.49


@pytest.mark.parametrize("strategy", ["curriculum_linear", "curriculum_exponential"])
@pytest.mark.parametrize("episodes", [30, 300])
def test_curricula_grow_monotonically_to_the_full_range(strategy, episodes):
    limits = np.array([start_limit(strategy, e, episodes) for e in range(episodes)])
    assert (np.diff(limits) >= 0).all()
    assert limits[0] < 0.5 and limits[-1] == 0.5
    full_from = int(np.ceil(2 / 3 * episodes)) - 1   # reached by two thirds of the run (full_at)
    assert (limits[full_from:] == 0.5).all()
    assert (limits[:full_from - 1] < 0.5).all()
    # and the draws respect the episode's limit
    rng = np.random.default_rng(3)
    for e in (0, episodes // 3, episodes - 1):
        draws = np.array([start_position(strategy, e, episodes, rng) for _ in range(200)])
        assert (np.abs(draws) <= limits[e]).all()


def test_linear_curriculum_grows_by_equal_steps():
    limits = np.array([start_limit("curriculum_linear", e, 300) for e in range(200)])
    np.testing.assert_allclose(np.diff(limits), 0.5 / 200)


def test_exponential_curriculum_rate_and_full_at():
    # the authors' curriculum: min(0.5, exp(e + 1) / (0.5 exp(200)))... is 0.5 exp(e + 1 - 200)
    for e in (150, 190, 198):
        assert start_limit("curriculum_exponential", e, 300) == pytest.approx(0.5 * np.exp(e + 1 - 200))
    slow = [start_limit("curriculum_exponential", e, 300, rate=0.023) for e in (0, 100, 199)]
    assert slow[0] == pytest.approx(0.5 * np.exp(-0.023 * 199)) and slow[0] < slow[1] < slow[2] == 0.5
    early = start_limit("curriculum_exponential", 30, 300, full_at=0.1)
    assert early == 0.5


def test_non_curricula_allow_the_full_range():
    for strategy in ("gaussian_0.15", "gaussian_0.3", "uniform"):
        assert start_limit(strategy, 0, 300) == 0.5
    assert start_limit("uniform", 0, 300, full_range=0.3) == 0.3


@pytest.mark.parametrize("name", ["bogus", "gaussian_0.2", "curriculum"])
def test_unknown_start_strategy_names_the_choices(name):
    for call in (lambda: start_limit(name, 0, 10), lambda: start_position(name, 0, 10, np.random.default_rng(0))):
        with pytest.raises(ValueError, match=name) as error:
            call()
        for choice in STARTS:
            assert choice in str(error.value)
