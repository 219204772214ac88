"""The Gymnasium environments over the 1-NN simulator: delay, cost, termination, seeding, vectorisation."""

from __future__ import annotations

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from protocol.task import TaskSettings, cost, is_forbidden, ramp
from simulator.env import GolfCartEnv, GolfCartVecEnv
from simulator.rollout import Episodes, run_episodes

TASK = TaskSettings()


def alternate(t: int) -> int:
    """A policy that keeps the command near zero: it survives the whole episode on the 1-NN."""
    return t % 2


def test_check_env_passes(knn):
    check_env(GolfCartEnv(knn), skip_render_check=True)


def test_reset_is_at_rest_with_zero_command(knn):
    env = GolfCartEnv(knn)
    obs, info = env.reset(seed=1, options={"start": 0.25})
    np.testing.assert_array_equal(obs, [0.25, 0.0, 0.0])
    assert env.observation_space.contains(obs) and "distance" in info
    obs, _ = env.reset(seed=1)
    assert -TASK.start_range <= obs[0] <= TASK.start_range and obs[1] == 0.0 and obs[2] == 0.0


def test_the_action_shows_in_the_voltage_two_steps_later(knn):
    env = GolfCartEnv(knn)
    rng = np.random.default_rng(5)
    observations = [env.reset(seed=0, options={"start": 0.1})[0]]
    actions = []
    for t in range(60):
        actions.append(int(rng.integers(0, 2)) if t % 3 else alternate(t))
        obs, _, terminated, truncated, _ = env.step(actions[-1])
        observations.append(obs)
        if terminated or truncated:
            break
    voltages = np.array([obs[2] for obs in observations])
    assert voltages[1] == 0.0  # the first step still applies the start's zero command
    # obs[t+2].voltage == ramp(obs[t+1].voltage, a[t]): the action at t is applied from step t+1 on
    for t in range(len(voltages) - 2):
        assert voltages[t + 2] == ramp(voltages[t + 1], actions[t]), f"step {t}"
    # and not without the delay
    undelayed = [ramp(voltages[t], actions[t]) for t in range(len(voltages) - 1)]
    assert not np.array_equal(voltages[1:], undelayed)


def test_cost_reward_and_distance_follow_the_state(knn):
    env = GolfCartEnv(knn)
    obs, _ = env.reset(seed=0, options={"start": -0.2})
    rng = np.random.default_rng(2)
    for _ in range(40):
        action = int(rng.integers(0, 2))
        _, expected_distance = knn.query(obs, action)
        obs, reward, terminated, truncated, info = env.step(action)
        assert info["cost"] == cost(obs[0], obs[1], obs[2]) == -reward
        assert info["distance"] == pytest.approx(expected_distance[0])
        assert info["distance"] >= 0.0
        if terminated or truncated:
            break


def test_terminates_on_entering_the_forbidden_set(knn):
    env = GolfCartEnv(knn)
    obs, _ = env.reset(seed=0, options={"start": 0.3})
    for step in range(1, TASK.episode_steps + 1):
        obs, reward, terminated, truncated, info = env.step(1)  # full speed one way: must fail
        if terminated:
            break
        assert not is_forbidden(obs[0], obs[1])
    assert terminated and not truncated and step < TASK.episode_steps
    assert is_forbidden(obs[0], obs[1]) and reward == -TASK.forbidden_cost


def test_truncates_after_the_episode_length(knn):
    env = GolfCartEnv(knn)
    env.reset(seed=0, options={"start": 0.0})
    for t in range(TASK.episode_steps):
        _, _, terminated, truncated, _ = env.step(alternate(t))
        assert not terminated
        assert truncated == (t == TASK.episode_steps - 1)
    with pytest.raises(RuntimeError, match="finished episode"):
        env.step(0)


def test_shorter_episodes_truncate_earlier(knn):
    env = GolfCartEnv(knn, TASK.replace(episode_steps=7))
    env.reset(seed=0, options={"start": 0.0})
    flags = [env.step(alternate(t))[3] for t in range(7)]
    assert flags == [False] * 6 + [True]


def test_stepping_after_termination_raises(knn):
    env = GolfCartEnv(knn)
    env.reset(seed=0, options={"start": 0.3})
    while not env.step(1)[2]:
        pass
    with pytest.raises(RuntimeError, match="reset"):
        env.step(1)
    env.reset(seed=0, options={"start": 0.3})  # and a reset makes it usable again
    env.step(1)


def test_bad_action_and_option_are_refused(knn):
    env = GolfCartEnv(knn)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="action"):
        env.step(2)
    with pytest.raises(ValueError, match="nosuch"):
        env.reset(options={"nosuch": 1})


def trajectory(env: GolfCartEnv, seed: int, steps: int = 80) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    rows = [obs]
    for _ in range(steps):
        obs, _, terminated, truncated, _ = env.step(int(env.action_space.sample()))
        rows.append(obs)
        if terminated or truncated:
            break
    return np.array(rows)


def test_same_seed_same_trajectory(knn):
    first, second = GolfCartEnv(knn), GolfCartEnv(knn)
    first.action_space.seed(11)
    second.action_space.seed(11)
    np.testing.assert_array_equal(trajectory(first, 4), trajectory(second, 4))
    third = GolfCartEnv(knn)
    third.action_space.seed(11)
    assert not np.array_equal(trajectory(third, 5)[0], trajectory(first, 4)[0])  # a new seed, a new start


