"""A bounded fit (fit_rows) and a population chosen by validation, offline and in the learner's fit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from learner.core.loop import Selection, member_seed, train_lanes, validation_starts
from learner.core.nfq import NFQ
from learner.core.settings import NFQSettings
from learner.service.choosing import Chooser
from learner.service.feed import Feed
from learner.service.settings import LearnerSettings
from protocol import wire
from protocol.task import TaskSettings
from simulator.evaluation import EVAL_SEED, fixed_starts
from simulator.plant import PlantDynamics, load_params

TASK = TaskSettings()


def filled(settings: NFQSettings, rows: int = 3000, lanes: int = 1) -> NFQ:
    rng = np.random.default_rng(0)
    nfq = NFQ([settings.replace(seed=s) for s in range(lanes)], TASK)
    states = np.column_stack([rng.uniform(-0.5, 0.5, rows), rng.uniform(-0.02, 0.02, rows),
                              rng.uniform(-1, 1, rows), rng.uniform(-1, 1, rows)])
    for lane in range(lanes):
        nfq.add_transitions(lane, states, rng.integers(0, 2, rows), np.full(rows, 0.001), states, np.zeros(rows, bool))
    return nfq


def test_a_bounded_fit_draws_at_most_fit_rows_rows_and_replays_with_its_seed():
    settings = NFQSettings.tuned(fit_rows=500, max_epochs=3, min_epochs=0)
    first, second, third = filled(settings), filled(settings), filled(settings)
    inputs, *_ = third.patterns.view()
    assert inputs.shape[-1] > 500
    drawn = third._draw_rows(500, *third.patterns.view())
    assert drawn[0].shape == (1, 5, 500) and torch.allclose(drawn[4].sum(dim=1), torch.ones(1))
    first.iterate(), second.iterate()
    assert torch.equal(first.net.flat, second.net.flat)  # the draw comes from the lane's own seed


def test_member_seeds_are_distinct_and_member_0_keeps_the_runs_seed():
    seeds = [member_seed(7, m) for m in range(8)]
    assert seeds[0] == 7 and len(set(seeds)) == 8
    assert all(0 <= s < 2 ** 63 for s in seeds)


def test_validation_starts_are_the_runs_own_and_never_the_evaluations():
    settings = NFQSettings.tuned(seed=3)
    starts = validation_starts(settings, TASK)
    assert len(starts) == settings.validation_starts and np.abs(starts).max() <= TASK.start_range
    assert not np.isin(starts, fixed_starts(seed=EVAL_SEED)).any()
    assert not np.array_equal(starts, validation_starts(settings.replace(seed=4), TASK))


def test_a_population_run_returns_the_network_that_validated_best():
    settings = NFQSettings.tuned(episodes=12, population=3, validate_every=4, validate_from=0.0, fit_rows=2000,
                                 max_epochs=20, validation_starts=20, lookahead=0, greedy_members=0)
    plant = PlantDynamics(load_params())
    result = train_lanes([settings], plant, TASK)[0]
    chosen = result.validation
    assert chosen is not None and 0 <= chosen["member"] < 3 and chosen["episode"] in (4, 8, 12)
    # the network returned is the one whose figures were kept: validating it again gives them back
    again = Selection([settings], TASK)
    nfq = NFQ([settings.replace(population=1)], TASK)
    nfq.net.set_lanes(np.array([0]), [(w[None], b[None, None]) for w, b in result.layers])
    again.runs = [settings.replace(population=1)]
    again.consider(nfq, plant, 0)
    assert again.best(0)["mean_cost"] == pytest.approx(chosen["mean_cost"])


def candidate(episode: int, success: float, steps: float, cost: float) -> dict:
    return {"member": 0, "episode": episode, "layers": [], "success_rate": success, "mean_steps_to_goal": steps,
            "mean_cost": cost}


def test_a_select_margin_takes_the_fastest_network_of_nearly_the_best_success():
    """Mean cost prefers a network that crawls in from one more start; with a margin of 0.02 the fast
    one within 0.02 of the best success is the run's; a slower or much less successful one never is."""
    shown = [candidate(100, 0.97, 55.0, 0.061), candidate(200, 0.96, 21.0, 0.030 + 0.04 * 0.25),
             candidate(300, 0.90, 15.0, 0.114), candidate(310, 0.93, 19.0, 0.095)]
    by_cost = Selection([NFQSettings.tuned(validate_every=10, select_margin=0.0)], TASK)
    by_margin = Selection([NFQSettings.tuned(validate_every=10, select_margin=0.02)], TASK)
    by_cost.candidates = [list(shown)]
    by_margin.candidates = [list(shown)]
    assert by_cost.best(0)["episode"] == 200 and by_margin.best(0)["episode"] == 200
    shown[1] = candidate(200, 0.96, 21.0, 0.070)  # now cost prefers the crawler; the margin keeps the fast one
    by_cost.candidates, by_margin.candidates = [list(shown)], [list(shown)]
    assert by_cost.best(0)["episode"] == 100 and by_margin.best(0)["episode"] == 200


