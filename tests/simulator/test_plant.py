"""The physics plant: each effect moves behaviour the expected way, files round-trip, both faces agree."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from simulator.env import GolfCartEnv, GolfCartVecEnv
from simulator.plant import EFFECTS, ParamsError, Plant, PlantDynamics, PlantParams, load_params
from simulator.plant.effects import OLD_FORMAT, upgrade_v1
from simulator.plant.model import Coefficients, WheelState, integrate
from simulator.noise import WheelNoise

COUNTS = 11208


def bare(**values) -> PlantParams:
    """Base motor only (every effect off), with some values changed."""
    params = PlantParams().with_values(motor={"speed_per_volt": 2.0, "time_constant_s": 0.05})
    return params.with_values(**values) if values else params


def travel(params: PlantParams, command: float, seconds: float, start: float = 0.0) -> float:
    plant = Plant(params, seed=0)
    plant.reset(start)
    plant.advance(command, seconds)
    return plant.position_rev - start


def test_base_motor_reaches_its_steady_speed():
    plant = Plant(bare(), seed=0)
    plant.advance(0.5, 1.0)
    assert plant.motor_velocity_rev_s == pytest.approx(1.0, rel=1e-3)  # speed_per_volt * 0.5


def test_dead_zone_small_command_does_not_move():
    with_zone = bare().with_effects(on=["dead_zone"]).with_values(dead_zone={"width": 0.2})
    assert travel(with_zone, 0.15, 0.5) == 0.0
    assert travel(with_zone.with_effects(off=["dead_zone"]), 0.15, 0.5) > 0.05
    assert travel(with_zone, 0.6, 0.5) > 0.05


def test_coulomb_stiction_holds_below_breakaway_and_friction_slows():
    friction = bare().with_effects(on=["coulomb_friction"]).with_values(
        coulomb_friction={"kinetic": 5.0, "breakaway": 12.0})
    # 0.2 command drives 0.2 * 2 / 0.05 = 8 rev/s^2 < breakaway 12: stuck.
    assert travel(friction, 0.2, 0.5) == 0.0
    assert travel(friction.with_effects(off=["coulomb_friction"]), 0.2, 0.5) > 0.05
    moving_with, moving_without = travel(friction, 0.8, 0.5), travel(bare(), 0.8, 0.5)
    assert 0 < moving_with < moving_without


def test_coulomb_friction_stops_a_coasting_wheel():
    friction = bare().with_effects(on=["coulomb_friction"]).with_values(
        coulomb_friction={"kinetic": 20.0, "breakaway": 20.0})
    plant = Plant(friction, seed=0)
    plant.advance(1.0, 0.3)
    plant.advance(0.0, 0.5)
    assert plant.motor_velocity_rev_s == 0.0
    position = plant.position_rev
    plant.advance(0.0, 0.2)
    assert plant.position_rev == position


def test_viscous_friction_lowers_steady_speed():
    viscous = bare().with_effects(on=["viscous_friction"]).with_values(viscous_friction={"coefficient": 20.0})
    plant = Plant(viscous, seed=0)
    plant.advance(1.0, 1.0)
    assert plant.motor_velocity_rev_s == pytest.approx(2.0 / (1 + 20.0 * 0.05), rel=1e-3)


def test_saturation_caps_the_command():
    capped = bare().with_effects(on=["saturation"]).with_values(saturation={"limit": 0.5})
    assert travel(capped, 1.0, 0.5) == pytest.approx(travel(bare(), 0.5, 0.5))
    assert travel(capped, 0.3, 0.5) == pytest.approx(travel(bare(), 0.3, 0.5))


def test_spring_load_pulls_toward_centre_with_zero_command():
    spring = bare().with_effects(on=["spring_load"]).with_values(spring_load={"stiffness": 30.0, "centre": 0.0})
    assert travel(spring, 0.0, 0.5, start=0.3) < -0.05
    assert travel(spring, 0.0, 0.5, start=-0.3) > 0.05
    assert travel(spring.with_effects(off=["spring_load"]), 0.0, 0.5, start=0.3) == 0.0


def test_tyre_windup_springs_the_wheel_back_by_its_slide_free_twist():
    # Limit 2 rev/s^2 at stiffness 200 /s^2: the contact patch slides after 0.01 rev of twist.
    windup = bare().with_effects(on=["tyre_windup"]).with_values(tyre_windup={"stiffness": 200.0, "limit": 2.0})
    for params, spring_back in ((windup, 0.01), (windup.with_effects(off=["tyre_windup"]), 0.0)):
        plant = Plant(params, seed=0)
        plant.advance(0.5, 0.5)  # turned about 0.4 rev: the patch slid along behind the wheel
        peak = plant.position_rev
        for _ in range(200):  # released: the twist pulls the wheel back to the last grip point
            plant.advance(0.0, 0.01)
            peak = max(peak, plant.position_rev)
        assert peak - plant.position_rev == pytest.approx(spring_back, abs=0.002)


def test_steering_lock_pushes_back_only_beyond_its_position():
    lock = bare().with_effects(on=["end_stop"]).with_values(end_stop={"position": 0.4, "stiffness": 300.0})
    # 0.2 command drives 0.2 * 2 / 0.05 = 8 rev/s^2: the stop balances it 8 / 300 rev past 0.4.
    assert travel(lock, 0.2, 3.0, start=0.3) + 0.3 == pytest.approx(0.4 + 8.0 / 300.0, abs=2e-3)
    assert travel(lock, 0.0, 0.5, start=0.3) == 0.0  # inside the lock: no pull
    assert travel(lock, 0.0, 0.5, start=-0.6) > 0.1  # beyond it on the other side: pushed back
    assert travel(lock.with_effects(off=["end_stop"]), 0.2, 3.0, start=0.3) > 1.0


def test_current_limit_cuts_a_stalled_drive_but_not_a_running_one():
    # Against a stiff spring the wheel stalls, the current stays high and the cut-out sags the drive;
    # a free-running wheel's back-EMF cancels the command, so its current (and sag) stay small.
    limited = bare().with_effects(on=["current_limit"]).with_values(current_limit={"coefficient": 1.5,
                                                                                   "time_constant_s": 0.1})
    stalled = limited.with_effects(on=["spring_load"]).with_values(spring_load={"stiffness": 400.0})
    assert abs(travel(stalled, 0.8, 1.0)) < 0.5 * abs(travel(stalled.with_effects(off=["current_limit"]), 0.8, 1.0))
    assert travel(limited, 0.8, 1.0) == pytest.approx(travel(bare(), 0.8, 1.0), rel=0.1)


def first_format(data: dict) -> dict:
    """The shipped parameters written the way ``dcmotor-plant/1`` files were (twist, lock in spring_load,
    the cut-out in thermal_drift)."""
    effects = data["effects"]
    windup, lock, limit = effects.pop("tyre_windup"), effects.pop("end_stop"), effects.pop("current_limit")
    effects["spring_load"].update(windup_stiffness=windup["stiffness"] if windup["enabled"] else 0.0,
                                  windup_limit=windup["limit"], lock_position=lock["position"],
                                  lock_stiffness=lock["stiffness"] if lock["enabled"] else 0.0)
    effects["spring_load"]["enabled"] = effects["spring_load"]["enabled"] or windup["enabled"] or lock["enabled"]
    if limit["enabled"]:
        effects["thermal_drift"] = {k: v for k, v in limit.items()}
    return {**data, "format": OLD_FORMAT}


def test_first_format_files_map_onto_the_separate_effects_and_move_alike(tmp_path):
    new = load_params().with_effects(on=["tyre_windup", "current_limit", "spring_load"], off=["end_stop"]).with_values(
        tyre_windup={"stiffness": 300.0, "limit": 6.0}, current_limit={"coefficient": 1.5, "time_constant_s": 0.3},
        thermal_drift={k: v[0] for k, v in EFFECTS["thermal_drift"].items()},  # a v1 file had one sag only
        end_stop={"stiffness": 0.0})  # ... and wrote a lock that is off as stiffness 0
    path = tmp_path / "v1.json"
    path.write_text(json.dumps(first_format(new.to_dict())))
    old = load_params(path)
    assert old.enabled_effects == new.enabled_effects
    assert old.effects == new.effects and old.notes["upgraded_from"] == OLD_FORMAT
    tracks = []
    for params in (old, new):
        plant = Plant(params, seed=0)
        plant.reset(0.2)
        tracks.append([plant.advance(c, 0.02) or plant.position_rev for c in [0.6] * 20 + [-0.8] * 20 + [0.0] * 20])
    assert tracks[0] == tracks[1]


@pytest.mark.parametrize("keys", [("windup_stiffness", "windup_limit"), ("lock_position", "lock_stiffness")])
def test_first_format_file_without_the_later_spring_keys_reads_them_as_off(keys):
    data = first_format(load_params().to_dict())
    for key in keys:
        del data["effects"]["spring_load"][key]
    upgraded = upgrade_v1(data)["effects"]
    effect = "tyre_windup" if keys[0].startswith("windup") else "end_stop"
    assert upgraded[effect]["enabled"] is False and upgraded[effect]["stiffness"] == 0.0


def test_slow_first_format_thermal_drift_stays_thermal():
    data = first_format(load_params().to_dict())
    data["effects"]["thermal_drift"] = {"enabled": True, "coefficient": 0.1, "time_constant_s": 90.0}
    upgraded = upgrade_v1(data)["effects"]
    assert upgraded["thermal_drift"]["enabled"] and not upgraded["current_limit"]["enabled"]


def test_backlash_delays_the_wheel_after_a_reversal():
    slack = bare().with_effects(on=["backlash"]).with_values(backlash={"width": 0.02})
    for params, expect_still in ((slack, True), (bare(), False)):
        plant = Plant(params, seed=0)
        plant.advance(0.5, 0.3)
        plant.advance(-0.5, 0.05)  # the motor stops and turns back ...
        before = plant.position_rev
        plant.advance(-0.5, 0.005)
        # ... and with slack the wheel waits until the chain is taken up on the other side.
        assert (plant.position_rev == before) == expect_still


def test_cogging_makes_speed_depend_on_position():
    cog = bare().with_effects(on=["cogging"]).with_values(cogging={"amplitude": 5.0, "cycles_per_rev": 20.0})
    speeds = {}
    for name, params in (("on", cog), ("off", bare())):
        plant = Plant(params, seed=0)
        plant.advance(0.5, 1.5)
        samples = []
        for _ in range(100):
            plant.advance(0.5, 0.002)
            samples.append(plant.motor_velocity_rev_s)
        speeds[name] = np.ptp(samples)
    assert speeds["on"] > 0.05 and speeds["off"] < 1e-6


def test_thermal_drift_sags_speed_as_the_coil_heats():
    # A viscous load keeps current flowing at steady speed, so the coil warms and the gain sags.
    loaded = bare().with_effects(on=["viscous_friction"]).with_values(viscous_friction={"coefficient": 20.0})
    hot = loaded.with_effects(on=["thermal_drift"]).with_values(thermal_drift={"coefficient": 0.3, "time_constant_s": 1.0})
    plant = Plant(hot, seed=0)
    plant.advance(1.0, 0.5)
    early = plant.motor_velocity_rev_s
    plant.advance(1.0, 5.0)
    assert plant.motor_velocity_rev_s < 0.97 * early
    cold = Plant(loaded, seed=0)
    cold.advance(1.0, 5.0)
    assert cold.motor_velocity_rev_s == pytest.approx(1.0, rel=1e-3)


def test_thermal_sag_never_reverses_the_drive():
    # A reversal at full command makes the squared current 4: with coefficient 2 the gain would
    # be 1 - 2 * heat < 0 and drive the wheel on forward; it stops at 0 (the drive is cut).
    hot = bare().with_effects(on=["thermal_drift"]).with_values(thermal_drift={"coefficient": 2.0, "time_constant_s": 0.1})
    plant = Plant(hot, seed=0)
    plant.advance(1.0, 1.0)
    before = plant.motor_velocity_rev_s
    fastest = before
    for _ in range(50):
        plant.advance(-1.0, 0.02)
        fastest = max(fastest, plant.motor_velocity_rev_s)
    assert before > 1.5 and fastest == before  # only slowed down, never pushed on
    assert abs(plant.motor_velocity_rev_s) < 0.1  # the cut drive leaves the wheel stopped


def test_quantization_gives_whole_counts():
    quantised = bare().with_effects(on=["quantization"])
    dynamics = PlantDynamics(quantised, n=4, seed=0)
    noise = WheelNoise(0, 4)
    dynamics.reset(np.arange(4), np.zeros(4), noise)
    state = np.array([[0.0, 0.0, v] for v in (0.3, 0.5, -0.7, 1.0)])
    for _ in range(5):
        result = dynamics.step(state, np.zeros(4, dtype=int), np.arange(4))
        counts = result.next_pos * COUNTS
        np.testing.assert_allclose(counts, np.round(counts), atol=1e-9)
        state[:, 0], state[:, 1] = result.next_pos, result.next_vel
    raw = PlantDynamics(bare(), n=1, seed=0)
    raw.reset(np.arange(1), np.zeros(1), WheelNoise(1))
    counts = raw.step(np.array([[0.0, 0.0, 0.37]]), np.zeros(1, dtype=int), np.arange(1)).next_pos * COUNTS
    assert abs(counts[0] - np.round(counts[0])) > 1e-6
    plant = Plant(quantised, seed=0)
    plant.advance(0.4, 0.1)
    assert isinstance(plant.encoder_counts(), int)
    assert plant.encoder_counts() == round(plant.position_rev * COUNTS)


def test_latency_shifts_the_response_by_whole_steps():
    commands = [0.0, 0.0, 0.6, 0.6, 0.6, 0.0, -0.6, -0.6, 0.0, 0.0, 0.0, 0.0]
    tracks = {}
    for steps in (0, 1, 2):
        params = bare().with_effects(on=["latency"] if steps else []).with_values(latency={"steps": steps})
        dynamics = PlantDynamics(params, n=1, seed=0)
        dynamics.reset(np.arange(1), np.zeros(1), WheelNoise(0, 1))
        pos, track = 0.0, []
        for command in commands:
            result = dynamics.step(np.array([[pos, 0.0, command]]), np.zeros(1, dtype=int), np.arange(1))
            pos = float(result.next_pos[0])
            track.append(pos)
        tracks[steps] = np.array(track)
    np.testing.assert_allclose(tracks[1][1:], tracks[0][:-1], atol=1e-12)
    np.testing.assert_allclose(tracks[2][2:], tracks[0][:-2], atol=1e-12)
    assert np.abs(tracks[0]).max() > 0.01


def test_continuous_latency_delays_by_the_same_time():
    params = bare().with_effects(on=["latency"]).with_values(latency={"steps": 2})
    delayed, prompt = Plant(params, seed=0), Plant(bare(), seed=0)
    delayed.advance(0.7, 0.04)
    assert delayed.position_rev == 0.0
    delayed.advance(0.7, 0.3)
    prompt.advance(0.7, 0.3)
    assert delayed.position_rev == pytest.approx(prompt.position_rev, abs=1e-12)


def test_sensor_noise_is_seeded():
    noisy = bare().with_effects(on=["sensor_noise"]).with_values(sensor_noise={"std_counts": 3.0})
    readings = []
    for seed in (1, 1, 2):
        plant = Plant(noisy, seed=seed)
        plant.advance(0.0, 0.1)
        readings.append([plant.encoder_counts() for _ in range(20)])
    assert readings[0] == readings[1] and readings[0] != readings[2]
    assert len(set(readings[0])) > 1
    quiet = Plant(bare(), seed=1)
    assert len({quiet.encoder_counts() for _ in range(20)}) == 1


def test_substeps_are_at_most_one_millisecond():
    co = Coefficients.from_params(bare())
    assert co.substep <= 0.001
    # Any duration splits into equal sub-steps <= 1 ms: one 20.7 ms call equals 23 calls of 0.9 ms.
    one, many = WheelState(1), WheelState(1)
    integrate(one, np.array([0.8]), 0.0207, co)
    for _ in range(23):
        integrate(many, np.array([0.8]), 0.0009, co)
    assert one.motor_pos[0] == pytest.approx(many.motor_pos[0], rel=1e-12)
    with pytest.raises(ParamsError, match="substep_s"):
        bare(motor={"substep_s": 0.002})


@pytest.mark.parametrize("latency", [None, {"steps": 1, "fraction": 0.0}, {"steps": 1, "fraction": 0.4}])
@pytest.mark.parametrize("wheels", [1, 3])  # the float path for one wheel, numpy for several
def test_plant_and_dynamics_agree_step_by_step(latency, wheels):
    params = load_params().with_effects(off=["sensor_noise", "quantization", "backlash"])
    if latency:
        params = params.with_effects(on=["latency"]).with_values(latency=latency)
    plant = Plant(params, seed=0)
    plant.reset(0.2)
    dynamics = PlantDynamics(params, n=wheels, seed=0)
    dynamics.reset(np.arange(wheels), np.full(wheels, 0.2), WheelNoise(0, wheels))
    pos, excursion = np.full(wheels, 0.2), 0.0
    for command in [0.3, 0.5, 0.8, 0.8, 0.4, 0.0, -0.5, -0.9, -0.9, 0.0, 0.0, 0.0]:
        plant.advance(command, 0.02)
        excursion = max(excursion, abs(plant.position_rev - 0.2))
        states = np.stack([pos, np.zeros(wheels), np.full(wheels, command)], axis=1)
        pos = dynamics.step(states, np.zeros(wheels, dtype=int), np.arange(wheels)).next_pos
        # 1e-9 rev = 1e-5 counts: the shipped file's latency fraction (a few 1e-6) adds a sub-step
        # far shorter than the others, whose rounding the two faces accumulate in different order.
        np.testing.assert_allclose(pos, plant.position_rev, rtol=0, atol=1e-9)
    assert excursion > 0.01


@pytest.mark.parametrize("effects", [["coulomb_friction", "spring_load", "tyre_windup", "end_stop", "backlash",
                                      "saturation", "dead_zone"],
                                     ["cogging", "thermal_drift", "current_limit", "viscous_friction", "coulomb_friction"]])
def test_one_wheel_alone_moves_as_it_does_among_many(effects):
    # One kernel serves every batch size: a wheel advanced alone equals the same wheel in a batch.
    params = load_params().with_effects(only=effects).with_values(
        motor={"electrical_time_constant_s": 0.004}, coulomb_friction={"stribeck_speed": 0.5},
        cogging={"amplitude": 3.0, "cycles_per_rev": 12.0}, thermal_drift={"coefficient": 0.2, "time_constant_s": 5.0},
        current_limit={"coefficient": 0.8, "time_constant_s": 0.2}, tyre_windup={"stiffness": 400.0, "limit": 5.0},
        end_stop={"position": 0.25, "stiffness": 200.0})
    co = Coefficients.from_params(params)
    batch, single = WheelState(5), WheelState(1)
    batch.reset(slice(None), np.linspace(-0.3, 0.3, 5), 0.5 * co.backlash)
    single.reset(slice(None), np.array([0.3]), 0.5 * co.backlash)
    for command in [0.4, 0.9, 0.9, 0.2, -0.3, -1.0, -0.6, 0.0, 0.0, 0.5, 0.1, -0.1]:
        integrate(batch, np.linspace(-command, command, 5), 0.0207, co)
        integrate(single, command, 0.0207, co)
        np.testing.assert_array_equal(single.data[0], batch.data[4])
    assert abs(single.wheel_pos[0] - 0.3) > 0.01


def test_seeded_dynamics_are_deterministic():
    params = load_params().with_effects(on=["sensor_noise"])
    tracks = []
    for seed in (5, 5):
        env = GolfCartVecEnv(PlantDynamics(params, n=8, seed=seed), n=8, seed=seed)
        env.reset()
        obs = [env.step(np.arange(8) % 2)[0] for _ in range(30)]
        tracks.append(np.array(obs))
    np.testing.assert_array_equal(tracks[0], tracks[1])


def test_gymnasium_env_checker_passes():
    check_env(GolfCartEnv(PlantDynamics(load_params(), n=1, seed=0)), skip_render_check=True)


@pytest.mark.parametrize("slots", [64, 1])  # slots grow when the environment has more wheels
def test_vector_env_runs_many_wheels(slots):
    env = GolfCartVecEnv(PlantDynamics(load_params(), n=slots, seed=0), n=64, seed=0)
    start = env.reset()
    ended = np.zeros(64, dtype=bool)
    for _ in range(60):
        obs, cost, terminated, truncated, info = env.step(np.ones(64, dtype=int))
        ended |= terminated
    assert obs.shape == (64, 3) and np.all(np.isfinite(obs))
    # Full command up: every wheel moved up, and those that reached the forbidden set ended there.
    assert np.all(obs[:, 0] > start[:, 0] + 0.05)
    assert np.all((np.abs(obs[ended, 0]) > 0.7) | (np.abs(obs[ended, 1]) > 0.04))


def test_json_round_trip(tmp_path):
    params = load_params().with_effects(on=["cogging"]).with_values(cogging={"amplitude": 1.5})
    path = tmp_path / "p.json"
    params.save(path)
    again = load_params(path)
    assert again.to_dict() == params.to_dict()
    assert again.enabled("cogging") and again.value("cogging", "amplitude") == 1.5
    assert set(again.effects) == set(EFFECTS)


@pytest.mark.parametrize("mutate, expected", [
    (lambda d: d["effects"].update(turbo={"enabled": True}), "unknown effect 'turbo'"),
    (lambda d: d["effects"]["dead_zone"].update(wdth=0.1), "effects.dead_zone.wdth"),
    (lambda d: d["motor"].pop("speed_per_volt"), "motor.speed_per_volt"),
    (lambda d: d["effects"]["backlash"].update(width="wide"), "effects.backlash.width"),
    (lambda d: d["effects"]["latency"].update(steps=1.5), "effects.latency.steps"),
    (lambda d: d["effects"]["saturation"].update(limit=3.0), "effects.saturation.limit"),
    (lambda d: d["effects"]["cogging"].update(enabled="yes"), "effects.cogging.enabled"),
    (lambda d: d.update(format="other"), "format"),
])
def test_bad_parameter_files_name_file_and_key(tmp_path, mutate, expected):
    data = load_params().to_dict()
    mutate(data)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(ParamsError) as error:
        load_params(path)
    assert str(path) in str(error.value) and expected in str(error.value)


def test_malformed_and_missing_files(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text("{not json")
    with pytest.raises(ParamsError, match="not a JSON plant parameter file"):
        load_params(path)
    with pytest.raises(ParamsError, match="no such plant parameter file"):
        load_params(tmp_path / "absent.json")


def test_switching_unknown_effects_is_refused():
    with pytest.raises(ParamsError, match="unknown effect 'slack'"):
        load_params().with_effects(off=["slack"])
    with pytest.raises(ParamsError, match="breakaway"):
        bare(coulomb_friction={"kinetic": 5.0, "breakaway": 1.0})


def test_advance_refuses_bad_input():
    plant = Plant(bare(), seed=0)
    with pytest.raises(ValueError, match="voltage"):
        plant.advance(1.5, 0.02)
    with pytest.raises(ValueError, match="duration_s"):
        plant.advance(0.5, -1.0)


def test_the_previously_shipped_first_format_file_still_loads():
    # tests/data/plant_params_v1.json is the golfcart_params.json shipped before the effects were split.
    old = load_params(Path(__file__).parents[1] / "data" / "plant_params_v1.json")
    assert old.enabled("tyre_windup") and old.enabled("current_limit") and not old.enabled("end_stop")
    assert not old.enabled("thermal_drift")
    assert old.value("tyre_windup", "stiffness") == pytest.approx(369.0690295530171)
    assert old.value("current_limit", "time_constant_s") == pytest.approx(0.2035867030880185)
    plant = Plant(old, seed=0)
    plant.advance(0.8, 0.5)
    assert plant.position_rev > 0.01


def test_a_recalibrated_model_runs_on_with_every_wheels_hidden_state():
    """PlantDynamics.set_params: the motor's values change, the wheels' state and latency buffer stay."""
    from protocol.task import TaskSettings
    from simulator.env import GolfCartVecEnv

    params = load_params().with_effects(off=["sensor_noise"])
    twin_a, twin_b = PlantDynamics(params, n=1, seed=0), PlantDynamics(params, n=1, seed=0)
    env_a, env_b = GolfCartVecEnv(twin_a, 1, TaskSettings(), seed=1), GolfCartVecEnv(twin_b, 1, TaskSettings(), seed=1)
    env_a.reset(starts=np.array([0.3]))
    env_b.reset(starts=np.array([0.3]))
    for _ in range(9):  # ramping the command to -0.8: the wheel is moving
        env_a.step(np.array([0]))
        env_b.step(np.array([0]))
    twin_b.set_params(params.with_values(motor={"speed_per_volt": 1.5 * params.motor["speed_per_volt"]}))
    moves_a, moves_b = [], []
    for _ in range(3):
        moves_a.append(env_a.step(np.array([1]))[0][0, 1])
        moves_b.append(env_b.step(np.array([1]))[0][0, 1])
    assert moves_a[0] < -0.005 and abs(moves_b[0] - moves_a[0]) < 0.5 * abs(moves_a[0])  # on from the same state
    assert abs(moves_b[-1]) > abs(moves_a[-1])  # and the stronger motor then moves the wheel faster
    with pytest.raises(ValueError, match="latency"):
        twin_b.set_params(params.with_effects(off=["latency"]))
