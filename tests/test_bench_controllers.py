"""The controllers benchmark's head-to-head figure (``tests/bench/controllers.py``), checked on its own:
steps compared only on the starts both controllers solve."""

from __future__ import annotations

import numpy as np

from tests.bench.controllers import steps_ratio


def test_a_steps_ratio_leaves_out_the_starts_either_controller_fails_and_pools_the_lanes():
    steps = np.array([[10.0, np.nan, 30.0],
                      [20.0, 40.0, np.nan]])      # two lanes (seeds), three starts; NaN: failed
    reference = np.array([5.0, 10.0, np.nan])     # the reference fails start 2
    # kept: (lane 0, start 0), (lane 1, start 0), (lane 1, start 1): 70 / 3 against 20 / 3
    assert steps_ratio(steps, reference) == 3.5
    # a controller that solves a slow start the reference fails is not charged for it
    assert steps_ratio(np.array([[10.0, 10.0, 90.0]]), np.array([10.0, 10.0, np.nan])) == 1.0
    assert steps_ratio(np.array([[np.nan, 5.0]]), np.array([4.0, np.nan])) is None
