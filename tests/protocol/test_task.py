"""The task contract: goal and forbidden edges, the cost, the ramp, and TaskSettings."""

from __future__ import annotations

import numpy as np
import pytest

from protocol.task import ACTION_DOWN, ACTION_UP, TaskSettings, action_delta, cost, is_forbidden, is_goal, ramp

TASK = TaskSettings()
STEP = TASK.step_cost
AWAY = TASK.step_cost * TASK.away_factor
BELOW = 1 - 1e-9  # factors that put a value just inside / just outside a strict bound
ABOVE = 1 + 1e-9


def test_defaults_are_the_papers_task():
    assert (TASK.goal_pos, TASK.goal_vel, TASK.forbidden_pos, TASK.forbidden_vel) == (0.05, 0.01, 0.7, 0.04)
    assert (TASK.step_cost, TASK.away_factor, TASK.forbidden_cost, TASK.episode_steps) == (0.001, 2.0, 1.0, 250)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_goal_edges_are_strict(sign):
    assert is_goal(sign * 0.05 * BELOW, 0.0)
    assert not is_goal(sign * 0.05, 0.0)
    assert is_goal(0.0, sign * 0.01 * BELOW)
    assert not is_goal(0.0, sign * 0.01)
    assert not is_goal(sign * 0.05 * ABOVE, sign * 0.01 * ABOVE)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_forbidden_edges_are_strict(sign):
    assert not is_forbidden(sign * 0.7, 0.0)
    assert is_forbidden(sign * 0.7 * ABOVE, 0.0)
    assert not is_forbidden(0.0, sign * 0.04)
    assert is_forbidden(0.0, sign * 0.04 * ABOVE)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_cost_at_each_edge(sign):
    # exactly on the goal bound is outside the goal; exactly on the forbidden bound is allowed
    assert cost(sign * 0.05, 0.0, 0.0) == STEP
    assert cost(sign * 0.05 * BELOW, 0.0, 0.0) == 0.0
    assert cost(0.0, sign * 0.01, 0.0) == STEP
    assert cost(sign * 0.7, 0.0, -sign * 0.5) == STEP
    assert cost(sign * 0.7 * ABOVE, 0.0, 0.0) == TASK.forbidden_cost
    assert cost(0.3, sign * 0.04, 0.0) == STEP
    assert cost(0.3, sign * 0.04 * ABOVE, 0.0) == TASK.forbidden_cost


def test_forbidden_beats_goal():
    # with the target near the edge an error inside the goal band can be an absolute position beyond 0.7
    task = TASK.replace(target=0.68)
    assert is_goal(0.04, 0.0, task) and is_forbidden(0.04, 0.0, task)
    assert cost(0.04, 0.0, 0.0, task) == task.forbidden_cost
    # and a goal state with a forbidden velocity cannot exist for the defaults; the velocity rule still wins
    assert cost(0.0, 0.05, 0.0) == TASK.forbidden_cost


@pytest.mark.parametrize("pos, voltage, expected", [
    (0.2, 0.3, AWAY), (-0.2, -0.3, AWAY),          # same sign: driving away from the target
    (0.2, -0.3, STEP), (-0.2, 0.3, STEP),          # towards the target
    (0.2, 0.0, STEP), (-0.2, 0.0, STEP),           # zero voltage is not 'away'
])
def test_step_cost_doubles_when_driving_away(pos, voltage, expected):
    assert cost(pos, 0.02, voltage) == pytest.approx(expected, abs=0)


def test_zero_error_outside_goal_is_never_away():
    # pos exactly 0 but too fast for the goal: neither sign, so the plain step cost
    assert cost(0.0, 0.02, 0.5) == STEP
    assert cost(0.0, -0.02, -0.5) == STEP


def test_cost_after_ramping_back_to_zero_is_not_doubled():
    voltage = ramp(ramp(0.0, ACTION_UP), ACTION_DOWN)
    assert voltage == 0.0 and not np.signbit(voltage)
    assert cost(0.3, 0.02, voltage) == STEP


def test_cost_is_vectorised():
    pos = np.array([0.0, 0.2, 0.2, 0.8])
    vel = np.array([0.0, 0.02, 0.02, 0.0])
    voltage = np.array([0.5, 0.1, -0.1, 0.0])
    np.testing.assert_array_equal(cost(pos, vel, voltage), [0.0, AWAY, STEP, TASK.forbidden_cost])


