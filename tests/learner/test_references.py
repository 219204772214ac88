"""The references NFQ is measured against: the 1-NN oracle, the plant's planner, classical controllers."""

from __future__ import annotations

import numpy as np
import pytest

from learner.references.controllers import PID, SEARCH_SPACES, BangBang, ramp_toward, tune
from learner.references.oracle import KnnOracle, voltage_grid
from learner.references.plant_planner import PlantPlanner, copy_slots
from protocol.task import TaskSettings, ramp
from simulator.env import GolfCartVecEnv
from simulator.evaluation import controller_episodes, evaluate_controller, fixed_starts
from simulator.noise import WheelNoise

SHORT = TaskSettings(episode_steps=40)


@pytest.fixture(scope="module")
def small_knn(data_dir):
    """The 1-NN model over one session (the DP over all eight takes ~40 s, a benchmark's job)."""
    from simulator.knn import KnnDynamics
    return KnnDynamics.from_files(data_dir / "session_20210506_195602.npz")


@pytest.fixture(scope="module")
def oracle(small_knn):
    return KnnOracle(small_knn, SHORT)


@pytest.fixture(scope="module")
def plant_params():
    from simulator.plant import load_params
    return load_params()


class RandomController:
    def __init__(self, seed: int):
        self.rng = np.random.default_rng(seed)

    def reset(self, n: int) -> None:
        pass

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.rng.integers(0, 2, len(states))


def test_voltage_grid_is_what_the_ramp_makes():
    grid = voltage_grid(TaskSettings())
    assert len(grid) == 21 and grid[0] == -1.0 and grid[-1] == 1.0 and 0.0 in grid
    for value in grid:
        assert float(ramp(value, 1)) in grid and float(ramp(value, 0)) in grid


def test_the_oracle_reaches_what_its_tables_promise(oracle, small_knn):
    starts = fixed_starts(12, seed=3, task=SHORT)
    promised = oracle.steps_to_goal(starts)
    played = controller_episodes(oracle, small_knn, SHORT, starts)
    reached = played.steps_to_goal(SHORT.episode_steps, SHORT)
    np.testing.assert_array_equal(np.isnan(reached), np.isnan(promised))
    np.testing.assert_array_equal(reached[~np.isnan(reached)], promised[~np.isnan(promised)])
    assert np.isfinite(promised).any()


def test_no_random_action_sequence_beats_the_oracle(oracle, small_knn):
    starts = fixed_starts(10, seed=4, task=SHORT)
    best = oracle.steps_to_goal(starts)
    for seed in range(30):
        played = controller_episodes(RandomController(seed), small_knn, SHORT, starts)
        steps = played.steps_to_goal(SHORT.episode_steps, SHORT)
        solved = ~np.isnan(steps)
        assert not (solved & np.isnan(best)).any(), "a random sequence solved a start the oracle calls unsolvable"
        assert (steps[solved] >= best[solved]).all()


def test_the_oracle_refuses_states_it_never_met(oracle):
    oracle.reset(1)
    oracle.act(np.array([[0.2, 0.0, 0.0, 0.0]]))  # step 0: any start
    with pytest.raises(ValueError, match="not a recorded next state"):
        oracle.act(np.array([[0.123456789, 0.0, 0.1, 0.2]]))


def test_a_copied_plant_wheel_moves_exactly_as_its_original(plant_params):
    from simulator.plant import PlantDynamics
    params = plant_params.with_effects(off=["sensor_noise"])
    plant = PlantDynamics(params, n=3)
    plant.reset(np.arange(3), np.array([0.3, -0.2, 0.0]), WheelNoise(0, 3))
    rng = np.random.default_rng(1)
    states = np.array([[0.3, 0.0, 0.0], [-0.2, 0.0, 0.0], [0.0, 0.0, 0.0]])
    for _ in range(15):  # wind the first wheel up: moving, warm, twisted tyres
        commands = rng.choice([-0.6, 0.6], 3)
        result = plant.step(np.column_stack([states[:, 0], states[:, 1], commands]), np.zeros(3, int), np.arange(3))
        states[:, 0], states[:, 1] = result.next_pos, result.next_vel
    copy_slots(plant, np.array([0]), np.array([2]))
    states[2] = states[0]
    for command in (0.7, 0.7, -0.3, 0.0, -0.8, 0.2):
        result = plant.step(np.column_stack([states[:, 0], states[:, 1], np.full(3, command)]), np.zeros(3, int),
                            np.arange(3))
        states[:, 0], states[:, 1] = result.next_pos, result.next_vel
        assert result.next_pos[2] == result.next_pos[0] and result.next_pos[1] != result.next_pos[0]


def test_the_plant_planner_plays_its_plans_on_the_noisy_plant(plant_params):
    from simulator.plant import PlantDynamics
    starts = fixed_starts(6, seed=5, task=SHORT)
    planner = PlantPlanner(plant_params, SHORT, beam=8)
    result = evaluate_controller(planner, PlantDynamics(plant_params), SHORT, starts)
    solved = np.isfinite(planner.planned_steps)
    assert solved.sum() >= 4
    assert result.success_rate == pytest.approx(solved.mean())
    assert result.mean_steps_to_goal == pytest.approx(np.mean(planner.planned_steps[solved]), abs=0.5)


def test_controllers_ramp_the_pending_command_toward_their_wish():
    np.testing.assert_array_equal(ramp_toward(np.array([0.5, -0.5, 0.2]), np.array([0.2, 0.0, 0.2])), [1, 0, 0])
    # far to the right at rest: both want a negative command; inside the hold zone bang-bang wants 0
    states = np.array([[0.4, 0.0, 0.0, 0.0], [0.01, 0.0, -0.2, -0.1]])
    np.testing.assert_array_equal(BangBang().act(states), [0, 1])
    pid = PID(kp=2.0, ki=0.0, kd=10.0)
    pid.reset(2)
    np.testing.assert_array_equal(pid.act(states), [0, 1])


def test_tuning_keeps_gains_in_bounds_and_beats_the_defaults(plant_params):
    from simulator.plant import PlantDynamics
    task = TaskSettings(episode_steps=80)
    gains, score = tune("bang_bang", PlantDynamics(plant_params), task, rounds=2, candidates=12, starts=12)
    for name, (low, high, _) in SEARCH_SPACES["bang_bang"].items():
        assert low <= gains[name] <= high
    default = evaluate_controller(BangBang(), PlantDynamics(plant_params), task, fixed_starts(12, seed=1, task=task))
    assert score["success_rate"] >= default.success_rate


def test_a_controller_runs_every_wheel_of_an_environment(small_knn):
    env = GolfCartVecEnv(small_knn, 5, SHORT)
    env.reset(starts=np.linspace(-0.4, 0.4, 5))
    pid = PID()
    pid.reset(5)
    actions = pid.act(np.column_stack([env.state, env.pending]))
    assert actions.shape == (5,) and set(actions) <= {0, 1}
