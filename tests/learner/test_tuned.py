"""The tuned preset's pieces: the pending command as a feature, 4-wide rows, explore runs, presets, files."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deploy import cli
from learner.core.loop import train
from learner.core.nfq import NFQ
from learner.core.schedules import exploration_draws
from learner.core.settings import NFQSettings
from protocol.policy import FEATURES
from protocol.policy_file import read_policy, save_policy
from protocol.task import TaskSettings, ramp
from simulator.evaluation import evaluate, fixed_starts

torch.set_num_threads(1)
TASK = TaskSettings()
PENDING = {"features": FEATURES, "input_scale": (1.0, 1.0, 1.0, 1.0)}


def rows(n: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random 4-wide (pos, vel, voltage, pending) transitions."""
    rng = np.random.default_rng(seed)
    voltage = np.round(rng.uniform(-1, 1, n), 1)
    actions = rng.integers(0, 2, n)
    states = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.03, 0.03, n), voltage, ramp(voltage, actions)])
    next_states = states.copy()
    next_states[:, 2], next_states[:, 3] = states[:, 3], ramp(states[:, 3], rng.integers(0, 2, n))
    return states, actions, np.full(n, 0.001), next_states, np.zeros(n, bool)


def test_a_three_feature_learner_takes_four_wide_rows_as_the_wire_sends_them():
    wide, narrow = NFQ([NFQSettings(seed=1)]), NFQ([NFQSettings(seed=1)])
    states, actions, costs, next_states, terminal = rows(50, 0)
    wide.add_transitions(0, states, actions, costs, next_states, terminal)
    narrow.add_transitions(0, states[:, :3], actions, costs, next_states[:, :3], terminal)
    for a, b in zip(wide.patterns.view(), narrow.patterns.view()):
        assert torch.equal(a, b)


def test_a_pending_learner_keeps_the_pending_command_and_refuses_three_wide_rows():
    learner = NFQ([NFQSettings(seed=2, **PENDING)])
    states, actions, costs, next_states, terminal = rows(40, 1)
    learner.add_transitions(0, states, actions, costs, next_states, terminal)
    inputs, nxt, *_ = learner.patterns.view()
    assert inputs.shape[1] == 5 and nxt.shape[1] == 4
    np.testing.assert_allclose(inputs[0, 3, :40].numpy(), states[:, 3], rtol=1e-6)
    with pytest.raises(ValueError, match="pending"):
        learner.add_transitions(0, states[:, :3], actions, costs, next_states[:, :3], terminal)
    hints = inputs[0, :, 40:learner.patterns.rows[0]].numpy()
    assert hints.shape[1] >= 1 and np.allclose(np.abs(hints[3] - hints[2]), 0.1, atol=1e-6)  # one ramp step apart
    policy = learner.policy()
    assert policy.features == FEATURES and policy(states[None, :5]).shape == (1, 5)


def test_settings_check_scale_and_layer_widths():
    with pytest.raises(ValueError, match="input_scale.*pending"):
        NFQSettings(features=FEATURES)
    with pytest.raises(ValueError, match="hidden"):
        NFQSettings(hidden=(33, 4))
    with pytest.raises(ValueError, match="features"):
        NFQSettings(features=("pos", "speed", "voltage"))
    wide = NFQSettings(hidden=(12, 6), **PENDING)
    assert wide.sizes == (5, 12, 6, 1) and wide.parameter_count == 5 * 12 + 12 + 12 * 6 + 6 + 6 + 1


def test_presets():
    assert NFQSettings.paper() == NFQSettings()
    tuned = NFQSettings.tuned(seed=3)
    assert "pending" in tuned.features and tuned.seed == 3
    assert NFQSettings.preset("tuned") == NFQSettings.tuned()
    with pytest.raises(ValueError, match="unknown preset 'best'"):
        NFQSettings.preset("best")


def test_explore_runs_repeat_one_action_and_keep_the_exploring_share():
    plain = exploration_draws(np.random.default_rng(5), 250, 0.3)
    rng = np.random.default_rng(5)
    np.testing.assert_array_equal(plain[0], rng.random(250) < 0.3)       # run 1 is plain epsilon-greedy
    np.testing.assert_array_equal(plain[1], rng.integers(0, 2, 250))
    explore, actions = exploration_draws(np.random.default_rng(6), 20_000, 0.2, run=8)
    assert 0.15 < explore.mean() < 0.25
    changes = np.flatnonzero(np.diff(explore.astype(int)) == 1) + 1     # run starts
    lengths = [np.argmin(explore[s:]) if not explore[s:].all() else len(explore) - s for s in changes[:200]]
    assert max(lengths) >= 8 and np.mean(lengths) > 3.0
    first = changes[0]
    assert (actions[first:first + lengths[0]] == actions[first]).all()
    assert not exploration_draws(np.random.default_rng(0), 100, 0.0, run=8)[0].any()


def test_a_pending_policy_trains_saves_and_evaluates_the_same(knn, tmp_path):
    settings = NFQSettings.tuned(episodes=3, seed=4)
    result = train(settings, knn)
    path = tmp_path / "policy.json"
    save_policy(path, result.layers, settings.input_scale, features=settings.features)
    saved = read_policy(path)
    assert saved.features == settings.features
    starts = fixed_starts(10)
    np.testing.assert_equal(  # NaN == NaN
        evaluate([saved.weights], knn, starts=starts, scales=[saved.input_scale], features=saved.features)[0].as_dict(),
        evaluate([result.layers], knn, starts=starts, scales=[settings.input_scale], features=settings.features)[0].as_dict())


@pytest.mark.parametrize("argv, message", [
    (["train", "--preset", "best"], "--preset"),
    (["train", "--faithful", "--preset", "tuned"], "--faithful"),
    (["reference", "nosuch"], "controller"),
    (["reference", "oracle", "--beam", "0"], "--beam"),
])
def test_bad_options_name_the_option_and_exit_2(argv, message, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    assert exit_.value.code == 2
    err = capsys.readouterr().err
    assert message in err and "Traceback" not in err


def test_recorded_rows_get_the_pending_command_the_recording_implies(real_transitions):
    from simulator.rollout import recorded_rows
    states, next_states = recorded_rows(real_transitions)
    assert states.shape == next_states.shape == (len(real_transitions), 4)
    same_episode = np.flatnonzero((real_transitions.episode[1:] == real_transitions.episode[:-1])
                                  & (real_transitions.session[1:] == real_transitions.session[:-1])
                                  & (real_transitions.step[1:] == real_transitions.step[:-1] + 1))
    # the next state's pending command is the one the following row records as pending
    agree = np.isclose(next_states[same_episode, 3], states[same_episode + 1, 3], atol=1e-9)
    assert agree.mean() > 0.999
