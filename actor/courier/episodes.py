"""Episode accounting from the rows: which episodes are open, how each ended, the Episode messages.

The loop writes no episode summaries; the courier reads them off the rows it sends. A row opens
its episode (its first sequence number, start, requested start, exploration rate), adds its
cost, and a row with an end code closes it. An episode still open when the loop raises
``ABORTED`` past it (device lost, shutdown) ends as 'aborted'.

| end          | success                                                   | counted in ``episodes`` |
|--------------|-----------------------------------------------------------|-------------------------|
| time_limit   | the last state is in the goal set (``protocol.task.is_goal``) | yes                 |
| forbidden    | no                                                        | yes                     |
| aborted      | no                                                        | no                      |

Episode numbers on the wire are the loop's own plus ``episode_base`` (after the journal's last,
so that they never repeat across the actor's restarts).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from actor.courier.publisher import Publisher
from protocol import wire
from protocol.task import TaskSettings, is_goal


@dataclass
class OpenEpisode:
    first_seq: int
    start_actual: float
    start_requested: float
    epsilon: float
    steps: int = 0
    cost: float = 0.0
    policy_version: int = 0


class EpisodeBook:
    """The episodes of one actor, followed row by row; each that ends is published once."""

    def __init__(self, actor: str, episode_base: int, publisher: Publisher, task: TaskSettings = TaskSettings()):
        self.actor, self.episode_base, self.publisher, self.task = actor, episode_base, publisher, task
        self.open: dict[int, OpenEpisode] = {}
        self.episodes = self.successes = 0
        self.log: list[tuple[int, float, float]] = []
        """(wire episode number, success, cost) of each ended episode, until telemetry takes them."""
        self._aborted_seen = 0

    def follow(self, rows: np.ndarray, first_seq: int) -> None:
        """The rows of one batch (the loop's episode numbers), numbered from ``first_seq``.

        Whole columns at a time, with Python work per episode, not per row: a free-running
        simulator's batch holds a thousand rows of a dozen episodes, and its courier shares the
        GIL with the loop that makes them."""
        if len(rows) == 0:
            return
        locals_, first, inverse = np.unique(rows["episode"], return_index=True, return_inverse=True)
        steps = np.bincount(inverse, minlength=len(locals_))
        costs = np.bincount(inverse, weights=rows["cost"], minlength=len(locals_))
        last = np.zeros(len(locals_), dtype=np.intp)
        np.maximum.at(last, inverse, np.arange(len(rows)))
        for k in np.argsort(first, kind="stable"):  # in the order the episodes appear
            local, i = int(locals_[k]), int(first[k])
            episode = self.open.get(local)
            if episode is None:
                row = rows[i]
                episode = self.open[local] = OpenEpisode(first_seq + i, float(row["state"][0]),
                                                         float(row["start_requested"]), float(row["epsilon"]))
            episode.steps += int(steps[k])
            episode.cost += float(costs[k])
            episode.policy_version = int(rows["policy_version"][last[k]])
        for i in np.flatnonzero(rows["end"]):  # each episode that ended, in the order they ended
            row = rows[i]
            success = bool(row["end"] == wire.END_CODES["time_limit"]
                           and is_goal(row["next_state"][0], row["next_state"][1], self.task))
            self.finish(int(row["episode"]), wire.END_NAMES[int(row["end"])], success)

    def close_aborted(self, aborted: int) -> None:
        """Every open episode below ``aborted`` (the ring's ``ABORTED`` word) ends as 'aborted'."""
        if aborted != self._aborted_seen:
            self._aborted_seen = aborted
            for local in [e for e in self.open if e < aborted]:
                self.finish(local, "aborted", False)

    def finish(self, local: int, end: str, success: bool) -> None:
        episode = self.open.pop(local)
        message = wire.Episode(self.actor, local + self.episode_base, episode.steps, episode.cost, success,
                               episode.start_requested, episode.start_actual, min(max(episode.epsilon, 0.0), 1.0),
                               episode.policy_version, end, episode.first_seq, time.time())
        self.publisher.put(wire.encode(message))
        if end != "aborted":
            self.episodes += 1
            self.successes += success
        self.log.append((local + self.episode_base, float(success), episode.cost))

    def take_log(self) -> list[tuple[int, float, float]]:
        log, self.log = self.log, []
        return log

    def figures(self) -> dict[str, float]:
        return {"episodes": self.episodes, "successes": self.successes}
