"""NFQ: settings, pattern sets and targets, reproducible seeded runs, and a short run that learns."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from learner.core.fit import StackedMLP
from learner.core.loop import train, train_lanes
from learner.core.network import ARCHITECTURES, init_weights
from learner.core.nfq import NFQ, compute_targets
from learner.core.patterns import PatternSet
from learner.core.schedules import epsilon
from learner.core.settings import VALUE_TRANSFORMS, NFQSettings, from_network, to_network
from protocol.policy import q_values_numpy
from protocol.task import TaskSettings
from simulator.env import GolfCartVecEnv
from simulator.evaluation import evaluate, fixed_starts, greedy_episodes
from simulator.rollout import run_episodes

torch.set_num_threads(1)
TASK = TaskSettings()
TIMING_FIELDS = ("act_s", "fit_s")


def comparable_log(result) -> list[dict]:
    """The per-episode log without its wall-clock fields."""
    return [{k: v for k, v in dataclasses.asdict(entry).items() if k not in TIMING_FIELDS} for entry in result.log]


# --- settings -------------------------------------------------------------------------------------

@pytest.mark.parametrize("field, value, choices", [
    ("exploration", "sometimes", "linear"), ("starts", "anywhere", "curriculum_exponential"),
    ("parameters", 50, "39, 61, 91, 121, 171"), ("value_transform", "cube", "identity, sqrt, log"),
])
def test_unknown_setting_values_name_the_choices(field, value, choices):
    with pytest.raises(ValueError, match=str(value)) as error:
        NFQSettings(**{field: value})
    assert choices in str(error.value)


@pytest.mark.parametrize("changes", [{"episodes": 0}, {"max_epochs": 0}, {"reset_every": -1},
                                     {"hint_percent": 100}, {"gamma": 0.0}, {"gamma": 1.5}])
def test_out_of_range_settings_are_refused(changes):
    with pytest.raises(ValueError, match=next(iter(changes))):
        NFQSettings(**changes)


def test_replace_rejects_unknown_fields_and_keeps_the_original():
    settings = NFQSettings()
    with pytest.raises(ValueError, match="unknown=?.*known: .*episodes"):
        settings.replace(unknown=1)
    changed = settings.replace(episodes=7)
    assert changed.episodes == 7 and settings.episodes == 300
    with pytest.raises(ValueError, match="exploration"):
        settings.replace(exploration="bogus")  # replace validates like the constructor


def test_faithful_runs_fixed_epochs():
    faithful = NFQSettings.faithful(episodes=5)
    assert faithful.tolerance == 0.0 and faithful.min_epochs == 0 and faithful.episodes == 5


# --- pattern set and targets ----------------------------------------------------------------------

def test_pattern_set_grows_and_keeps_its_rows():
    patterns = PatternSet(lanes=2, capacity=4)
    rng = np.random.default_rng(0)
    first = rng.uniform(-1, 1, (3, 4))
    patterns.append(0, first, rng.uniform(-1, 1, (3, 3)), np.full(3, 0.001), np.ones(3))
    second = rng.uniform(-1, 1, (5, 4))
    patterns.append(0, second, rng.uniform(-1, 1, (5, 3)), np.full(5, 0.002), np.zeros(5))
    patterns.append(1, first[:2], np.zeros((2, 3)), np.zeros(2), np.zeros(2), hint=True)
    assert patterns.capacity >= 8
    inputs, _, costs, bootstrap, weight = patterns.view()
    assert inputs.shape == (2, 4, 8)
    np.testing.assert_allclose(inputs[0, :, :3].numpy(), first.T, rtol=1e-6)
    np.testing.assert_allclose(inputs[0, :, 3:].numpy(), second.T, rtol=1e-6)
    np.testing.assert_allclose(costs[0].numpy(), [0.001] * 3 + [0.002] * 5, rtol=1e-6)
    np.testing.assert_array_equal(bootstrap[0].numpy(), [1] * 3 + [0] * 5)
    # each lane's rows weigh 1/rows, its padding 0
    np.testing.assert_allclose(weight.numpy(), [[1 / 8] * 8, [1 / 2] * 2 + [0] * 6], rtol=1e-6)
    assert list(patterns.transitions) == [8, 0] and list(patterns.hints) == [0, 2]


def test_pattern_set_merges_repeated_rows_into_counts():
    rng = np.random.default_rng(3)
    inputs, next_states = rng.uniform(-1, 1, (4, 4)), rng.uniform(-1, 1, (4, 3))
    costs, bootstrap = np.full(4, 0.001), np.ones(4)
    merged, full = PatternSet(lanes=1, capacity=2), PatternSet(lanes=1, capacity=2)
    order = [0, 1, 0, 2, 0, 1, 3]
    merged.append(0, inputs[order], next_states[order], costs[order], bootstrap[order])
    # the same input with another next state (another pending command) is a distinct row
    other = next_states[[1]] + 0.25
    merged.append(0, inputs[[1]], other, costs[[1]], bootstrap[[1]])
    for index in order:
        full.append(0, inputs[[index]], next_states[[index]], costs[[index]], bootstrap[[index]])
    full.append(0, inputs[[1]], other, costs[[1]], bootstrap[[1]])
    assert merged.rows[0] == 5 and full.rows[0] == 5 and merged.transitions[0] == 8
    x, nxt, _, _, weight = merged.view()
    np.testing.assert_allclose(weight[0].numpy(), [3 / 8, 2 / 8, 1 / 8, 1 / 8, 1 / 8], rtol=1e-6)
    np.testing.assert_allclose(nxt[0, :, 4].numpy(), other[0], rtol=1e-6)
    # the weighted loss over distinct rows equals the plain mean over every transition
    net = StackedMLP(init_weights(ARCHITECTURES[61], np.random.default_rng(4), lanes=1))
    target = torch.rand(1, 5)
    loss, grad = net.loss_and_gradients(x, target, weight)
    rows = torch.as_tensor([0, 1, 0, 2, 0, 1, 3, 4])
    expanded_loss, expanded_grad = net.loss_and_gradients(x[..., rows], target[:, rows], torch.full((1, 8), 1 / 8))
    torch.testing.assert_close(loss, expanded_loss)
    torch.testing.assert_close(grad, expanded_grad)


def test_pattern_set_weighs_sources_and_evicts_the_least_recently_seen():
    rng = np.random.default_rng(5)
    rows = [(rng.uniform(-1, 1, (1, 4)), rng.uniform(-1, 1, (1, 3))) for _ in range(4)]
    patterns = PatternSet(lanes=1, capacity=2)

    def add(index: int, source: int) -> None:
        inputs, next_states = rows[index]
        patterns.append(0, inputs, next_states, np.full(1, 0.001), np.ones(1), source=source)

    add(0, 1), add(1, 1), add(0, 2), add(2, 1), add(0, 1)   # row 0 of source 1 seen twice, last of all
    assert patterns.rows[0] == 4                            # the same row from another source is its own
    _, _, _, _, plain = patterns.view()
    np.testing.assert_allclose(plain[0].numpy(), [2 / 5, 1 / 5, 1 / 5, 1 / 5], rtol=1e-6)
    _, _, _, _, weighted = patterns.view(torch.tensor([1.0, 1.0, 0.5]))
    np.testing.assert_allclose(weighted[0].numpy(), np.array([2, 1, 0.5, 1]) / 4.5, rtol=1e-6)
    # keep two rows of source 1: the least recently seen (row 1) goes; source 2 is untouched
    assert patterns.evict(0, torch.tensor([1]), keep=2) == 1
    assert patterns.rows[0] == 3 and patterns.source_rows(0, torch.tensor([1])) == 2
    inputs, _, _, _, weight = patterns.view()
    np.testing.assert_allclose(inputs[0, :, 0].numpy(), rows[0][0][0], rtol=1e-6)
    np.testing.assert_allclose(inputs[0, :, 2].numpy(), rows[2][0][0], rtol=1e-6)
    add(2, 1)                                               # a kept row still merges
    add(1, 1)                                               # an evicted one comes back as new
    assert patterns.rows[0] == 4
    np.testing.assert_allclose(patterns.view()[4][0].numpy(), np.array([2, 1, 2, 1]) / 6, rtol=1e-6)


def test_targets_bootstrap_on_the_best_next_action():
    layers = init_weights(ARCHITECTURES[61], np.random.default_rng(1), lanes=2)
    net = StackedMLP(layers)
    rng = np.random.default_rng(2)
    next_states = torch.tensor(rng.uniform(-0.5, 0.5, (2, 3, 6)), dtype=torch.float32)
    costs = torch.full((2, 6), 0.001)
    bootstrap = torch.tensor([[1, 1, 1, 0, 0, 1]] * 2, dtype=torch.float32)
    gamma = torch.tensor([1.0, 0.5])
    targets = compute_targets(net, next_states, costs, bootstrap, gamma)
    q = [net.forward(torch.cat([next_states, torch.full((2, 1, 6), float(a))], dim=1)) for a in (0, 1)]
    expected = costs + gamma[:, None] * torch.minimum(q[0], q[1]) * bootstrap
    torch.testing.assert_close(targets, expected)
    torch.testing.assert_close(targets[:, 3:5], costs[:, 3:5])  # terminal (and hint) rows: just the cost


def test_a_finished_episode_caps_its_rows_targets_by_the_cost_it_went_on_to_pay():
    rng = np.random.default_rng(6)
    states = rng.uniform(-0.3, 0.3, (5, 4))
    next_states = np.concatenate([states[1:], rng.uniform(-0.3, 0.3, (1, 4))])
    costs, terminal = np.array([0.001, 0.002, 0.001, 0.0, 1.0]), np.array([0, 0, 0, 0, 1], bool)
    learner = NFQ([NFQSettings.tuned(return_bound=True, hint_percent=0.0, goal_margin=0.0)])  # random rows: the task's goal
    learner.add_transitions(0, states, np.array([1, 0, 1, 1, 0]), costs, next_states, terminal, finished=True)
    # each row's bound is the cost paid from it to the episode's end (gamma 1)
    np.testing.assert_allclose(learner.patterns.bound[0, :5].numpy(), [1.004, 1.003, 1.001, 1.0, 1.0], rtol=1e-6)
    # row 3 again, as the last of an episode that ended in the goal: a repeated row keeps the lowest cost seen
    learner.add_transitions(0, states[3:4], np.array([1]), np.array([0.0]), next_states[3:4], np.zeros(1, bool),
                            finished=True)
    assert learner.patterns.rows[0] == 5 and learner.patterns.bound[0, 3] == 0.0
    # an unfinished episode (cut off outside both sets) bounds nothing: row 2's bound stays, a new row has none
    learner.add_transitions(0, states[1:3], np.array([1, 1]), costs[1:3], next_states[1:3], np.zeros(2, bool))
    assert learner.patterns.rows[0] == 6 and learner.patterns.bound[0, 2] == pytest.approx(1.001)
    assert learner.patterns.bound[0, 5] == float("inf")  # row 1 with the other action is a row of its own
    # targets never exceed the bound, in cost space
    layers = init_weights(learner.sizes, np.random.default_rng(7), lanes=1)
    net = StackedMLP(layers)
    inputs, nxt, cost, boot, _ = learner.patterns.view()
    bound = learner.patterns.bound[:, :inputs.shape[-1]]
    capped = from_network(compute_targets(net, nxt, cost, boot, torch.ones(1), "log", inputs, 0.0, bound), "log")
    plain = from_network(compute_targets(net, nxt, cost, boot, torch.ones(1), "log", inputs), "log")
    torch.testing.assert_close(capped, torch.minimum(plain, bound.clamp(max=1.0)), rtol=1e-5, atol=1e-6)
    assert (capped < plain - 1e-4).any()  # the bound did cap some target


@pytest.mark.parametrize("transform", VALUE_TRANSFORMS)
def test_value_transforms_are_monotonic_inverses_on_the_unit_interval(transform):
    q = torch.linspace(0.0, 1.0, 1001, dtype=torch.float64)
    y = to_network(q, transform)
    assert y[0] == 0.0 and y[-1] == pytest.approx(1.0) and (torch.diff(y) > 0).all()
    torch.testing.assert_close(from_network(y, transform), q)
    # out-of-range targets (a cost plus a bootstrapped value above 1) are clamped into the sigmoid's range
    assert to_network(torch.tensor([1.5, -0.1], dtype=torch.float64), transform).tolist() == pytest.approx([1.0, 0.0])


def test_log_transform_spreads_the_step_costs():
    # one step's cost is a tenth of the output range, so Q values of short and long paths are far apart
    assert to_network(torch.tensor([0.001], dtype=torch.float64), "log").item() == pytest.approx(0.1, rel=0.01)


@pytest.mark.parametrize("transform", ["sqrt", "log"])
def test_targets_are_computed_in_cost_space(transform):
    layers = init_weights(ARCHITECTURES[39], np.random.default_rng(3), lanes=1)
    net = StackedMLP(layers)
    next_states = torch.tensor(np.random.default_rng(4).uniform(-0.5, 0.5, (1, 3, 5)), dtype=torch.float32)
    costs = torch.full((1, 5), 0.002)
    bootstrap = torch.tensor([[1, 1, 0, 1, 1]], dtype=torch.float32)
    gamma = torch.tensor([0.9])
    targets = compute_targets(net, next_states, costs, bootstrap, gamma, transform)
    q = [from_network(net.forward(torch.cat([next_states, torch.full((1, 1, 5), float(a))], dim=1)), transform)
         for a in (0, 1)]
    expected = to_network(costs + gamma[:, None] * torch.minimum(q[0], q[1]) * bootstrap, transform)
    torch.testing.assert_close(targets, expected)


def test_action_gap_raises_only_the_worse_actions_target():
    net = StackedMLP(init_weights(ARCHITECTURES[61], np.random.default_rng(5), lanes=1))
    rng = np.random.default_rng(6)
    next_states = torch.tensor(rng.uniform(-0.5, 0.5, (1, 3, 8)), dtype=torch.float32)
    inputs = torch.tensor(np.vstack([rng.uniform(-0.5, 0.5, (3, 8)), [[0, 1, 0, 1, 0, 1, 0, 1]]]), dtype=torch.float32)[None]
    costs = torch.full((1, 8), 0.001)
    bootstrap = torch.tensor([[1, 1, 1, 1, 1, 1, 0, 0]], dtype=torch.float32)
    gamma = torch.tensor([1.0])
    plain = compute_targets(net, next_states, costs, bootstrap, gamma)
    widened = compute_targets(net, next_states, costs, bootstrap, gamma, inputs=inputs, action_gap=0.5)
    q = [net.forward(torch.cat([inputs[:, :3], torch.full((1, 1, 8), float(a))], dim=1)) for a in (0, 1)]
    own = torch.where(inputs[:, 3] > 0.5, q[1], q[0])
    gap = own - torch.minimum(q[0], q[1])
    torch.testing.assert_close(widened, plain + 0.5 * gap * bootstrap)
    assert (gap[bootstrap > 0] > 0).any() and (gap == 0).any()  # some rows hold the better action
    torch.testing.assert_close(widened[:, 6:], plain[:, 6:])    # terminal rows: unchanged


# --- whole runs -------------------------------------------------------------------------------------

SMALL = NFQSettings(episodes=6, parameters=39, exploration="linear", starts="uniform", max_epochs=30,
                    reset_every=3, hint_percent=5.0)


def test_a_seeded_run_reproduces_itself(knn):
    first = train(SMALL.replace(seed=5), knn)
    second = train(SMALL.replace(seed=5), knn)
    assert comparable_log(first) == comparable_log(second)
    for (w, b), (w2, b2) in zip(first.layers, second.layers):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    other = train(SMALL.replace(seed=6), knn)
    assert [e.start for e in other.log] != [e.start for e in first.log]
    assert not np.array_equal(other.layers[0][0], first.layers[0][0])


def test_a_seeded_run_on_the_noisy_plant_reproduces_itself():
    from simulator.plant import PlantDynamics, load_params
    settings = SMALL.replace(seed=3, episodes=3)
    first = train(settings, PlantDynamics(load_params()))
    second = train(settings, PlantDynamics(load_params()))
    assert comparable_log(first) == comparable_log(second)
    np.testing.assert_array_equal(first.layers[0][0], second.layers[0][0])
    plant = PlantDynamics(load_params())
    once, again = evaluate([first.layers], plant)[0], evaluate([first.layers], plant)[0]
    assert once == again  # the evaluation's noise is its own, whatever ran before


def test_a_seeds_run_on_the_noisy_plant_is_the_same_alone_and_beside_other_seeds():
    # the plant's sensor noise is drawn per lane and a stopped lane's fit state is left alone, so a
    # seed's run does not depend on the lanes trained beside it (nor on its place among them)
    from simulator.plant import PlantDynamics, load_params
    settings = SMALL.replace(episodes=5, tolerance=1e-3, min_epochs=2, window=2)  # lanes stop at their own epochs
    alone = train_lanes([settings.replace(seed=3)], PlantDynamics(load_params()))[0]
    among = train_lanes([settings.replace(seed=s) for s in (1, 3, 2)], PlantDynamics(load_params()))
    assert comparable_log(among[1]) == comparable_log(alone)
    for (w, b), (w2, b2) in zip(among[1].layers, alone.layers):
        np.testing.assert_array_equal(w, w2)
        np.testing.assert_array_equal(b, b2)
    assert len({entry.epochs for result in among for entry in result.log}) > 1  # the lanes did stop apart


def test_a_network_meets_the_same_noise_from_a_start_alone_and_beside_other_networks():
    from simulator.plant import PlantDynamics, load_params
    networks = [train(SMALL.replace(seed=s, episodes=2), PlantDynamics(load_params())).layers for s in (4, 5)]
    starts = fixed_starts(task=TASK)[:20]
    alone = greedy_episodes([networks[1]], PlantDynamics(load_params()), TASK, starts)
    beside = greedy_episodes(networks, PlantDynamics(load_params()), TASK, starts)
    np.testing.assert_array_equal(beside.next_states[:, 20:], alone.next_states)  # wheels 20-39: network 1
    assert evaluate([networks[1]], PlantDynamics(load_params()), starts=starts)[0] == \
        evaluate(networks, PlantDynamics(load_params()), starts=starts)[1]


def test_the_log_follows_the_run(knn):
    result = train(SMALL.replace(seed=2), knn)
    assert [e.episode for e in result.log] == list(range(SMALL.episodes))
    assert [e.epsilon for e in result.log] == [epsilon(SMALL.exploration, e, SMALL.episodes) for e in range(SMALL.episodes)]
    # transitions grow by each episode's length; resets every 3 episodes but never after the last one
    np.testing.assert_array_equal([e.transitions for e in result.log], np.cumsum([e.length for e in result.log]))
    assert [e.reset for e in result.log] == [False, False, True, False, False, False]
    # a fit from scratch after a reset gets its own budget
    assert all(1 <= e.epochs <= (SMALL.reset_epochs if e.reset else SMALL.max_epochs) for e in result.log)
    assert all(np.isfinite(e.loss) for e in result.log)
    assert all(abs(e.start) <= TASK.start_range and 1 <= e.length <= TASK.episode_steps for e in result.log)
    assert result.transitions == result.log[-1].transitions
    shapes = [(w.shape, b.shape) for w, b in result.layers]
    assert shapes == [((4, 4), (4,)), ((4, 3), (3,)), ((3, 1), (1,))]


def test_resets_stop_after_reset_until_and_iterations_add_fits(knn):
    once = train(SMALL.replace(seed=2, reset_until=0.5), knn)
    assert [e.reset for e in once.log] == [False, False, True, False, False, False]
    never = train(SMALL.replace(seed=2, reset_until=0.4), knn)
    assert not any(e.reset for e in never.log)
    twice = train(SMALL.replace(seed=2, iterations=2, tolerance=0.0, reset_every=0), knn)
    assert all(e.epochs == 2 * SMALL.max_epochs for e in twice.log)  # two full fits per episode
    with pytest.raises(ValueError, match="iterations"):
        SMALL.replace(iterations=0)
    with pytest.raises(ValueError, match="action_gap"):
        SMALL.replace(action_gap=1.0)


def test_the_learner_counts_its_schedule_over_episodes_received():
    """The learner object has no loop of its own: exploration, starts and resets follow the
    episodes it was told about, however many arrive between two iterations."""
    settings = SMALL.replace(episodes=12, reset_every=3, starts="curriculum_linear")
    learner = NFQ([settings])
    assert learner.epsilon() == epsilon("linear", 0, 12) and learner.start_limit() < TASK.start_range
    rng = np.random.default_rng(0)
    states = np.column_stack([rng.uniform(-0.3, 0.3, 20), np.zeros(20), np.zeros(20)])
    learner.add_transitions(0, states, rng.integers(0, 2, 20), np.full(20, 0.001), states, np.zeros(20, bool))
    learner.end_episodes(0, 2)
    assert not learner.resets_due().any()                   # 2 episodes: no multiple of 3 crossed
    assert learner.epsilon() == epsilon("linear", 2, 12)
    first = learner.iterate()
    assert not first.reset[0] and learner.iterations == 1
    learner.end_episodes(0, 5)                               # 7 received: 3 and 6 crossed, one reset
    assert learner.resets_due()[0] and learner.iterate().reset[0]
    assert not learner.resets_due()[0]                       # nothing new since that fit
    learner.end_episodes(0, 5)                               # 12: the run's end, never a reset there
    assert not learner.resets_due()[0]
    assert learner.epsilon() == pytest.approx(0.05) and learner.start_limit() == TASK.start_range
    # hint rows follow the transitions: 5 % of 20
    assert learner.patterns.hints[0] == 1 and learner.patterns.transitions[0] == 20


@pytest.mark.parametrize("changes", [{"parameters": 61}, {"episodes": 7}, {"value_transform": "sqrt"}, {"tolerance": 0.0},
                                     {"iterations": 2}, {"action_gap": 0.5}])
def test_lanes_trained_together_must_share_their_shape(knn, changes):
    with pytest.raises(ValueError, match=f"'{next(iter(changes))}' differs"):
        train_lanes([SMALL, SMALL.replace(**changes)], knn)


def random_policy_evaluation(knn, starts: np.ndarray, seeds=(0, 1, 2)) -> tuple[float, float]:
    """Mean episode cost and success rate of a uniformly random policy from ``starts``, over a few seeds."""
    costs, successes = [], []
    for seed in seeds:
        rng = np.random.default_rng(seed)
        played = run_episodes(GolfCartVecEnv(knn, len(starts)), lambda states, t: rng.integers(0, 2, len(states)), starts)
        costs.append(played.total_cost.mean())
        successes.append(played.success(TASK.episode_steps, TASK).mean())
    return float(np.mean(costs)), float(np.mean(successes))


def probe_states(rng: np.random.Generator, n: int = 200) -> tuple[np.ndarray, np.ndarray]:
    """States in the goal set, and states driven at full voltage just short of the forbidden edge."""
    goal = np.column_stack([rng.uniform(-0.04, 0.04, n), rng.uniform(-0.005, 0.005, n),
                            np.round(rng.uniform(-0.2, 0.2, n), 1)])
    side = rng.choice([-1.0, 1.0], n)
    doomed = np.column_stack([side * rng.uniform(0.6, 0.7, n), side * rng.uniform(0.02, 0.035, n), side])
    return goal, doomed


def test_a_short_run_improves_on_a_random_policy(knn):
    """Three seeds of a 60-episode run (one batched call), judged by the median seed.

    1. Its greedy policy costs clearly less than a uniformly random one from the same fixed starts.
    2. Its Q values rank states about to fail far above goal states. At 60 episodes NFQ has mostly
       learned to stay out of the forbidden set; a policy that merely holds the wheel still does
       that too, and so does, now and then, a network fitted to random targets, so (1) alone would
       not catch a learner that ignores its targets; (2) does.
    Uniform starts (those of the evaluation) and exactly 150 epochs per iteration. Checked on seed
    groups 0-2, 100-102, 200-202 and 300-302: median cost 0.30-0.67 against random 1.10, median gap
    0.38-0.81; learners fitting random targets or zeros instead of their own: gaps <= 0.02.
    """
    starts = fixed_starts(task=TASK)
    settings = NFQSettings.faithful(episodes=60, parameters=61, starts="uniform", exploration="constant_10")
    results = train_lanes([settings.replace(seed=seed) for seed in range(3)], knn)
    learned = evaluate([r.layers for r in results], knn, TASK, starts=starts)
    random_cost, _ = random_policy_evaluation(knn, starts)
    goal, doomed = probe_states(np.random.default_rng(0))
    gaps = [float(q_values_numpy(r.layers, doomed).min(axis=1).mean() - q_values_numpy(r.layers, goal).min(axis=1).mean())
            for r in results]
    summary = (f"learned (cost, failures, success) {[(round(e.mean_cost, 3), e.failures, e.success_rate) for e in learned]}, "
               f"random cost {random_cost:.3f}, Q gaps {np.round(gaps, 3).tolist()}")
    assert float(np.median([e.mean_cost for e in learned])) <= 0.8 * random_cost, summary
    assert float(np.median(gaps)) >= 0.2, summary


def test_the_learner_draws_its_q_function_for_any_features():
    """The Rerun images of the Q function and greedy policy, for the paper's state and the tuned one."""
    from learner.service.trainer import q_maps

    for settings in (NFQSettings.paper(episodes=3), NFQSettings.tuned(episodes=3)):
        q, greedy = q_maps(NFQ([settings]), size=8)
        assert q.shape == greedy.shape == (8, 8, 3) and q.dtype == greedy.dtype == np.uint8


