"""The actor loop: act with the newest policy, write every transition to the ring. One loop for
the cart and for simulators (``actor.environments``).

Each step: take a new snapshot from the slot if one came (the courier decoded and checked it;
here it is only read back from its compact form, ``actor.compact``: one that is not whole, or not
newer than the one in use, is refused and the old one kept), choose
epsilon-greedy actions with the numpy policy, step the environment, write the transitions into
the ring. Nothing here waits on the network, the learner or a log: the courier does all that on
the far side of the ring. Between episodes each wheel starts again from where the learner's
directions say (``Snapshot.directions``); before the first snapshot it acts at random from
uniform starts.

Pacing (simulators; the cart is paced by its own clock):

| pace       | meaning                                                                     |
|------------|-----------------------------------------------------------------------------|
| free       | as fast as the machine steps                                                |
| realtime   | one step per 20 ms, on an absolute schedule                                 |
| snapshot   | at most ``episodes_per_snapshot`` episodes per wheel on one snapshot version; |
|            | then wait for a newer one, for ``pace_timeout_s`` at most (a learner that is gone does not stop the actor) |
"""

from __future__ import annotations

import logging
import time
import typing
from dataclasses import dataclass
from typing import Annotated, Callable, Literal

import msgspec
import numpy as np

from actor import compact
from actor.environments import DeviceLost, StepOutcome
from actor.ring import (
    HEARTBEAT_NS,
    IN_USE,
    REFUSED,
    ROW,
    STOPPED,
    SWITCH_LATENCY_US,
    SWITCHES,
    PolicySlot,
    RingWriter,
    SharedBlock,
)
from protocol import wire
from protocol.policy import GreedyPolicy
from protocol.task import TaskSettings

log = logging.getLogger(__name__)

Pace = Literal["free", "realtime", "snapshot"]
PACES: tuple[str, ...] = typing.get_args(Pace)


@dataclass(frozen=True)
class LoopSettings:
    """How an actor loop paces itself and acts before it has a snapshot (``pace`` and
    ``episodes_per_snapshot`` are flags of ``dcmotor sim-actor``; the cart's loop runs 'free', its
    device is its clock)."""

    pace: Pace = "snapshot"
    """free: as fast as possible; realtime: 50 Hz; snapshot: one episode per wheel per snapshot
    version, so the learner stays current."""
    episodes_per_snapshot: Annotated[int, msgspec.Meta(ge=1)] = 1
    """With pace 'snapshot': episodes each wheel may start on one snapshot version."""
    pace_timeout_s: float = 2.0
    """With pace 'snapshot': how long to wait for a newer snapshot before going on with the old."""
    block_when_full: bool = True
    """Wait for room in the ring (simulators) rather than overwrite unread rows (the cart never waits)."""
    initial_epsilon: float = 1.0
    """Exploration before the first snapshot (1: random actions)."""

    def __post_init__(self) -> None:
        if self.pace not in PACES:
            raise ValueError(f"pace must be one of {', '.join(PACES)}, got {self.pace!r}")
        if self.episodes_per_snapshot < 1 or not self.pace_timeout_s > 0:
            raise ValueError("episodes_per_snapshot must be >= 1 and pace_timeout_s > 0")


