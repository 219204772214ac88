"""``learner.core.lookahead``: acting through the run's own 1-NN model, then Q; learned and validated that way."""

from __future__ import annotations

import numpy as np
import pytest

from learner.core.lookahead import OwnModel, lookahead_actions
from learner.core.loop import train_lanes, validation_starts
from learner.core.settings import NFQSettings
from learner.service.settings import learner_nfq
from protocol.policy import GreedyPolicy
from protocol.task import TaskSettings
from simulator.evaluation import evaluations_of, greedy_episodes
from simulator.plant import PlantDynamics, load_params

TASK = TaskSettings()


def flat_policy() -> GreedyPolicy:
    """A network that cannot tell the actions apart: the same Q everywhere (zero weights)."""
    layers = [(np.zeros((1, 5, 4), np.float32), np.zeros((1, 1, 4), np.float32)),
              (np.zeros((1, 4, 1), np.float32), np.zeros((1, 1, 1), np.float32))]
    return GreedyPolicy(layers, None, ("pos", "vel", "voltage", "pending"))


def model_of(rows: list[tuple[tuple[float, float, float], int, tuple[float, float]]]) -> OwnModel:
    model = OwnModel(TASK)
    model.add(np.array([r[0] for r in rows]), np.array([r[1] for r in rows]), np.array([r[2] for r in rows]))
    return model


def test_the_own_model_answers_a_state_it_has_seen_with_what_followed_it():
    model = model_of([((0.2, 0.0, 0.0), 0, (0.21, 0.01)), ((0.2, 0.0, 0.0), 1, (0.19, -0.01)),
                      ((-0.3, 0.1, 0.5), 1, (-0.28, 0.12))])
    pos, vel = model.step(np.array([[0.2, 0.0, 0.0, 0.1], [-0.3, 0.1, 0.5, 0.6]]), np.array([1, 1]))
    assert pos.tolist() == [0.19, -0.28] and vel.tolist() == [-0.01, 0.12]
    frozen = model.snapshot()
    model.add(np.array([[0.2, 0.0, 0.0]]), np.array([1]), np.array([[0.0, 0.0]]))
    assert frozen.rows == 3 and model.rows == 4
    assert frozen.step(np.array([[0.2, 0.0, 0.0, 0.0]]), np.array([1]))[0].tolist() == [0.19]  # rows added later do not reach it


def test_a_lookahead_chooses_by_the_models_costs_where_the_network_cannot_tell_the_actions_apart():
    """From (0.2, 0, 0) action 1 lands in the goal set (cost 0), action 0 just outside it (a step's cost):
    the flat network's greedy choice is action 0 (ties), the lookahead's action 1."""
    model = model_of([((0.2, 0.0, 0.0), 0, (0.2, 0.0)), ((0.2, 0.0, 0.0), 1, (0.0, 0.0))])
    rows = np.array([[[0.2, 0.0, 0.0, 0.0]]])
    policy = flat_policy()
    assert policy(rows[:, :, policy.columns]).tolist() == [[0]]
    assert lookahead_actions(rows, policy, [model], 1, TASK, "log").tolist() == [[1]]
    assert lookahead_actions(rows, policy, [model], 2, TASK, "log").tolist() == [[1]]


def test_a_sequence_that_enters_the_forbidden_set_costs_the_failure_and_is_not_taken():
    model = model_of([((0.2, 0.0, 0.0), 0, (0.19, 0.0)), ((0.2, 0.0, 0.0), 1, (0.2, 5.0))])  # 5 rev/s: forbidden
    rows = np.array([[[0.2, 0.0, 0.0, 0.0]]])
    assert lookahead_actions(rows, flat_policy(), [model], 2, TASK, "log").tolist() == [[0]]


