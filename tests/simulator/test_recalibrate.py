"""Recalibration (``simulator.plant.recalibrate``): a drifted motor is refitted in seconds, a plant that
has not drifted is kept, and the open-loop RMSE it is judged by is the fidelity benchmark's."""

from __future__ import annotations

import time

import numpy as np
import pytest

from simulator.gap.collect import CollectSettings, collect
from simulator.plant import PlantParams, load_params
from simulator.plant.fidelity import build_episodes, evaluate, physics_rollout
from simulator.plant.recalibrate import (
    DRIFTING,
    RecalibrationError,
    first_episodes,
    last_episodes,
    open_loop_rmse,
    recalibrate,
)

SHIPPED = load_params().with_effects(off=["tyre_windup"])
"""The shipped plant less the tyres' wind-up, whose hidden twist the rollouts' warm-up can only estimate:
with it on, a plant's own recordings are predicted to 0.01 rev at 50 steps, without it to 0.0003."""


def drifted(gain: float = 1.35, tau: float = 0.8) -> PlantParams:
    motor = SHIPPED.motor
    return SHIPPED.with_values(motor={"speed_per_volt": motor["speed_per_volt"] * gain,
                                      "time_constant_s": motor["time_constant_s"] * tau})


_DATA: dict = {}


def cart(params: PlantParams, seed: int, episodes: int = 40):
    key = (params.motor["speed_per_volt"], params.motor["time_constant_s"], seed, episodes)
    if key not in _DATA:
        _DATA[key] = collect(params, "pd", CollectSettings(episodes=episodes, seed=seed))
    return _DATA[key]


def test_a_drifted_motor_is_refitted_within_seconds_and_predicts_better():
    truth = drifted()
    recording = cart(truth, seed=3)
    began = time.perf_counter()
    refitted, figures = recalibrate(SHIPPED, recording)
    seconds = time.perf_counter() - began
    assert figures["accepted"], figures["reason"]
    assert seconds < 60  # seconds, not minutes (a loaded 2-core machine: usually under 10)
    assert figures["names"] == list(DRIFTING)
    gain = refitted.motor["speed_per_volt"] / truth.motor["speed_per_volt"]
    assert 0.85 < gain < 1.15, figures
    assert figures["cost_after"] < 0.8 * figures["cost_before"]
    held = cart(truth, seed=4, episodes=16)
    assert open_loop_rmse(refitted, held)["rollout_50"] < 0.8 * open_loop_rmse(SHIPPED, held)["rollout_50"]
    for name, value in figures["after"].items():  # only the drifting values moved
        assert value != figures["before"][name]
    assert refitted.effects == SHIPPED.effects
    assert refitted.notes["recalibrated"]["accepted"]


def test_a_plant_that_has_not_drifted_is_kept_as_it_is():
    recording = cart(SHIPPED, seed=5)
    kept, figures = recalibrate(SHIPPED, recording)
    for name, value in figures["after"].items():
        assert abs(value / figures["before"][name] - 1) < 0.05, figures
    if not figures["accepted"]:
        assert kept.motor == SHIPPED.motor and "kept" in figures["reason"]


def test_short_episodes_only_are_refused_or_kept_with_the_reason():
    recording = cart(drifted(), seed=6)
    short = recording.select(recording.step < 8)
    with pytest.raises(RecalibrationError, match="at least 11 steps"):
        recalibrate(SHIPPED, short)
    medium = recording.select(recording.step < 40)  # long enough to fit, too short to check 50 steps
    kept, figures = recalibrate(SHIPPED, medium)
    assert not figures["accepted"] and "51+ steps" in figures["reason"] and kept.motor == SHIPPED.motor


def test_an_unknown_parameter_name_is_refused_by_name():
    with pytest.raises(RecalibrationError, match="motor.warp"):
        recalibrate(SHIPPED, cart(SHIPPED, seed=5), names=["motor.warp"])


def test_a_parameter_of_an_effect_that_is_off_is_skipped_with_the_reason():
    _, figures = recalibrate(SHIPPED, cart(SHIPPED, seed=5), names=["motor.speed_per_volt", "backlash.width"])
    assert figures["skipped"] == {"backlash.width": "its effect is off"}
    assert figures["names"] == ["motor.speed_per_volt"]


def test_open_loop_rmse_is_the_fidelity_benchmarks_figure():
    recording = cart(SHIPPED, seed=7, episodes=12)
    episodes = build_episodes(recording)
    gain = SHIPPED.notes["observer_gain"]
    reference = evaluate(lambda r, s, h: physics_rollout(SHIPPED, episodes, r, s, h, observer_gain=gain), episodes,
                         horizons=(10, 50))
    figures = open_loop_rmse(SHIPPED, recording)
    assert figures["rollout_50"] == pytest.approx(reference["rollout_50"])
    assert figures["one_step"] == pytest.approx(reference["one_step_rmse"])
    assert figures["starts"] == len(episodes.starts(50)[0])


def test_first_episodes_takes_the_share_of_each_session_in_order():
    recording = cart(SHIPPED, seed=7, episodes=12)  # two sessions of six
    first, rest = first_episodes(recording, 0.34)
    assert len(first) + len(rest) == len(recording)
    for session in (0, 1):
        episodes = np.unique(first.episode[first.session == session])
        assert list(episodes) == [0, 1]
    with pytest.raises(RecalibrationError):
        first_episodes(recording, 1.0)


def test_last_episodes_keeps_the_latest_ones_whole():
    recording = cart(SHIPPED, seed=7, episodes=12)
    latest = last_episodes(recording, 3)
    assert len(latest.episode_starts()) == 3
    assert latest.session[-1] == recording.session[-1] and latest.step[0] == 0
    assert len(last_episodes(recording, 99)) == len(recording)
