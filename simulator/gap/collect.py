"""Recordings from a plant, in the golf-cart format, collected by one of three kinds of policy.

| policy  | what it does                                                                          |
|---------|---------------------------------------------------------------------------------------|
| random  | random actions held 1-3 steps; past a per-episode command bound (0.3-0.6) it ramps back |
| nfq     | a greedy NFQ policy, learned on another plant, with epsilon-random actions            |
| pd      | a PD controller toward a random target per episode, with random gains                 |

Recorded as the cart records: two "sessions", each one wheel whose episodes follow one another.
Between episodes the wheel is driven to the next start (uniform in [-0.5, 0.5]) as the hardware
actor drives it (a ramped command toward it, at most 0.7, then ramped to 0 and half a second at
rest: ``Repositioning``), so an episode starts with whatever that move left in the wheel (the
tyres twisted the way it came, the cut-out's level decayed), as on the cart, and as the
diagnosis's rollouts assume (``simulator.plant.fidelity``). Each session's first episode starts
from rest, untouched. Episodes end after 250 steps or in the forbidden set; a recording ends when
its ``episodes`` have ended and (``min_transitions``) enough of the cart's time is recorded.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.golfcart import Recording
from protocol.policy import QNetwork
from protocol.task import TaskSettings
from simulator.noise import WheelNoise
from simulator.dynamics import Dynamics, StepResult
from simulator.env import GolfCartVecEnv
from simulator.plant import PlantDynamics, PlantParams

POLICIES = ("random", "nfq", "pd")


@dataclass(frozen=True)
class CollectSettings:
    """How much is recorded, and how."""

    episodes: int = 60
    """Episodes recorded (all run side by side, one wheel each)."""
    epsilon: float = 0.2
    """Random-action probability of the nfq policy."""
    seed: int = 0
    min_transitions: int = 0
    """Go on with further episodes until at least this many transitions are recorded (a recording of
    the cart's time, not only of a number of episodes: a policy that runs into the forbidden set in a
    dozen steps leaves too few long episodes to judge 50-step predictions on)."""


SESSIONS = 2


def collect(params: PlantParams | Dynamics, policy: str, settings: CollectSettings, network: QNetwork | None = None,
            source: str = "plant") -> Recording:
    """``settings.episodes`` episodes of ``params`` (or of a Dynamics of two wheels with
    ``wheel_positions``, e.g. ``otherplant.OtherPlant``) under ``policy`` (``network``: the Q network for nfq)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown collection policy '{policy}'; known: {', '.join(POLICIES)}")
    rng = np.random.default_rng(settings.seed)
    n, task = SESSIONS, TaskSettings()
    plant = PlantDynamics(params, n=n, seed=settings.seed) if isinstance(params, PlantParams) else params
    env = GolfCartVecEnv(Repositioning(plant), n=n, task=task, seed=settings.seed)
    state = env.reset()
    per_session = np.array([settings.episodes // n + (i < settings.episodes % n) for i in range(n)])
    min_rows = -(-settings.min_transitions // n)  # per session, rounded up
    recorded = np.zeros(n, dtype=np.int64)
    episode = np.zeros(n, dtype=np.int64)
    choose, renew = _policy(policy, n, rng, settings, network)
    rows: dict[str, list] = {k: [] for k in ("pos", "vel", "voltage", "action", "cost", "next_pos", "next_vel",
                                             "next_voltage", "failed", "episode", "step", "session")}
    live = (per_session > 0) | (min_rows > 0)
    while live.any():
        steps = env.steps.copy()
        action = choose(np.column_stack([state, env.pending]), steps)  # FEATURES order
        nxt, cost, terminated, truncated, _ = env.step(np.where(live, action, 0))
        for name, value in (("pos", state[:, 0]), ("vel", state[:, 1]), ("voltage", state[:, 2]), ("action", action),
                            ("cost", cost), ("next_pos", nxt[:, 0]), ("next_vel", nxt[:, 1]),
                            ("next_voltage", nxt[:, 2]), ("failed", terminated), ("episode", episode),
                            ("step", steps), ("session", np.arange(n))):
            rows[name].append(np.asarray(value)[live])
        state = nxt
        recorded += live
        ended = np.flatnonzero(live & (terminated | truncated))
        episode[ended] += 1
        more = (episode[ended] < per_session[ended]) | (recorded[ended] < min_rows)  # decided at an episode's end
        again, stop = ended[more], ended[~more]
        if again.size:
            starts = env.rng.uniform(-task.start_range, task.start_range, again.size)
            state[again] = env.reset_wheels(again, starts)
            renew(again)
        live[stop] = False
    columns = {name: np.concatenate(values) for name, values in rows.items()}
    order = np.lexsort((columns["step"], columns["episode"], columns["session"]))
    columns = {name: values[order] for name, values in columns.items()}
    session = columns.pop("session").astype(np.int16)
    return Recording(**{k: v.astype(_DTYPES.get(k, np.float64)) for k, v in columns.items()}, session=session,
                     sources=tuple(f"{source}_{chr(ord('a') + i)}.npz" for i in range(n)))


class Repositioning(Dynamics):
    """A plant whose wheels, once they have run an episode, are driven to the next start as the
    hardware actor drives the cart (``actor.environments.RepositionSettings``): a command ramped by
    0.1 a step toward ``side * min(0.7, max(0.3, 4 * error))`` until within 0.02 rev or past the
    start, then ramped to 0 and held for ``settle_steps``. A wheel's first reset puts it at rest."""

    def __init__(self, inner: Dynamics, settle_steps: int = 25, max_steps: int = 400):
        self.inner, self.settle_steps, self.max_steps = inner, settle_steps, max_steps
        self.started = np.zeros(inner.n, dtype=bool)

    def reset(self, index: np.ndarray, pos: np.ndarray, noise: WheelNoise) -> None:
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        pos = np.broadcast_to(np.asarray(pos, dtype=np.float64), index.shape)
        fresh = ~self.started[index]
        if fresh.any():
            self.inner.reset(index[fresh], pos[fresh], noise)
        if (~fresh).any():
            self._approach(index[~fresh], pos[~fresh])
        self.started[index] = True

    def _approach(self, index: np.ndarray, targets: np.ndarray) -> None:
        where = self.inner.wheel_positions(index)
        side = np.sign(targets - where)
        command, velocity = np.zeros(len(index)), np.zeros(len(index))
        driving, settle = np.ones(len(index), dtype=bool), np.zeros(len(index), dtype=int)
        for _ in range(self.max_steps):
            error = targets - where
            driving &= (np.abs(error) >= 0.02) & (np.sign(error) == side)
            wanted = np.where(driving, side * np.minimum(0.7, np.maximum(0.3, 4.0 * np.abs(error))), 0.0)
            command = np.round(np.clip(wanted, command - 0.1, command + 0.1), 1) + 0.0
            settle = np.where(~driving & (command == 0.0), settle + 1, 0)
            if (settle > self.settle_steps).all():
                break
            result = self.inner.step(np.column_stack([where, velocity, command]), np.zeros(len(index)), index)
            velocity, where = result.next_vel, result.next_pos

    def step(self, states: np.ndarray, actions: np.ndarray, index: np.ndarray) -> StepResult:
        return self.inner.step(states, actions, index)


_DTYPES = {"action": np.int8, "failed": bool, "episode": np.int32, "step": np.int32}


def _policy(policy: str, n: int, rng: np.random.Generator, settings: CollectSettings, network: QNetwork | None):
    """``(choose(rows, steps), renew(wheels))``: actions for (n, 4) rows in ``protocol.policy.FEATURES``
    order, and a new episode's draws (bound, target, gains) for some wheels."""
    if policy == "random":
        action = rng.integers(0, 2, n)
        hold = rng.integers(1, 4, n)
        bound = rng.uniform(0.3, 0.6, n)  # a safety bound, as exploration on the hardware would have

        def choose(state, steps):
            nonlocal action, hold
            hold -= 1
            renew = hold <= 0
            action = np.where(renew, rng.integers(0, 2, n), action)
            hold = np.where(renew, rng.integers(1, 4, n), hold)
            too_far = np.abs(state[:, 2]) >= bound
            return np.where(too_far, (state[:, 2] < 0).astype(int), action)

        def renew(wheels):
            bound[wheels] = rng.uniform(0.3, 0.6, len(wheels))
        return choose, renew
    if policy == "pd":
        target = rng.uniform(-0.4, 0.4, n)
        kp, kd = rng.uniform(1.5, 4.0, n), rng.uniform(10.0, 60.0, n)

        def choose(state, steps):
            desired = np.clip(kp * (target - state[:, 0]) - kd * state[:, 1], -1.0, 1.0)
            return (desired > state[:, 2]).astype(int)

        def renew(wheels):
            target[wheels] = rng.uniform(-0.4, 0.4, len(wheels))
            kp[wheels], kd[wheels] = rng.uniform(1.5, 4.0, len(wheels)), rng.uniform(10.0, 60.0, len(wheels))
        return choose, renew
    if network is None:
        raise ValueError("the nfq collection policy needs a Q network")
    greedy = network.policy()

    def choose(state, steps):
        action = greedy(state[None, :, greedy.columns])[0]
        explore = rng.random(n) < settings.epsilon
        return np.where(explore, rng.integers(0, 2, n), action)
    return choose, lambda wheels: None