def flat_batch(actor: str, n: int, first: int = 0, seed: int = 1, end: int = 0) -> wire.Transitions:
    """``n`` rows at rest near the target from ``actor`` (real for cart-*, else simulated)."""
    rng = np.random.default_rng(seed)
    state = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.02, 0.02, n), np.zeros(n), np.zeros(n)])
    arrays = {"episode": np.zeros(n, np.int64), "step": np.arange(n, dtype=np.int32), "t_monotonic": np.zeros(n),
              "t_wall": np.zeros(n), "state": state, "action": rng.integers(0, 2, n).astype(np.uint8),
              "command": np.zeros(n), "cost": np.full(n, 0.001), "next_state": state,
              "end": np.full(n, end, np.uint8), "policy_version": np.zeros(n, np.int64), "period_ms": np.full(n, 20.0, np.float32)}
    return wire.Transitions(actor, "real" if actor.startswith("cart-") else "sim", "x", first, arrays)


def test_the_fit_keeps_a_share_for_the_carts_rows_however_many_sim_rows_come():
    settings = LearnerSettings(nfq=NFQSettings.tuned(), real_share=0.25, sim_window=0)
    nfq = NFQ([settings.nfq], TASK)
    feed = Feed(nfq, settings)
    feed.batch(flat_batch("cart-0", 200))
    feed.batch(flat_batch("sim-a", 5000))
    feed.weigh()
    *_, weight = nfq.patterns.view(nfq.source_weights)
    sims = torch.isin(nfq.patterns.source[0, :weight.shape[1]], torch.tensor([feed.sources["sim-a"]]))
    assert float(weight[0, ~sims].sum()) == pytest.approx(0.25, abs=1e-4)
    assert feed.rows_by_kind()["real"] == 200 and feed.rows_by_kind()["sim"] == 5000


def test_one_row_batches_of_interleaved_actors_go_in_as_one_addition_per_actor_with_every_row():
    """The cart sends a row per batch: a replay of 100k of them added one by one took the restarted
    fit minutes (chaos: no snapshot within 60 s of a learner kill). Grouped, each actor's rows go in
    at once, in order, and the counts are those of adding them one by one."""
    settings = LearnerSettings(nfq=NFQSettings.tuned(), sim_window=0)
    batches = [flat_batch("cart-0", 1, first=i, seed=i, end=wire.END_CODES["time_limit"] if i % 50 == 49 else 0)
               for i in range(300)]
    batches[::3] = [flat_batch("sim-a", 7, first=7 * i, seed=1000 + i) for i in range(100)]
    one_by_one, grouped = (Feed(NFQ([settings.nfq], TASK), settings) for _ in range(2))
    for batch in batches:
        one_by_one.batch(batch)
    calls = []
    add = grouped.nfq.add_transitions
    grouped.nfq.add_transitions = lambda lane, states, *rest, **kw: (calls.append(len(states)), add(lane, states, *rest, **kw))
    assert grouped.batches(batches) == 200 + 700
    assert calls == [700, 200]  # in the order the actors first appear
    assert grouped.rows_by_actor == one_by_one.rows_by_actor == {"cart-0": 200, "sim-a": 700}
    assert grouped.episodes == one_by_one.episodes == {"real": 4, "sim": 0}
    assert grouped.rows_by_kind() == one_by_one.rows_by_kind()


def test_the_drawn_rows_reported_per_kind_are_the_rows_the_fit_drew():
    """With a row budget the cart's rows are a quarter of the draw (their weight), not their share of
    the distinct rows held (200 of 5,200): the figure the status and the recording show."""
    settings = LearnerSettings(nfq=NFQSettings.tuned(fit_rows=1000, max_epochs=2), real_share=0.25, sim_window=0)
    nfq = NFQ([settings.nfq], TASK)
    feed = Feed(nfq, settings)
    feed.batch(flat_batch("cart-0", 200))
    feed.batch(flat_batch("sim-a", 5000))
    feed.weigh()
    nfq.iterate()
    drawn = feed.rows_by_kind(nfq.last_draw[0])
    assert sum(drawn.values()) == 1000
    assert 180 <= drawn["real"] + drawn["hint"] <= 320, drawn


