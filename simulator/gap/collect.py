"""Recordings from a plant, in the golf-cart format, collected by one of three kinds of policy.

| policy  | what it does                                                                          |
|---------|---------------------------------------------------------------------------------------|
| random  | random actions held 1-3 steps; past a per-episode command bound (0.3-0.6) it ramps back |
| nfq     | a greedy NFQ policy, learned on another plant, with epsilon-random actions            |
| pd      | a PD controller toward a random target per episode, with random gains                 |

Episodes start at rest at a uniform position in [-0.5, 0.5], as on the cart, and end after 250
steps or in the forbidden set. Every second half of the episodes is a second "session".
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from protocol.golfcart import Recording
from protocol.policy import QNetwork
from protocol.task import TaskSettings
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


def collect(params: PlantParams, policy: str, settings: CollectSettings, network: QNetwork | None = None,
            source: str = "plant") -> Recording:
    """``settings.episodes`` episodes of ``params`` under ``policy`` (``network``: the Q network for nfq)."""
    if policy not in POLICIES:
        raise ValueError(f"unknown collection policy '{policy}'; known: {', '.join(POLICIES)}")
    rng = np.random.default_rng(settings.seed)
    n, task = settings.episodes, TaskSettings()
    env = GolfCartVecEnv(PlantDynamics(params, n=n, seed=settings.seed), n=n, task=task, seed=settings.seed)
    state = env.reset()
    choose = _policy(policy, n, rng, settings, network)
    rows: dict[str, list] = {k: [] for k in ("pos", "vel", "voltage", "action", "cost", "next_pos", "next_vel",
                                             "next_voltage", "failed", "episode", "step")}
    for step in range(task.episode_steps):
        live = ~env.done
        if not live.any():
            break
        action = choose(np.column_stack([state, env.pending]), step)  # FEATURES order
        nxt, cost, terminated, _, _ = env.step(action)
        for name, value in (("pos", state[:, 0]), ("vel", state[:, 1]), ("voltage", state[:, 2]), ("action", action),
                            ("cost", cost), ("next_pos", nxt[:, 0]), ("next_vel", nxt[:, 1]),
                            ("next_voltage", nxt[:, 2]), ("failed", terminated), ("episode", np.arange(n)),
                            ("step", np.full(n, step))):
            rows[name].append(np.asarray(value)[live])
        state = nxt
    columns = {name: np.concatenate(values) for name, values in rows.items()}
    order = np.lexsort((columns["step"], columns["episode"]))
    columns = {name: values[order] for name, values in columns.items()}
    session = (columns["episode"] >= n // 2).astype(np.int16)
    columns["episode"] = np.where(session == 1, columns["episode"] - n // 2, columns["episode"]).astype(np.int32)
    return Recording(**{k: v.astype(_DTYPES.get(k, np.float64)) for k, v in columns.items()}, session=session,
                       sources=(f"{source}_a.npz", f"{source}_b.npz"))


_DTYPES = {"action": np.int8, "failed": bool, "episode": np.int32, "step": np.int32}


def _policy(policy: str, n: int, rng: np.random.Generator, settings: CollectSettings, network: QNetwork | None):
    """``choose(rows, step)``: actions for (n, 4) rows in ``protocol.policy.FEATURES`` order."""
    if policy == "random":
        action = rng.integers(0, 2, n)
        hold = rng.integers(1, 4, n)
        bound = rng.uniform(0.3, 0.6, n)  # a safety bound, as exploration on the hardware would have

        def choose(state, step):
            nonlocal action, hold
            hold -= 1
            renew = hold <= 0
            action = np.where(renew, rng.integers(0, 2, n), action)
            hold = np.where(renew, rng.integers(1, 4, n), hold)
            too_far = np.abs(state[:, 2]) >= bound
            return np.where(too_far, (state[:, 2] < 0).astype(int), action)
        return choose
    if policy == "pd":
        target = rng.uniform(-0.4, 0.4, n)
        kp, kd = rng.uniform(1.5, 4.0, n), rng.uniform(10.0, 60.0, n)

        def choose(state, step):
            desired = np.clip(kp * (target - state[:, 0]) - kd * state[:, 1], -1.0, 1.0)
            return (desired > state[:, 2]).astype(int)
        return choose
    if network is None:
        raise ValueError("the nfq collection policy needs a Q network")
    greedy = network.policy()

    def choose(state, step):
        action = greedy(state[None, :, greedy.columns])[0]
        explore = rng.random(n) < settings.epsilon
        return np.where(explore, rng.integers(0, 2, n), action)
    return choose