def test_a_goal_margin_makes_landings_at_the_goals_edge_cost_a_step_and_leaves_the_episode_unbounded():
    # next states: deep in the goal, in the goal's outer band (pos 0.048 > 0.9 * 0.05), outside it
    next_states = np.array([[0.01, 0.0, 0.1, 0.2], [0.048, 0.0, 0.3, 0.2], [0.06, 0.0, 0.2, 0.1]])
    states = next_states + 0.001
    costs, terminal = np.array([0.0, 0.0, 0.001]), np.zeros(3, bool)
    plain = NFQ([NFQSettings.tuned(hint_percent=0.0, goal_margin=0.0)])
    edged = NFQ([NFQSettings.tuned(hint_percent=0.0, goal_margin=0.1)])
    for learner in (plain, edged):
        learner.add_transitions(0, states, np.array([1, 0, 1]), costs, next_states, terminal, finished=True)
    np.testing.assert_allclose(plain.patterns.costs[0, :3].numpy(), [0.0, 0.0, 0.001])
    # the band row drives the wheel away (pos and voltage of one sign): the task's doubled step cost
    np.testing.assert_allclose(edged.patterns.costs[0, :3].numpy(), [0.0, 0.002, 0.001])
    # the episode ended outside the lane's goal set: no row's target is capped by what it went on to pay
    assert np.isfinite(plain.patterns.bound[0, :3].numpy()).all()
    assert np.isinf(edged.patterns.bound[0, :3].numpy()).all()


def test_a_goal_margin_draws_hint_rows_inside_the_narrower_goal():
    learner = NFQ([NFQSettings.tuned(hint_percent=50.0, goal_margin=0.4)])
    rows = np.random.default_rng(3).uniform(-0.3, 0.3, (200, 4))
    learner.add_transitions(0, rows, np.zeros(200), np.full(200, 0.001), rows, np.zeros(200, bool))
    inputs, _, costs, bootstrap, _ = (part[0].numpy() for part in learner.patterns.view())
    hints = (costs == 0) & (bootstrap == 0)  # the transitions all cost a step and bootstrap
    assert hints.sum() == 100
    assert np.abs(inputs[0, hints]).max() < 0.6 * 0.05 and np.abs(inputs[1, hints]).max() < 0.6 * 0.01  # feature-major


def test_a_goal_margin_without_the_features_it_reads_is_refused():
    with pytest.raises(ValueError, match="goal_margin = 0.1 needs the features pos, vel and voltage"):
        NFQSettings.tuned(goal_margin=0.1, features=("pos", "vel", "pending"), input_scale=(1.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="goal_margin"):
        NFQSettings.tuned(goal_margin=1.0)