@pytest.mark.parametrize("lanes", [1, 2])
def test_the_learner_publishes_the_network_that_validates_best_and_keeps_it_against_worse(lanes):
    nfq = filled(NFQSettings.tuned(validation_starts=10), rows=200, lanes=lanes)
    chooser = Chooser(nfq, every_s=0.0)
    plant = PlantDynamics(load_params())
    assert chooser.network()[0][0].shape == nfq.layers(0)[0][0].shape  # lane 0's before any round
    chooser.consider(plant)
    kept, cost = chooser.network(), chooser.chosen_figures.mean_cost
    kept_values = [(w.copy(), b.copy()) for w, b in kept]
    assert cost == min(f.mean_cost for f in chooser.lane_figures)
    nfq.net.flat.zero_()  # every lane now the same constant network: the chosen one is validated again
    changed = chooser.consider(plant)
    for (w, b), (w0, b0) in zip(kept, kept_values):  # the kept network is its own, not the fit's live weights
        np.testing.assert_array_equal(w, w0)
        np.testing.assert_array_equal(b, b0)
    if not changed:  # the same network in the same model: the same figures
        assert chooser.chosen_figures.mean_cost == pytest.approx(cost)
    assert chooser.figures()["validation_rounds"] == 2


def test_a_validation_round_waits_for_its_seconds_and_for_its_iterations():
    nfq = filled(NFQSettings.tuned(validation_starts=5, max_epochs=1), rows=100)
    chooser = Chooser(nfq, every_s=0.0, every_iterations=3)
    assert chooser.due()                        # before any round
    chooser.consider(PlantDynamics(load_params()))
    for _ in range(2):
        nfq.iterate()
        assert not chooser.due()                # the seconds have passed, not the iterations
    nfq.iterate()
    assert chooser.due()
    slow = Chooser(nfq, every_s=3600.0, every_iterations=1)
    slow.consider(PlantDynamics(load_params()))
    nfq.iterate()
    assert not slow.due()                       # the iterations have passed, not the seconds


def cart_episodes(path, episodes: int = 6, steps: int = 80, speed: float = 1.0) -> None:
    """A learner's dataset.log holding ``episodes`` of a cart whose motor is ``speed`` times the shipped one."""
    from protocol.recordlog import RecordLog
    from simulator.env import GolfCartVecEnv

    params = load_params()
    params = params.with_values(motor={"speed_per_volt": speed * params.motor["speed_per_volt"]})
    env = GolfCartVecEnv(PlantDynamics(params, n=1, seed=0), 1, TASK, seed=0)
    rng = np.random.default_rng(2)
    seq = 0
    with RecordLog(path) as log:
        for episode in range(episodes):
            obs = env.reset(starts=np.array([rng.uniform(-0.4, 0.4)]))
            rows = []
            for step in range(steps):
                state = np.r_[obs[0], env.pending[0]]
                action = int(rng.integers(0, 2)) if step % 6 else int(state[0] < 0)
                obs, cost, terminated, _, _ = env.step(np.array([action]))
                rows.append((step, state, action, float(cost[0]), np.r_[obs[0], env.pending[0]], bool(terminated[0])))
                if terminated[0]:
                    break
            n = len(rows)
            end = np.zeros(n, np.uint8)
            end[-1] = 1 if rows[-1][5] else 2
            arrays = {"episode": np.full(n, episode, np.int64), "step": np.array([r[0] for r in rows], np.int32),
                      "t_monotonic": np.zeros(n), "t_wall": np.zeros(n), "state": np.array([r[1] for r in rows]),
                      "action": np.array([r[2] for r in rows], np.uint8), "command": np.zeros(n),
                      "cost": np.array([r[3] for r in rows]), "next_state": np.array([r[4] for r in rows]),
                      "end": end, "policy_version": np.zeros(n, np.int64), "period_ms": np.full(n, 20.0, np.float32)}
            log.append(wire.encode(wire.Transitions("cart-0", "real", "cart", seq, arrays)))
            seq += n


def test_the_modeller_recalibrates_the_plant_on_the_carts_rows_and_writes_the_model(tmp_path):
    from learner.service.modeller import Modeller, ModellerConfig, model_params, read_model

    cart_episodes(tmp_path / "dataset.log", speed=0.6)
    modeller = Modeller(ModellerConfig(str(tmp_path), every_s=0.0, min_episodes=4, window_episodes=20))
    modeller.take()
    assert modeller.episodes == 6 and modeller.due()
    document = modeller.refit()
    assert document is not None and read_model(tmp_path)["version"] == 1
    prior = load_params().motor["speed_per_volt"]
    fitted = model_params(document).motor["speed_per_volt"]
    assert document["figures"]["accepted"] == 1.0 and abs(fitted - 0.6 * prior) < abs(fitted - prior)
    assert document["figures"]["rollout_10"] < document["figures"]["prior_rollout_10"]
    assert not modeller.due()  # no new episodes since


def test_without_enough_cart_episodes_the_modeller_waits_and_says_why(tmp_path):
    from learner.service.modeller import Modeller, ModellerConfig, read_model, read_status

    cart_episodes(tmp_path / "dataset.log", episodes=2, steps=30)
    modeller = Modeller(ModellerConfig(str(tmp_path), every_s=0.0, min_episodes=1))
    modeller.take()
    assert modeller.refit() is None and read_model(tmp_path) is None
    assert "50" in read_status(tmp_path)["waiting"]