def test_a_sequence_back_in_a_state_it_passed_is_not_taken_though_it_looks_cheapest():
    """From (-0.2, 0, 0.2, pending 0.3) the model's 0 then 1 comes back to the start (a wheel dithering
    below its breakaway in a deterministic model); the network rates states nearer -0.2 cheaper, so the
    loop is the cheapest sequence (2 steps' cost and the start's Q). Cut out, the cheapest is 1, 1
    (3 steps' cost, the same Q); every other sequence lands at +0.3, which the network rates dearer."""
    model = model_of([((-0.2, 0.0, 0.2), 0, (-0.21, 0.0)), ((-0.21, 0.0, 0.3), 1, (-0.2, 0.0)),
                      ((-0.2, 0.0, 0.2), 1, (0.2, 0.0)), ((-0.21, 0.0, 0.3), 0, (0.3, 0.0))])
    rows = np.array([[[-0.2, 0.0, 0.2, 0.3]]])
    first = np.zeros((1, 5, 4), np.float32)
    first[0, 0, 0] = 4.0                                  # pos -> hidden unit 0
    second = np.zeros((1, 4, 1), np.float32)
    second[0, 0, 0] = 4.0                                 # hidden unit 0 -> Q: the larger pos, the dearer
    policy = GreedyPolicy([(first, np.zeros((1, 1, 4), np.float32)), (second, np.zeros((1, 1, 1), np.float32))],
                          None, ("pos", "vel", "voltage", "pending"))
    q = policy.q_values(np.array([[[-0.2, 0.0, 0.2, 0.3], [0.3, 0.0, 0.2, 0.1]]]))
    assert (q[0, 0] < q[0, 1]).all()
    assert lookahead_actions(rows, policy, [model], 2, TASK, "log").tolist() == [[1]]
    # in the goal a sequence that comes back costs nothing: it is rest, not a loop to avoid (cut out,
    # the cheapest would be 1, 1: out to +0.3 and back)
    resting = model_of([((0.0, 0.0, 0.0), 0, (0.0, 0.0)), ((0.0, 0.0, 0.1), 1, (0.0, 0.0)),
                        ((0.0, 0.0, 0.0), 1, (0.3, 0.0)), ((0.0, 0.0, 0.1), 0, (0.3, 0.0))])
    assert lookahead_actions(np.array([[[0.0, 0.0, 0.0, 0.1]]]), policy, [resting], 2, TASK, "log").tolist() == [[0]]


def test_a_lane_whose_model_has_not_seen_both_actions_acts_greedily():
    one_sided = model_of([((0.2, 0.0, 0.0), 1, (0.0, 0.0))])
    assert not one_sided.ready()
    rows = np.array([[[0.2, 0.0, 0.0, 0.0]]])
    assert lookahead_actions(rows, flat_policy(), [one_sided], 2, TASK, "log").tolist() == [[0]]
    assert lookahead_actions(rows, flat_policy(), [None], 2, TASK, "log").tolist() == [[0]]


def test_a_lookahead_run_returns_the_model_its_network_was_validated_with():
    """Run again from the run's validation starts, the network and model it returns give the figures
    the validation kept: the controller evaluated is the controller chosen."""
    settings = NFQSettings.tuned(episodes=8, population=2, validate_every=4, validate_from=0.0, fit_rows=2000,
                                 max_epochs=20, validation_starts=20, lookahead=2, greedy_members=0)
    plant = PlantDynamics(load_params())
    result = train_lanes([settings], plant, TASK)[0]
    assert result.model is not None and result.validation is not None
    assert 0 < result.model.rows <= result.validation["episode"] * TASK.episode_steps
    played = greedy_episodes([result.layers], plant, TASK, validation_starts(settings, TASK), [settings.input_scale],
                             settings.features, result.chooser(TASK))
    assert evaluations_of(played, 1, TASK)[0].mean_cost == pytest.approx(result.validation["mean_cost"])
    assert train_lanes([settings.replace(lookahead=0)], plant, TASK)[0].model is None


def test_lookahead_settings_out_of_range_and_in_a_learner_process_are_refused():
    with pytest.raises(ValueError, match="lookahead"):
        NFQSettings.tuned(lookahead=7)
    with pytest.raises(ValueError, match="lookahead"):
        NFQSettings.tuned(lookahead=-1)
    with pytest.raises(ValueError, match="lookahead"):
        learner_nfq(["lookahead=2"])
    assert learner_nfq([]).lookahead == 0


