"""The learner process's settings: how NFQ is fed and kept, one dataclass with a docstring per field.

``dcmotor learner`` makes one flag per user-facing field (``protocol.commandline.settings_options``),
so each default is written once, here.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

from msgspec import Meta

from learner.core.settings import NFQSettings, parse_overrides

ONLINE = {"reset_every": 0, "fit_rows": 20_000, "hidden": (16, 16), "weight_decay": 1e-6, "return_bound": False,
          "population": 4, "validation_starts": 100, "goal_margin": 0.0, "lookahead": 0,
          "greedy_members": 0, "validate_every": 10}
"""What the learner process changes in a preset (unless ``--set`` says otherwise): no resets, whose
clock (episodes received) races with many sims and whose fresh network the population's
validation would not publish anyway; a bounded fit on a 16-16 network, so that an iteration
stays well under a second however many rows the sims send (about 0.4 s on 20k rows here; the
offline preset's 32-32 costs about 2.6x per row: 24-24 costs 1.75x, 32-32 1.5x that); and a small
L2 penalty on the weights. Without resets the fit runs thousands of warm-started iterations
(2,000 a minute on the cart's rows alone), and
Rprop drove saturated units' weights past 10^5 within 500 of them: replayed in order into the fit,
one cart run's rows gave networks of greedy success 0.03-0.09 on the plant all along; with
``weight_decay`` 1e-6 the weights stay near 10 and the same rows give 0.18-0.91, mean 0.69 (RESULTS.md).
No ``return_bound``: it needs an episode's rows whole and in order, and the wire brings them in
batches from many actors (a learner process refuses it). A population of 4 lanes, each its own
initialisation and draw of rows, that the learner validates side by side
(``learner.service.choosing``): one lane's warm-started network swings from round to round and one
run in three could end without having shown a good one (``make run`` greedy 0.49); four chances a
round at about 0.4 s an iteration beside 2 sims (RESULTS.md: ``make run`` 4 seeds, 1.00 at 19.0
steps against 0.985 at 22.3 with one lane); validated from 100 starts, not the offline preset's 500
(a round every 2 s would cost the fit five times as much). The task's own goal set: with the offline
preset's narrower one (``goal_margin`` 0.1) ``dcmotor up --minutes 3`` ended at 1.00 in 23 and 32
steps (two runs), against 20 without it (one run; 18-22 in the runs before): the 16-16 lanes settle
deeper and slower, where the offline 32-32 network got faster. No ``lookahead``: the actors act on
a network alone (a snapshot carries no model of the run's transitions; a learner process refuses it).
``validate_every`` only so that the paper's preset takes a population (the learner validates by
the clock, ``LearnerSettings.validate_every_s``)."""


def learner_nfq(pairs: list[str], preset: str = "tuned") -> NFQSettings:
    """The NFQ settings a learner process runs from its ``--set`` pairs: the preset with ``ONLINE``,
    the pairs on top (so a pair is judged against the whole the learner runs, never the offline preset). Raises ValueError naming the pair or the field (so
    ``dcmotor up`` refuses a bad ``--learner-set`` before it starts a process)."""
    settings = parse_overrides(pairs, NFQSettings.preset(preset, **ONLINE))  # the pairs onto a valid whole
    if settings.return_bound:
        raise ValueError("NFQSettings.return_bound needs whole episodes in order, which a learner process does not "
                         "receive (the offline trainer's does: dcmotor train)")
    if settings.lookahead:
        raise ValueError("NFQSettings.lookahead needs the run's own model at the actor, and a snapshot carries a "
                         "network alone (the offline trainer looks ahead: dcmotor train)")
    return settings


@dataclass(frozen=True)
class LearnerSettings:
    """The learner process; ``nfq`` is the algorithm, the rest how it is fed and kept."""

    nfq: NFQSettings = field(default_factory=lambda: learner_nfq([]))
    """NFQ settings (default: what a learner process runs, the tuned preset with ``ONLINE``);
    ``episodes`` is the horizon of the schedules, counted in episodes received."""
    sim_weight: Annotated[float, Meta(gt=0)] = 1.0
    """Weight of a simulated row relative to a real one."""
    sim_weight_halflife: Annotated[int, Meta(ge=0)] = 0
    """Real transitions after which simulated rows weigh half as much again (0: never)."""
    sim_window: Annotated[int, Meta(ge=0)] = 200_000
    """Distinct simulated rows kept in the fit, the most recently seen (0: all)."""
    fit_intake_sim_rows: Annotated[int, Meta(ge=0)] = 20_000
    """Simulated rows the fit takes in between two iterations at most, the newest (0: all). Taking a
    row in costs every lane (4 by default) its merge and eviction, 1.1 s of CPU per 300k rows, so
    without a bound a flood of sims (8 free-running ones make 85k rows/s) makes the intake between
    two iterations grow with the flood, and the fit's rows fall behind. The rows it passes over stay
    stored in the dataset and are counted (``sim_rows_skipped``)."""
    real_share: Annotated[float, Meta(gt=0, le=1)] = 0.25
    """Share of every fit's weight kept for the real (and hint) rows while simulated rows would take
    more: a flood of simulated rows never crowds the cart out."""
    validate_every_s: Annotated[float, Meta(gt=0)] = 2.0
    """Seconds between validation rounds of the population (``learner.service.choosing``)."""
    iteration_budget_s: Annotated[float, Meta(ge=0)] = 0.75
    """Wall-clock seconds after which an iteration's Rprop stops (once ``NFQSettings.min_epochs`` have
    run; 0: never), counted from the iteration's start, less the last validation round's time in
    an iteration that validates, so that with the intake and validation it stays within a second
    however many rows and sims there are. Beside 2 sims an iteration of 150
    epochs takes about 0.4 s and the budget never binds; beside 8 free-running sims the fit gets a
    third of a CPU and 150 epochs took 1.5 s (``tests/bench/transport.py``)."""
    iteration_bound_s: Annotated[float, Meta(ge=0)] = 1.0
    """The wall clock a whole iteration (new rows, fit, validation) aims to stay within (0: no aim).
    After one that took longer the next fit draws fewer rows, so that its fit takes what the rest
    left of the bound (at least an eighth of ``NFQSettings.fit_rows``); after one well within it
    (under 90 %) a tenth more, up to ``fit_rows``. Beside 2 sims the draw mostly stays whole (at 236k
    rows held the fit's part took 0.6 s, a round 0.2 s); beside a flood, where ``min_epochs`` on the whole draw outlast the
    budget, the draw shrinks instead of the snapshots falling behind."""
    validate_every_iterations: Annotated[int, Meta(ge=1)] = 4
    """Iterations between validation rounds at least. A round costs about 0.1 s of CPU (5 networks
    from 100 starts in the model); beside 2 sims an iteration takes about 0.4 s, so ``validate_every_s``
    decides, but beside a flood of sims (``tests/bench/transport.py``: 1.5 s an iteration) a round
    every 2 s took a fifth of the fit's time."""
    model_prior: str | None = None
    """The parameter file the learner's model of the cart starts from (None: the shipped plant)."""
    model_every_s: Annotated[float, Meta(gt=0)] = 30.0
    """Seconds between recalibrations of the model on the cart's latest episodes."""
    model_min_episodes: Annotated[int, Meta(ge=1)] = 4
    """New cart episodes a recalibration waits for."""
    model_window_episodes: Annotated[int, Meta(ge=1)] = 20
    """The cart's latest episodes a recalibration fits (the cart drifts: older ones count no more)."""
    cart_epsilon: Annotated[float, Meta(ge=0, le=1)] = 0.3
    """The cart's exploration at its first episode."""
    cart_epsilon_final: Annotated[float, Meta(ge=0, le=1)] = 0.05
    """The cart's exploration after ``cart_epsilon_episodes`` of its own episodes."""
    cart_epsilon_episodes: Annotated[int, Meta(ge=1)] = 20
    """The cart's episodes over which its exploration falls (linearly) to ``cart_epsilon_final``."""
    commit_interval_s: float = 0.02
    """Group commit: the dataset is fsynced (then acknowledged) this often."""
    ack_every_s: float = 1.0
    """Every actor heard from is told what is stored this often, even with nothing new."""
    checkpoint_every_s: float = 10.0
    status_every_s: float = 1.0
    map_every_s: float = 5.0
    """How often the Q function and greedy policy images go to Rerun."""
    latency_window_s: float = 30.0
    """The status reports latencies over this last stretch of time."""
    min_iteration_s: float = 0.01
    """Iterations start at most this often: on a few hundred rows an iteration takes well under
    a millisecond, and no actor can use more than one snapshot per 20 ms step."""

    def __post_init__(self) -> None:
        if not self.sim_weight > 0 or self.sim_weight_halflife < 0 or self.sim_window < 0 or self.fit_intake_sim_rows < 0:
            raise ValueError("sim_weight must be > 0, sim_weight_halflife, sim_window and fit_intake_sim_rows >= 0")
        if self.iteration_budget_s < 0 or self.iteration_bound_s < 0:
            raise ValueError(f"iteration_budget_s and iteration_bound_s must be >= 0, got {self.iteration_budget_s} "
                             f"and {self.iteration_bound_s}")
        if self.validate_every_iterations < 1:
            raise ValueError(f"validate_every_iterations must be >= 1, got {self.validate_every_iterations}")