def test_target_makes_pos_the_error_and_forbidden_absolute():
    task = TASK.replace(target=0.3)
    # the goal is judged on the error: error 0 is the goal whatever the target
    assert is_goal(0.0, 0.0, task) and cost(0.0, 0.0, 0.0, task) == 0.0
    # the forbidden set is judged on the absolute position error + target
    assert is_forbidden(0.45, 0.0, task) and not is_forbidden(0.45, 0.0)
    assert not is_forbidden(-0.45, 0.0, task) and not is_forbidden(-0.95, 0.0, task)
    assert is_forbidden(-1.0 - 1e-9, 0.0, task)
    # 'away' follows the error's sign, not the absolute position's
    assert cost(-0.1, 0.02, -0.2, task) == AWAY   # absolute 0.2, but the error is negative
    assert cost(-0.1, 0.02, 0.2, task) == STEP


def test_ramp_steps_clips_and_snaps():
    assert ramp(0.0, ACTION_UP) == pytest.approx(TASK.voltage_step)
    assert ramp(0.0, ACTION_DOWN) == pytest.approx(-TASK.voltage_step)
    assert ramp(TASK.max_voltage, ACTION_UP) == TASK.max_voltage
    assert ramp(-TASK.max_voltage, ACTION_DOWN) == -TASK.max_voltage
    voltage = 0.0
    for _ in range(3):
        voltage = ramp(voltage, ACTION_UP)
    assert voltage == 0.3  # the double nearest 0.3, not 0.30000000000000004
    for _ in range(30):
        voltage = ramp(voltage, ACTION_UP)
    assert voltage == TASK.max_voltage


@pytest.mark.parametrize("action", [ACTION_DOWN, ACTION_UP])
def test_ramp_lands_exactly_on_the_decimal_grid(action):
    grid = np.round(np.arange(-10, 11) * TASK.voltage_step, 1)
    ramped = ramp(grid, action)
    np.testing.assert_array_equal(ramped, np.round(ramped, 1))
    assert not np.signbit(ramped[ramped == 0]).any()


def test_ramp_is_vectorised_and_respects_settings():
    np.testing.assert_allclose(ramp(np.array([0.0, 0.5, -1.0]), np.array([1, 0, 0])), [0.1, 0.4, -1.0])
    coarse = TASK.replace(voltage_step=0.25, max_voltage=0.5)
    assert ramp(0.25, ACTION_UP, coarse) == 0.5
    assert ramp(0.5, ACTION_UP, coarse) == 0.5
    np.testing.assert_allclose(action_delta([0, 1], coarse), [-0.25, 0.25])


def test_replace_changes_a_copy():
    changed = TASK.replace(goal_pos=0.1)
    assert changed.goal_pos == 0.1 and TASK.goal_pos == 0.05


def test_replace_rejects_unknown_fields():
    with pytest.raises(ValueError, match="nosuchfield"):
        TASK.replace(nosuchfield=1)
    with pytest.raises(ValueError, match="goal_pos"):  # the message lists the known fields
        TASK.replace(goalpos=0.1)


@pytest.mark.parametrize("changes, field", [
    ({"goal_pos": 0.0}, "goal_pos"), ({"forbidden_vel": -0.1}, "forbidden_vel"),
    ({"episode_steps": 0}, "episode_steps"), ({"goal_pos": 0.8}, "goal set"),
])
def test_invalid_settings_are_refused(changes, field):
    with pytest.raises(ValueError, match=field):
        TaskSettings(**changes)


def test_single_wheel_forms_equal_the_array_forms():
    from protocol.task import classify, classify_one, ramp_one
    rng = np.random.default_rng(5)
    grid = np.round(np.arange(-10, 11) * 0.1, 12)
    voltages = np.concatenate([grid, rng.uniform(-1.2, 1.2, 50), [1.0, -1.0, 0.95, -0.05]])
    for task in (TASK, TASK.replace(voltage_step=0.25, max_voltage=0.5)):
        for voltage in voltages:
            for action in (ACTION_DOWN, ACTION_UP):
                expected = ramp(voltage, action, task)
                got = ramp_one(float(voltage), action, task)
                assert got == expected and np.signbit(got) == np.signbit(expected), (voltage, action)
    edges = [0.0, 0.05, -0.05, 0.7, -0.7, 0.01, -0.01, 0.04, -0.04]
    pos = np.concatenate([edges, rng.uniform(-0.8, 0.8, 200)])
    vel = np.concatenate([edges[::-1], rng.uniform(-0.05, 0.05, 200)])
    volt = np.concatenate([np.zeros(len(edges)), rng.choice(grid, 200)])
    for task in (TASK, TASK.replace(target=0.3)):
        costs, forbidden, goal = classify(pos, vel, volt, task)
        for i in range(len(pos)):
            assert classify_one(float(pos[i]), float(vel[i]), float(volt[i]), task) == (costs[i], forbidden[i], goal[i])
