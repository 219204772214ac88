"""System identification: it recovers a known plant, and the shipped parameters beat the baselines held out."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from protocol.golfcart import DEFAULT_DATA_DIR, load_transitions
from simulator.knn import KnnDynamics
from simulator.plant import PlantDynamics, PlantParams, load_params
from simulator.plant.fidelity import LinearModel, build_episodes, evaluate, knn_rollout, physics_rollout
from simulator.plant.fitting import Objective, fit
from simulator.plant.identify import identify, main
from simulator.noise import WheelNoise

SESSION = DEFAULT_DATA_DIR / "session_20210506_191611.npz"
HELD_OUT = ("session_20210506_195602", "session_20210506_201740", "session_20210506_203442")

needs_data = pytest.mark.skipif(not SESSION.exists(),
                                reason=f"the shared golf-cart sessions are absent ({DEFAULT_DATA_DIR})")

TRUE = PlantParams().with_effects(only=["coulomb_friction", "spring_load", "saturation", "latency", "quantization"]).with_values(
    motor={"speed_per_volt": 3.0, "time_constant_s": 0.08},
    coulomb_friction={"kinetic": 6.0, "breakaway": 9.0, "stribeck_speed": 0.3},
    spring_load={"stiffness": 3.0, "centre": 0.0, "cubic": 60.0},
    saturation={"limit": 0.8}, latency={"steps": 1})


def real_slice(episodes: int = 40):
    recorded = load_transitions([SESSION])
    return recorded.select(recorded.episode < episodes)


def synthesize(recorded, params: PlantParams):
    """The recorded voltages replayed on a known plant from the recorded starts (at rest)."""
    first = recorded.episode_starts()
    lengths = np.diff(np.r_[first, len(recorded)])
    count = len(first)
    dynamics = PlantDynamics(params, n=count, seed=0)
    dynamics.reset(np.arange(count), recorded.pos[first], WheelNoise(0, count))
    pos, vel = recorded.pos[first].copy(), np.zeros(count)
    new_pos, new_vel, new_next = np.empty(len(recorded)), np.empty(len(recorded)), np.empty(len(recorded))
    for step in range(lengths.max()):
        live = np.flatnonzero(step < lengths)
        rows = first[live] + step
        states = np.stack([pos[live], vel[live], recorded.voltage[rows]], axis=1)
        result = dynamics.step(states, recorded.action[rows], live)
        new_pos[rows], new_vel[rows], new_next[rows] = pos[live], vel[live], result.next_pos
        pos[live], vel[live] = result.next_pos, result.next_vel
    return dataclasses.replace(recorded, pos=new_pos, vel=new_vel, next_pos=new_next, next_vel=new_next - new_pos)


@needs_data
def test_fit_recovers_a_known_plant_from_recorded_voltages():
    synthetic = synthesize(real_slice(), TRUE)
    objective = Objective(build_episodes(synthetic), short_starts=250, long_starts=120, seed=3)
    start = TRUE.with_values(motor={"speed_per_volt": 2.2, "time_constant_s": 0.05},
                             coulomb_friction={"kinetic": 3.0, "breakaway": 7.0},
                             spring_load={"stiffness": 8.0, "centre": 0.05, "cubic": 20.0}, saturation={"limit": 0.95})
    fixed = [("coulomb_friction", "stribeck_speed"), ("latency", "fraction"), ("observer", "gain")]
    result = fit(start, objective, observer_gain=1.0, max_evaluations=25, fixed=fixed)
    got = result.params
    assert got.motor["speed_per_volt"] == pytest.approx(3.0, rel=0.1)
    assert got.motor["time_constant_s"] == pytest.approx(0.08, rel=0.15)
    assert got.value("saturation", "limit") == pytest.approx(0.8, rel=0.05)
    assert got.value("coulomb_friction", "kinetic") == pytest.approx(6.0, rel=0.25)
    assert got.value("spring_load", "cubic") == pytest.approx(60.0, rel=0.25)
    assert abs(got.value("spring_load", "centre")) < 0.03
    assert np.mean(objective.residuals(got, result.observer_gain) ** 2) < 0.1 * np.mean(
        objective.residuals(start, 1.0) ** 2)


@needs_data
def test_identify_selects_the_effects_a_known_plant_has():
    synthetic = synthesize(real_slice(30), TRUE.with_effects(off=["saturation", "coulomb_friction"]))
    params, _ = identify(synthetic, candidates=("spring_load", "dead_zone"), latencies=(0, 1),
                         max_evaluations=8, starts=250, log=lambda line: None)
    assert params.value("latency", "steps") == 1 and params.enabled("latency")
    assert params.enabled("spring_load")
    assert not params.enabled("dead_zone")
    assert params.enabled("quantization")
    trials = [entry["trial"] for entry in params.notes["selection"]]
    assert trials == ["all", "-spring_load", "-dead_zone", "latency.steps=1"]


@needs_data
def test_shipped_parameters_beat_the_baselines_on_held_out_sessions():
    files = sorted(DEFAULT_DATA_DIR.glob("*.npz"))
    test_files = [f for f in files if f.stem in HELD_OUT]
    train_files = [f for f in files if f not in test_files]
    params = load_params()
    assert not set(params.notes["identified_from"]) & {f.name for f in test_files}, "shipped file saw the test sessions"
    train, episodes = load_transitions(train_files), build_episodes(load_transitions(test_files))
    gain = params.notes["observer_gain"]
    physics = evaluate(lambda r, s, h: physics_rollout(params, episodes, r, s, h, observer_gain=gain), episodes,
                       max_starts=None)
    linear_model = LinearModel(train)
    linear = evaluate(lambda r, s, h: linear_model.rollout(episodes, r, s, h), episodes, max_starts=None)
    knn = KnnDynamics(train)
    nearest = evaluate(lambda r, s, h: knn_rollout(knn, episodes, r, s, h), episodes, max_starts=None)
    for key in ("one_step_rmse", "rollout_10", "rollout_25", "rollout_50"):
        assert physics[key] < nearest[key], key
        assert physics[key] < linear[key], key  # one step: 0.00163 vs 0.00195 rev/step
    for key in ("rollout_10", "rollout_25", "rollout_50"):
        assert physics[key] < 0.7 * min(linear[key], nearest[key]), key


@needs_data
def test_cli_writes_a_loadable_parameter_file(tmp_path):
    out = tmp_path / "fitted.json"
    code = main([str(SESSION), "--out", str(out), "--effects", "spring_load", "--latencies", "0",
                 "--max-evaluations", "5", "--starts", "100"])
    assert code == 0
    params = load_params(out)
    assert params.notes["identified_from"] == [SESSION.name]
    assert params.enabled("quantization")


def test_cli_rejects_unknown_effects_and_missing_files(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([str(SESSION), "--effects", "warp_drive"])
    assert exit_info.value.code == 2
    assert "warp_drive" in capsys.readouterr().err
    assert main([str(tmp_path / "absent.npz"), "--out", str(tmp_path / "x.json")]) == 2
    assert "absent.npz" in capsys.readouterr().err
