"""A restarted fit's replay costs what the fit will hold, not what the run has stored.

The fit keeps every real row and the ``sim_window`` newest simulated rows; a replay that decoded
and added every stored batch grew with the run (chaos, 10 minutes of 4 sims: the restarted fit's
first snapshot 52-85 s after the kill). It reads every header, decodes the cart's batches and the
newest window's sim batches, and counts the rest as the full replay did. The iteration's own
bounds are here too: its budget, the validation inside it, the draw that shrinks after one too long.
"""

from __future__ import annotations

import numpy as np

from learner.core.nfq import NFQ
from learner.service.feed import Feed
from learner.service.settings import LearnerSettings, learner_nfq
from learner.service.store import DatasetStore
from learner.service.trainer import Trainer, TrainerConfig, next_draw
from protocol import wire
from protocol.task import TaskSettings
from tests.learner.test_population import flat_batch

TIME_LIMIT = wire.END_CODES["time_limit"]


def stored_run() -> list[wire.Transitions]:
    """A cart's one-row batches between 40 sim batches of 500 rows (20,000 sim rows)."""
    batches = []
    for round_ in range(40):
        batches.append(flat_batch("sim-a", 500, first=500 * round_, seed=1000 + round_, end=TIME_LIMIT))
        batches += [flat_batch("cart-0", 1, first=10 * round_ + i, seed=10 * round_ + i,
                               end=TIME_LIMIT if i == 9 else 0) for i in range(10)]
    return batches


def store_all(store: DatasetStore, batches: list[wire.Transitions]) -> None:
    for batch in batches:
        store.add(batch, wire.encode(batch))
    store.close()


def decoded_actors(monkeypatch) -> list[str]:
    """The actor of every batch ``wire.decode`` decodes from now on, in order."""
    decoded: list[str] = []
    decode = wire.decode
    monkeypatch.setattr(wire, "decode", lambda data, *a, **kw: decoded.append(decode(data, *a, **kw).actor) or
                        decode(data, *a, **kw))
    return decoded


def test_a_restart_decodes_the_carts_rows_and_only_the_newest_sim_window_and_counts_the_rest(tmp_path, monkeypatch):
    settings = LearnerSettings(nfq=learner_nfq(["population=1"]), sim_window=3000)
    batches = stored_run()
    store_all(DatasetStore(tmp_path), batches)
    decoded = decoded_actors(monkeypatch)
    trainer = Trainer(TrainerConfig(settings, "run", str(tmp_path), "learner-test"))
    assert decoded.count("cart-0") == 400 and decoded.count("sim-a") == 6   # the newest 3,000 sim rows
    full = Feed(NFQ([settings.nfq], TaskSettings()), settings)              # what a replay of everything counts
    full.batches(batches)
    full.evict_sim_rows()
    feed = trainer.feed
    assert feed.rows_by_actor == full.rows_by_actor == {"sim-a": 20_000, "cart-0": 400}
    assert feed.episodes == full.episodes == {"real": 40, "sim": 40 * 500}
    assert feed.stored_rows == 20_400 and feed.real_rows == 400
    assert feed.rows_by_kind()["real"] == 400 and feed.rows_by_kind()["sim"] == 3000
    assert np.array_equal(trainer.nfq.episodes, full.nfq.episodes)
    trainer.close(checkpoint=False)


def test_a_flood_arriving_between_iterations_goes_in_as_every_cart_row_and_only_the_newest_sim_rows(tmp_path, monkeypatch):
    """Taking a row in costs every lane; under a flood the fit takes the newest ``fit_intake_sim_rows``
    simulated rows between two iterations, every real one, and counts the rest (still stored)."""
    settings = LearnerSettings(nfq=learner_nfq(["population=2"]), fit_intake_sim_rows=2000)
    store = DatasetStore(tmp_path)
    trainer = Trainer(TrainerConfig(settings, "run", str(tmp_path), "learner-test"))
    store_all(store, stored_run())
    decoded = decoded_actors(monkeypatch)
    trainer.take_new_rows()
    assert decoded.count("cart-0") == 400 and decoded.count("sim-a") == 4   # the newest 2,000 sim rows
    feed = trainer.feed
    assert feed.rows_by_actor == {"sim-a": 20_000, "cart-0": 400} and trainer.sim_rows_skipped == 18_000
    assert feed.episodes == {"real": 40, "sim": 40 * 500}
    assert feed.rows_by_kind()["real"] == 400 and feed.rows_by_kind()["sim"] == 2000
    assert trainer.figures()["sim_rows_skipped"] == 18_000
    trainer.close(checkpoint=False)