def test_a_learner_takes_a_population_of_any_size_and_either_preset_without_the_offline_lookahead():
    """The offline preset's population mixes greedy members with one that looks ahead; a learner
    process runs none that look ahead, so a population of 1 or the paper's preset is not refused."""
    assert learner_nfq(["population=1"]).population == 1 and learner_nfq(["population=1"]).greedy_members == 0
    assert learner_nfq([], "paper").population == learner_nfq([]).population == 4
    with pytest.raises(ValueError, match="population = 0"):
        learner_nfq(["population=0"])


def test_a_greedy_member_learns_as_it_would_without_a_lookahead_and_the_chosen_kind_is_kept():
    """With ``greedy_members`` the first members' runs are those of a run without a lookahead, bit for
    bit (the lanes never couple), and the run's controller acts as its chosen member did."""
    settings = NFQSettings.tuned(episodes=8, population=2, validate_every=4, validate_from=0.0, fit_rows=2000,
                                 max_epochs=20, validation_starts=20, lookahead=2, greedy_members=1)
    plant = PlantDynamics(load_params())
    mixed = train_lanes([settings], plant, TASK)[0]
    alone = train_lanes([settings.replace(lookahead=0, greedy_members=0)], plant, TASK)[0]
    assert [e.cost for e in mixed.log] == [e.cost for e in alone.log]   # member 0's log, acting greedily
    assert (mixed.model is None) == (mixed.validation["member"] == 0)
    played = greedy_episodes([mixed.layers], plant, TASK, validation_starts(settings, TASK), [settings.input_scale],
                             settings.features, mixed.chooser(TASK))
    assert evaluations_of(played, 1, TASK)[0].mean_cost == pytest.approx(mixed.validation["mean_cost"])


def test_greedy_members_without_a_lookahead_or_leaving_none_to_look_ahead_are_refused():
    with pytest.raises(ValueError, match="greedy_members"):
        NFQSettings.tuned(lookahead=0)                           # the preset's greedy members, no lookahead
    with pytest.raises(ValueError, match="greedy_members"):
        NFQSettings.tuned(lookahead=2, population=2, greedy_members=2)
    assert NFQSettings.tuned(lookahead=2, population=2, greedy_members=1).greedy_members == 1


def test_wheels_that_share_a_state_are_looked_ahead_once_and_choose_as_each_would_alone():
    """The roots are de-duplicated before the rollouts: the choices are those of every row on its own."""
    rng = np.random.default_rng(5)
    layers = [(rng.normal(size=(2, 5, 6)).astype(np.float32), rng.normal(size=(2, 1, 6)).astype(np.float32)),
              (rng.normal(size=(2, 6, 1)).astype(np.float32), rng.normal(size=(2, 1, 1)).astype(np.float32))]
    policy = GreedyPolicy(layers, None, ("pos", "vel", "voltage", "pending"))
    seen = rng.uniform(-0.5, 0.5, (200, 3))
    model = model_of([(tuple(s), int(a), tuple(s[:2] + 0.01)) for s, a in zip(seen, rng.integers(0, 2, 200))])
    distinct = np.column_stack([rng.uniform(-0.5, 0.5, (7, 3)), rng.uniform(-0.5, 0.5, 7)])
    rows = distinct[rng.integers(0, 7, (2, 40))]                   # (2 lanes, 40 wheels), 7 states shared
    one_by_one = np.array([[lookahead_actions(rows[lane:lane + 1, j:j + 1].repeat(2, axis=0), policy, [model, model], 3,
                                              TASK, "log")[lane, 0] for j in range(40)] for lane in range(2)])
    assert (lookahead_actions(rows, policy, [model, None], 3, TASK, "log")[0] == one_by_one[0]).all()
    assert (lookahead_actions(rows, policy, [model, model], 3, TASK, "log") == one_by_one).all()
    assert (lookahead_actions(rows, policy, [model, None], 3, TASK, "log")[1] == policy(rows)[1]).all()