def test_vec_env_equals_single_envs(knn):
    starts = np.array([-0.4, -0.1, 0.0, 0.2, 0.45])
    rng = np.random.default_rng(9)
    actions = rng.integers(0, 2, (TASK.episode_steps, len(starts)))
    actions[:, 2] = np.arange(TASK.episode_steps) % 2   # one wheel survives to truncation
    actions[:, 4] = 1                                   # one wheel fails early
    vec = GolfCartVecEnv(knn, len(starts))
    vec_obs = [vec.reset(starts=starts)]
    vec_rows = []
    for t in range(TASK.episode_steps):
        was_done = vec.done.copy()
        obs, costs, terminated, truncated, info = vec.step(actions[t])
        vec_obs.append(obs)
        vec_rows.append((costs, terminated, truncated, info["distance"], was_done))
    assert vec.done.all()
    for wheel, start in enumerate(starts):
        env = GolfCartEnv(knn)
        obs, _ = env.reset(options={"start": start})
        np.testing.assert_array_equal(obs, vec_obs[0][wheel])
        for t in range(TASK.episode_steps):
            obs, reward, terminated, truncated, info = env.step(int(actions[t, wheel]))
            costs, vec_terminated, vec_truncated, distance, _ = vec_rows[t]
            np.testing.assert_array_equal(obs, vec_obs[t + 1][wheel], err_msg=f"wheel {wheel} step {t}")
            assert (-reward, terminated, truncated) == (costs[wheel], vec_terminated[wheel], vec_truncated[wheel])
            assert info["distance"] == distance[wheel]
            if terminated or truncated:
                break
        # a finished wheel stays put at no cost
        for later in range(t + 1, TASK.episode_steps):
            np.testing.assert_array_equal(vec_obs[later + 1][wheel], obs)
            assert vec_rows[later][0][wheel] == 0.0 and vec_rows[later][4][wheel]
    assert vec_rows[-1][2][2], "the alternating wheel should have been truncated"


def test_target_shifts_what_the_dynamics_sees(knn):
    task = TASK.replace(target=0.2)
    env = GolfCartEnv(knn, task)
    obs, _ = env.reset(seed=0, options={"start": 0.1})
    _, distance = knn.query([0.3, 0.0, 0.0], 0)  # the absolute position is error + target
    (next_abs,), _ = knn.query([0.3, 0.0, 0.0], 0)
    obs, _, _, _, info = env.step(0)
    assert info["distance"] == pytest.approx(distance[0])
    assert obs[0] == pytest.approx(next_abs[0] - 0.2) and obs[1] == next_abs[1]


def test_vec_env_needs_a_wheel(knn):
    with pytest.raises(ValueError, match="n >= 1"):
        GolfCartVecEnv(knn, 0)


def test_run_episodes_records_what_the_env_did(knn):
    starts = np.array([0.3, 0.0])
    env = GolfCartVecEnv(knn, 2)
    played = run_episodes(env, lambda states, t: np.array([1, t % 2]), starts)
    length = played.length
    assert length[1] == TASK.episode_steps and length[0] < TASK.episode_steps
    assert played.terminal[length[0] - 1, 0] and not played.terminal[:, 1].any()
    np.testing.assert_array_equal(played.states[0, :, 0], starts)
    # each step starts where the last one ended
    np.testing.assert_array_equal(played.states[1:length[0], 0], played.next_states[:length[0] - 1, 0])
    live_costs = played.costs[played.live[:, 0], 0]
    assert played.total_cost[0] == pytest.approx(live_costs.sum()) and live_costs[-1] == TASK.forbidden_cost
    assert played.max_distance.shape == (2,) and (played.max_distance >= 0).all()


def test_success_and_steps_to_goal_measures():
    steps, wheels = 5, 3
    next_states = np.zeros((steps, wheels, 3))
    next_states[:, :, 0] = 0.3                      # outside the goal ...
    next_states[2:, 0, 0] = 0.0                     # wheel 0 in the goal from its 3rd step on
    next_states[[1, 4], 1, 0] = 0.0                 # wheel 1 leaves the goal again before the end
    live = np.ones((steps, wheels), dtype=bool)
    live[3:, 2] = False                             # wheel 2 ended early ...
    next_states[:, 2, 0] = 0.0                      # ... though always in the goal
    episodes = Episodes(states=np.zeros_like(next_states), pending=np.zeros((steps, wheels)), actions=np.zeros((steps, wheels), int),
                        costs=np.zeros((steps, wheels)), next_states=next_states,
                        terminal=np.zeros((steps, wheels), bool), live=live, max_distance=np.zeros(wheels))
    np.testing.assert_array_equal(episodes.success(steps, TASK), [True, True, False])
    np.testing.assert_array_equal(episodes.steps_to_goal(steps, TASK), [3.0, 5.0, np.nan])


def test_vec_env_refuses_actions_outside_zero_one(knn):
    env = GolfCartVecEnv(knn, 3)
    env.reset(starts=np.zeros(3))
    with pytest.raises(ValueError, match="action"):
        env.step(np.array([0, 2, 1]))
