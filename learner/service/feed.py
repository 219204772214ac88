"""Rows into the fit: the dataset on disk (and recorded sessions), by source, into every lane of NFQ.

| source index | rows                                                         |
|--------------|--------------------------------------------------------------|
| 0            | hint rows (``learner.core.nfq``)                             |
| 1            | recorded golf-cart sessions (``--data``), real               |
| 2, 3, ...    | one per actor, in the order they first appear; real (cart-*) or sim (sim-*) |

The fit keeps every real row and the ``sim_window`` most recently seen distinct simulated rows.
A fit draws at most ``fit_rows`` rows (``NFQSettings.fit_rows``); ``real_share`` of that draw is
kept for the real rows, so that a flood of simulated rows never crowds the cart out of the fit,
and ``sim_weight`` weighs a simulated row against a real one beyond that. Episodes are counted
per kind: the cart's exploration follows the cart's own experience, not the simulators'.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch

from learner.core.nfq import NFQ
from learner.service.settings import LearnerSettings
from protocol import wire
from protocol.golfcart import Recording
from protocol.keys import actor_source
from simulator.rollout import recorded_rows

RECORDED, FIRST_ACTOR_SOURCE = 1, 2
"""Source indices: 0 hint rows, 1 recorded golf-cart data, then one per actor."""


class Feed:
    """Every row the fit has taken in, by source; it adds them to every lane of ``nfq``."""

    def __init__(self, nfq: NFQ, settings: LearnerSettings):
        self.nfq, self.settings = nfq, settings
        self.sources: dict[str, int] = {}
        self.source_kind: dict[int, str] = {RECORDED: "real"}
        self.rows_by_actor: dict[str, int] = {}
        self.stored_rows = self.real_rows = 0
        self.episodes = {"real": 0, "sim": 0}
        """Episodes that ended (in the forbidden set or at the step limit), per kind of actor."""

    def recorded(self, recording: Recording) -> None:
        """Recorded golf-cart sessions, real rows of their own source."""
        states, next_states = recorded_rows(recording)
        for lane in range(self.nfq.lanes):
            self.nfq.add_transitions(lane, states, recording.action, recording.cost, next_states,
                                     recording.failed.astype(bool), source=RECORDED)
        self.real_rows += len(recording)
        self.rows_by_actor["recorded"] = len(recording)

    def batch(self, batch: wire.Transitions) -> None:
        """One stored batch of an actor's transitions."""
        self.batches([batch])

    def batches(self, batches: Iterable[wire.Transitions]) -> int:
        """Stored batches, in order; each actor's rows among them go in as one addition (the cart sends
        a row per batch for its latency: a replay that added them one by one took minutes). Returns
        the rows taken."""
        by_actor: dict[str, list[wire.Transitions]] = {}
        for batch in batches:
            by_actor.setdefault(batch.actor, []).append(batch)
        for actor, group in by_actor.items():
            self._add(actor, {name: np.concatenate([b[name] for b in group]) if len(group) > 1 else group[0][name]
                              for name in ("state", "action", "cost", "next_state", "end")})
        return sum(b.count for group in by_actor.values() for b in group)

    def skipped(self, header: wire.BatchHeader) -> None:
        """A stored batch whose rows the fit will not hold (simulated rows older than the window, at a
        restart): its rows and episodes are counted as if it had gone in and been evicted."""
        self._count(header.actor, actor_source(header.actor), header.count, header.episodes_ended)

    def _add(self, actor: str, rows: dict[str, np.ndarray]) -> None:
        source = self.sources.get(actor)
        if source is None:
            source = self.sources[actor] = FIRST_ACTOR_SOURCE + len(self.sources)
            self.source_kind[source] = actor_source(actor)
        end, count = rows["end"], len(rows["end"])
        ended = int(np.isin(end, wire.EPISODE_ENDS).sum())
        for lane in range(self.nfq.lanes):
            self.nfq.add_transitions(lane, rows["state"], rows["action"], rows["cost"], rows["next_state"],
                                     end == wire.END_CODES["forbidden"], source=source)
        self._count(actor, self.source_kind[source], count, ended)

    def _count(self, actor: str, kind: str, count: int, ended: int) -> None:
        """An actor's rows and ended episodes, whether the fit holds the rows or not."""
        for lane in range(self.nfq.lanes):
            self.nfq.end_episodes(lane, ended)
        self.episodes[kind] += ended
        self.rows_by_actor[actor] = self.rows_by_actor.get(actor, 0) + count
        self.stored_rows += count
        if kind == "real":
            self.real_rows += count

    def _sim_sources(self) -> torch.Tensor:
        return torch.tensor([i for i, kind in self.source_kind.items() if kind == "sim"], dtype=torch.long)

    def replayed(self, headers: list[wire.BatchHeader]) -> list[bool]:
        """Which stored batches a restart feeds in: every real one, and the newest simulated ones up
        to ``sim_window`` rows (older ones the window would evict at once: a replay that took them all
        grew with the run, 52-85 s after 10 minutes of 4 sims)."""
        return newest_sim_batches(headers, self.settings.sim_window)

    def arriving(self, headers: list[wire.BatchHeader]) -> list[bool]:
        """Which newly stored batches the next fit takes in: every real one, and the newest simulated
        ones up to ``fit_intake_sim_rows`` (``LearnerSettings``)."""
        return newest_sim_batches(headers, self.settings.fit_intake_sim_rows)

    def evict_sim_rows(self) -> None:
        """Keep the ``sim_window`` most recently seen simulated rows (once they are 20 % over)."""
        sims, patterns = self._sim_sources(), self.nfq.patterns
        if not self.settings.sim_window or not len(sims):
            return
        for lane in range(self.nfq.lanes):
            if patterns.source_rows(lane, sims) > 1.2 * self.settings.sim_window:
                patterns.evict(lane, sims, self.settings.sim_window)

    def weigh(self) -> None:
        """Source weights for the next fit: ``sim_weight`` (halving with ``sim_weight_halflife``), raised
        where needed so that simulated rows take no more than 1 - ``real_share`` of the fit's weight."""
        s = self.settings
        self.evict_sim_rows()
        sim_weight = s.sim_weight * (0.5 ** (self.real_rows / s.sim_weight_halflife) if s.sim_weight_halflife else 1.0)
        weights = torch.ones(FIRST_ACTOR_SOURCE + len(self.sources))
        sims = self._sim_sources()
        if len(sims):
            weights[sims] = sim_weight
            counts = self.nfq.patterns.counts[0, :int(self.nfq.patterns.rows[0])]
            simulated = self.nfq.patterns.of_sources(0, sims)
            sim_mass = float(counts[simulated].sum()) * sim_weight
            real_mass = float(counts[~simulated].sum())
            if real_mass > 0 and sim_mass > 0 and sim_mass / (sim_mass + real_mass) > 1 - s.real_share:
                weights[sims] *= (1 - s.real_share) / s.real_share * real_mass / sim_mass
        self.nfq.source_weights = None if bool((weights == 1).all()) else weights

    def rows_by_kind(self, drawn: torch.Tensor | None = None) -> dict[str, int]:
        """Distinct rows the fit holds, per kind of source (lane 0; every lane holds the same); or, given
        the row indices of lane 0's last draw (``NFQ.last_draw[0]``), the rows that draw took, per kind."""
        patterns, used = self.nfq.patterns, int(self.nfq.patterns.rows[0])
        source = patterns.source[0, :used] if drawn is None else patterns.source[0][drawn]
        sims = patterns.of_sources(0, self._sim_sources(), drawn)
        return {"sim": int(sims.sum()), "hint": int((source == 0).sum()), "real": int((~sims & (source != 0)).sum())}


def newest_sim_batches(headers: list[wire.BatchHeader], sim_rows: int) -> list[bool]:
    """Every real batch, and the newest simulated ones up to ``sim_rows`` rows (0: all)."""
    kept = [actor_source(h.actor) != "sim" for h in headers]
    taken = 0
    for index in reversed(range(len(headers))):
        if not kept[index] and (not sim_rows or taken < sim_rows):
            kept[index] = True
            taken += headers[index].count
    return kept
