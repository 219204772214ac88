"""Per-wheel random streams (simulator.noise): a wheel's draws never depend on its neighbours."""

from __future__ import annotations

import numpy as np
import pytest

from simulator.noise import BLOCK, WheelNoise


def test_a_wheels_draws_are_the_same_whichever_wheels_draw_beside_it_and_when():
    alone, crowd = WheelNoise(7, [3]), WheelNoise(7, [9, 3, 5])
    mine, theirs = [], []
    rng = np.random.default_rng(0)
    for step in range(3 * BLOCK):  # past two refills
        mine.append(alone.normal(np.array([0]))[0])
        others = np.flatnonzero(rng.random(2) < 0.5) * 2  # wheels 0 and 2 draw now and then
        index = np.sort(np.r_[others, 1])
        theirs.append(crowd.normal(index)[np.searchsorted(index, 1)])
    assert mine == theirs
    assert alone.uniform(np.array([0]), -1.0, 1.0) == crowd.uniform(np.array([1]), -1.0, 1.0)


def test_wheels_that_all_draw_every_step_draw_what_each_would_alone_and_then_apart():
    # the path for a simulator whose wheels all step (one gather) against one wheel alone, past refills,
    # then the wheels drawing apart
    alone, crowd = WheelNoise(7, [3]), WheelNoise(7, [9, 3, 5])
    mine = [alone.normal(np.array([0]))[0] for _ in range(2 * BLOCK + 10)]
    together = [crowd.normal(np.array([0, 1, 2]))[1] for _ in range(2 * BLOCK)]
    apart = [crowd.normal(np.array([1]))[0] for _ in range(10)]
    assert together + apart == mine


def test_wheels_with_other_keys_or_seeds_draw_other_numbers():
    draws = [WheelNoise(seed, [key]).normal(np.array([0]))[0] for seed, key in ((7, 3), (7, 4), (8, 3))]
    assert len(set(draws)) == 3


def test_a_wheel_past_the_keys_is_added_with_its_number_as_key():
    assert WheelNoise(1, 2).normal(np.array([5]))[0] == WheelNoise(1, [5]).normal(np.array([0]))[0]


@pytest.mark.parametrize("keys", [[], [-1], [0.5], [[1, 2]]])
def test_keys_that_are_not_integers_from_zero_are_refused(keys):
    with pytest.raises(ValueError, match="keys must be one or more integers >= 0"):
        WheelNoise(0, np.array(keys))


def test_an_environment_refuses_noise_keys_that_are_not_one_per_wheel():
    from simulator.env import GolfCartVecEnv
    from simulator.plant import PlantDynamics, load_params
    with pytest.raises(ValueError, match=r"noise_keys must hold one key per wheel \(3\)"):
        GolfCartVecEnv(PlantDynamics(load_params(), n=3), 3, noise_keys=np.arange(2))