class ActorLoop:
    """Runs episodes on every wheel of ``env``; transitions go to ``block``'s ring."""

    def __init__(self, env, block: SharedBlock, task: TaskSettings = TaskSettings(),
                 settings: LoopSettings = LoopSettings(), seed: int | None = None):
        self.env, self.task, self.settings = env, task, settings
        self.block = block
        self.writer = RingWriter(block)
        self.slot = PolicySlot(block)
        self.rng = np.random.default_rng(seed)
        n = env.n
        self.policy: GreedyPolicy | None = None
        self.version = 0
        self.directions = wire.Directions(settings.initial_epsilon, "uniform", task.start_range)
        self.episode = np.full(n, -1, dtype=np.int64)
        self.step_index = np.zeros(n, dtype=np.int64)
        self.epsilon = np.ones(n)
        self.start = np.zeros(n)
        self.waiting = np.zeros(n, dtype=bool)
        self.next_episode = 0
        self.episodes_done = 0
        self.refused = 0
        self._started_on_version = 0
        self._version_since = time.monotonic()
        self._rows = np.zeros(n, dtype=ROW)
        self._should_stop: Callable[[], bool] = lambda: False
        self.on_episode_boundary: Callable[[], None] | None = None
        """Called before wheels start new episodes (the hardware actor checks on its courier)."""

    # -- the policy ------------------------------------------------------------------------

    def poll_snapshot(self) -> bool:
        """Take a newer snapshot from the slot; True if the policy changed."""
        payload = self.slot.poll()
        if payload is None:
            return False
        try:
            taken = compact.unpack(payload, newer_than=self.version)
        except compact.CompactFormError as error:
            self.refused += 1
            self.block.header[REFUSED] = self.refused
            log.warning("refused a snapshot, keeping version %d: %s", self.version, error)
            return False
        self.policy, self.version, self.directions = taken.policy, taken.version, taken.directions
        self.block.header[IN_USE] = self.version
        self.block.header[SWITCH_LATENCY_US] = int(max(time.time() - taken.t_wall, 0.0) * 1e6)
        self.block.header[SWITCHES] += 1
        self._started_on_version, self._version_since = 0, time.monotonic()
        return True

    def act(self, states: np.ndarray) -> np.ndarray:
        """Epsilon-greedy actions for (n, 4) states (each wheel with its episode's epsilon)."""
        n = len(states)
        random_actions = self.rng.integers(0, 2, n)
        if self.policy is None:
            return random_actions
        greedy = self.policy(states[None, :, self.policy.columns])[0]
        return np.where(self.rng.random(n) < self.epsilon, random_actions, greedy)

    # -- episodes --------------------------------------------------------------------------

    def _draw_starts(self, k: int) -> np.ndarray:
        d, limit = self.directions, self.task.start_range
        if d.start_rule == "gaussian":
            return np.clip(self.rng.normal(0.0, d.start_width, k), -limit, limit)
        width = min(d.start_width, limit)
        return self.rng.uniform(-width, width, k)

    def _may_start(self) -> bool:
        s = self.settings
        if s.pace != "snapshot" or self.policy is None:
            return True
        within = self._started_on_version < s.episodes_per_snapshot * self.env.n
        return within or time.monotonic() - self._version_since > s.pace_timeout_s

    def _begin(self, wheels: np.ndarray) -> None:
        if self.on_episode_boundary is not None:
            self.on_episode_boundary()
        if not self._may_start():
            self.waiting[wheels] = True
            return
        k = len(wheels)
        starts = self._draw_starts(k)
        self.env.begin(wheels, starts)
        self.episode[wheels] = np.arange(self.next_episode, self.next_episode + k)
        self.next_episode += k
        self.step_index[wheels] = 0
        self.epsilon[wheels] = self.directions.epsilon if self.policy is not None else self.settings.initial_epsilon
        self.start[wheels] = starts
        self.waiting[wheels] = False
        self._started_on_version += k

    # -- the loop --------------------------------------------------------------------------

    def run(self, should_stop: Callable[[], bool], max_episodes: int | None = None) -> None:
        """Act until ``should_stop()`` or ``max_episodes`` have ended; open episodes are then aborted."""
        env = self.env
        period_s = self.task.control_period_s
        self._should_stop = should_stop
        self.poll_snapshot()
        next_tick = time.monotonic()
        fresh_start = True
        try:
            while not should_stop() and (max_episodes is None or self.episodes_done < max_episodes):
                try:
                    if fresh_start:
                        fresh_start = False
                        self._begin(np.arange(env.n))
                    next_tick = self._one_step(next_tick, period_s)
                except DeviceLost as lost:
                    log.error("device lost: %s; open episodes aborted, recovering", lost)
                    self.writer.abort_below(self.next_episode)
                    self.waiting[:] = False
                    if not env.recover(should_stop, lost):
                        break
                    fresh_start = True
        finally:
            self.writer.abort_below(self.next_episode)
            self.block.header[STOPPED] = 1

    def _one_step(self, next_tick: float, period_s: float) -> float:
        """Poll the slot, start waiting wheels, one step of the running ones; the next tick."""
        env, settings = self.env, self.settings
        if self.poll_snapshot() and self.waiting.any():
            self._begin(np.flatnonzero(self.waiting))
        live = env.running() & ~self.waiting
        if not live.any():
            if self.waiting.any() and self._may_start():
                self._begin(np.flatnonzero(self.waiting))
            else:
                time.sleep(0.001)
            return next_tick
        if settings.pace == "realtime":
            next_tick += period_s
            delay = next_tick - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                next_tick = time.monotonic()
        states = env.states()
        actions = self.act(states)
        outcome = env.step(actions)
        self._record(live, states, actions, outcome)
        finished = np.flatnonzero(live & (outcome.end != 0))
        if finished.size:
            self.episodes_done += finished.size
            self._begin(finished)
        return next_tick

    def _record(self, live: np.ndarray, states: np.ndarray, actions: np.ndarray, outcome: StepOutcome) -> None:
        rows = self._rows[:int(live.sum())] if not live.all() else self._rows
        index = np.flatnonzero(live) if not live.all() else slice(None)
        now_mono, now_wall = time.monotonic(), time.time()
        rows["episode"] = self.episode[index]
        rows["step"] = self.step_index[index]
        rows["t_monotonic"] = now_mono
        rows["t_wall"] = now_wall
        rows["state"] = states[index]
        rows["action"] = actions[index]
        rows["command"] = outcome.command[index]
        rows["cost"] = outcome.costs[index]
        rows["next_state"] = outcome.next_states[index]
        rows["end"] = outcome.end[index]
        rows["policy_version"] = self.version
        rows["period_ms"] = outcome.period_ms[index]
        rows["reply_ms"] = outcome.reply_ms[index]
        rows["device_reply_ms"] = outcome.device_reply_ms[index]
        rows["late"] = outcome.late[index]
        rows["epsilon"] = self.epsilon[index]
        rows["start_requested"] = self.start[index]
        self.step_index[index] += 1
        if self.settings.block_when_full:
            while self.writer.room() < len(rows) and not self._should_stop():
                time.sleep(0.001)
        self.writer.write(rows)
        self.block.header[HEARTBEAT_NS] = time.monotonic_ns()