def test_a_fit_intake_of_zero_takes_every_sim_row_in(tmp_path):
    settings = LearnerSettings(nfq=learner_nfq(["population=1"]), fit_intake_sim_rows=0, sim_window=0)
    store = DatasetStore(tmp_path)
    trainer = Trainer(TrainerConfig(settings, "run", str(tmp_path), "learner-test"))
    store_all(store, stored_run())
    trainer.take_new_rows()
    assert trainer.feed.rows_by_kind()["sim"] == 20_000 and trainer.sim_rows_skipped == 0
    trainer.close(checkpoint=False)


def test_an_iteration_past_its_budget_stops_its_fit_at_min_epochs_and_one_within_it_runs_its_epochs(tmp_path):
    """The learner's fit bounds an iteration's wall clock (``iteration_budget_s``), not its rows: a budget
    already spent leaves ``min_epochs``; a generous one the preset's full ``max_epochs``."""
    nfq = learner_nfq(["population=2", "min_epochs=5", "max_epochs=30", "tolerance=0.0"])
    epochs = {}
    for budget in (1e-9, 600.0):
        folder = tmp_path / str(budget)
        store = DatasetStore(folder)
        store_all(store, stored_run())
        trainer = Trainer(TrainerConfig(LearnerSettings(nfq=nfq, iteration_budget_s=budget), "run", str(folder), "learner-test"))
        trainer.iterate()
        epochs[budget] = trainer.report.epochs.tolist()
        trainer.close(checkpoint=False)
    assert epochs == {1e-9: [5, 5], 600.0: [30, 30]}


def test_an_iteration_that_validates_leaves_its_budget_the_last_round_s_time_and_one_that_does_not_keeps_it(tmp_path):
    """A validation round counts in the iteration's wall clock too: where one is due, Rprop stops
    as much before ``iteration_budget_s`` as the last round took."""
    nfq = learner_nfq(["population=2", "min_epochs=5", "max_epochs=30", "tolerance=0.0"])
    store = DatasetStore(tmp_path)
    store_all(store, stored_run())
    trainer = Trainer(TrainerConfig(LearnerSettings(nfq=nfq, iteration_budget_s=600.0), "run", str(tmp_path), "learner-test"))
    trainer.validation_s = 600.0  # as if the last round had taken the whole budget
    assert trainer.chooser.due()
    trainer.iterate()
    assert trainer.report.epochs.tolist() == [5, 5] and trainer.chooser.rounds == 1
    trainer.validation_s = 600.0
    trainer.iterate()  # the next round waits for its seconds and iterations: the whole budget is the fit's
    assert trainer.report.epochs.tolist() == [30, 30] and trainer.chooser.rounds == 1
    trainer.close(checkpoint=False)


def test_after_an_iteration_over_its_bound_the_next_fit_draws_what_the_rest_leaves_it_and_more_after_short_ones():
    settings = LearnerSettings(nfq=learner_nfq([]))  # fit_rows 20,000, a bound of 1 s
    full = settings.nfq.fit_rows
    assert next_draw(full, settings, took_s=2.0, fit_s=1.5) == full // 3          # the rest took 0.5 s: 0.5 s of fit
    assert next_draw(full, settings, took_s=3.0, fit_s=0.5) == full // 8          # the rest alone is over: the floor
    assert next_draw(full // 3, settings, took_s=0.3, fit_s=0.2) == int(full // 3 * 1.1) + 1
    assert next_draw(full, settings, took_s=0.3, fit_s=0.2) == full               # never above fit_rows
    assert next_draw(5000, settings, took_s=0.95, fit_s=0.5) == 5000              # near the bound: kept
    unbound = LearnerSettings(nfq=learner_nfq([]), iteration_bound_s=0.0)
    assert next_draw(full, unbound, took_s=5.0, fit_s=4.0) == full


def test_a_fit_given_fewer_rows_draws_that_many_from_each_lane(tmp_path):
    store = DatasetStore(tmp_path)
    store_all(store, stored_run())
    trainer = Trainer(TrainerConfig(LearnerSettings(nfq=learner_nfq(["population=2", "fit_rows=4000"])), "run",
                                    str(tmp_path), "learner-test"))
    trainer.draw_rows = 1000
    trainer.iterate()
    assert tuple(trainer.nfq.last_draw.shape) == (2, 1000) and sum(trainer.drawn.values()) == 1000
    trainer.close(checkpoint=False)
