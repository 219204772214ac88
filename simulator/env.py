"""Golf-cart steering environments over any ``Dynamics`` (1-NN or physics plant).

| item        | value                                                                         |
|-------------|-------------------------------------------------------------------------------|
| observation | Box(3): pos (error to target, rev), vel (rev/step), voltage (applied, [-1, 1]) |
| action      | Discrete(2): 0 ramps the command down by 0.1, 1 ramps it up by 0.1            |
| reward      | minus the task cost: 0 goal, -1 forbidden, -0.001 (-0.002 moving away) else  |
| start       | at rest (vel 0, voltage 0) at a position uniform in [-0.5, 0.5] (or given)   |
| terminated  | the wheel entered the forbidden set (|pos| > 0.7 or |vel| > 0.04)             |
| truncated   | after 250 steps                                                              |
| info        | cost, goal (in the goal set), distance (to the nearest recorded state, 1-NN)  |

The actuation delay of the hardware is part of the environment: the voltage a state shows
is applied over the coming step, and the command an action sets is applied one step later.

``GolfCartVecEnv`` steps many wheels in one call (numpy arrays in and out);
``GolfCartEnv`` is the Gymnasium single-wheel view of it.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from protocol.task import TaskSettings, classify, classify_one, ramp, ramp_one
from simulator.dynamics import Dynamics
from simulator.noise import WheelNoise


class GolfCartVecEnv:
    """``n`` independent wheels stepped together; finished wheels stay put until reset.

    ``rng`` draws the starts ``reset`` is not given; a stochastic simulator draws wheel ``i``'s noise
    from its own stream (``simulator.noise``), seeded by ``(seed, noise_keys[i])`` (default: ``i``), so
    a wheel's episode never depends on the wheels beside it.
    """

    def __init__(self, dynamics: Dynamics, n: int = 1, task: TaskSettings = TaskSettings(), seed: int | None = None,
                 noise_keys: np.ndarray | None = None):
        if n < 1:
            raise ValueError(f"GolfCartVecEnv needs n >= 1 wheels, got {n}")
        self.dynamics = dynamics
        self.n = n
        self.task = task
        self._noise_keys = np.arange(n) if noise_keys is None else np.asarray(noise_keys)
        if self._noise_keys.shape != (n,):
            raise ValueError(f"GolfCartVecEnv: noise_keys must hold one key per wheel ({n}), got shape "
                             f"{self._noise_keys.shape}")
        self.rng = np.random.default_rng(seed)
        self.noise = WheelNoise(seed, self._noise_keys)
        self._index = np.arange(n)
        self.state = np.zeros((n, 3))
        """(n, 3) observation: error to target, velocity, applied voltage."""
        self.pending = np.zeros(n)
        """The command sent last step, applied from the next step on."""
        self.steps = np.zeros(n, dtype=np.int64)
        self.done = np.ones(n, dtype=bool)

    def reset(self, seed: int | None = None, starts: np.ndarray | None = None) -> np.ndarray:
        """Every wheel at rest with zero command, at ``starts`` (errors to target) or uniform ones."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
            self.noise = WheelNoise(seed, self._noise_keys)
        if starts is None:
            starts = self.rng.uniform(-self.task.start_range, self.task.start_range, self.n)
        starts = np.broadcast_to(np.asarray(starts, dtype=np.float64), (self.n,))
        self.state = np.zeros((self.n, 3))
        self.state[:, 0] = starts
        self.pending = np.zeros(self.n)
        self.steps = np.zeros(self.n, dtype=np.int64)
        self.done = np.zeros(self.n, dtype=bool)
        self.dynamics.reset(self._index, starts + self.task.target, self.noise)
        return self.state.copy()

    def reset_wheels(self, index: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Start new episodes on some wheels only (the others go on); returns their observations."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        starts = np.broadcast_to(np.asarray(starts, dtype=np.float64), index.shape)
        self.state[index] = 0.0
        self.state[index, 0] = starts
        self.pending[index] = 0.0
        self.steps[index] = 0
        self.done[index] = False
        self.dynamics.reset(self._index[index], starts + self.task.target, self.noise)
        return self.state[index].copy()

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """Advance live wheels; returns (obs, cost, terminated, truncated, info) arrays of length n."""
        actions = np.asarray(actions, dtype=np.int64).reshape(-1)
        if actions.shape != (self.n,):
            raise ValueError(f"GolfCartVecEnv.step: expected {self.n} actions, got {actions.shape[0]}")
        if (actions >> 1).any():  # zero exactly for actions 0 and 1
            raise ValueError(f"GolfCartVecEnv.step: actions must be 0 or 1, got {np.unique(actions)}")
        if self.n == 1 and not self.done[0]:
            return self._step_one(actions)
        live = ~self.done
        # all wheels running is the common case: plain slices instead of index arrays
        idx = slice(None) if live.all() else np.flatnonzero(live)
        cost = np.zeros(self.n)
        distance = np.zeros(self.n)
        terminated = np.zeros(self.n, dtype=bool)
        truncated = np.zeros(self.n, dtype=bool)
        goal = np.zeros(self.n, dtype=bool)
        if isinstance(idx, slice) or idx.size:
            absolute = self.state[idx]
            if self.task.target:
                absolute = absolute.copy()
                absolute[:, 0] += self.task.target
            result = self.dynamics.step(absolute, actions[idx], self._index[idx])
            next_pos = result.next_pos - self.task.target
            next_voltage = self.pending[idx].copy()  # a slice is a view: the ramp below must not change it
            self.pending[idx] = ramp(next_voltage, actions[idx], self.task)
            self.state[idx, 0] = next_pos
            self.state[idx, 1] = result.next_vel
            self.state[idx, 2] = next_voltage
            self.steps[idx] += 1
            cost[idx], terminated[idx], goal[idx] = classify(next_pos, result.next_vel, next_voltage, self.task)
            distance[idx] = result.distance
            truncated[idx] = ~terminated[idx] & (self.steps[idx] >= self.task.episode_steps)
            self.done[idx] = terminated[idx] | truncated[idx]
        return self.state.copy(), cost, terminated, truncated, {"distance": distance, "goal": goal}

    def _step_one(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, np.ndarray]]:
        """``step`` for a single running wheel in plain floats: a tenth of the numpy overhead."""
        task = self.task
        absolute = self.state if not task.target else self.state + np.array([task.target, 0.0, 0.0])
        result = self.dynamics.step(absolute, actions, self._index)
        next_pos = float(result.next_pos[0]) - task.target
        next_vel = float(result.next_vel[0])
        next_voltage = float(self.pending[0])
        self.pending[0] = ramp_one(next_voltage, int(actions[0]), task)
        self.state[0] = (next_pos, next_vel, next_voltage)
        self.steps[0] += 1
        cost, terminated, goal = classify_one(next_pos, next_vel, next_voltage, task)
        truncated = not terminated and self.steps[0] >= task.episode_steps
        self.done[0] = terminated or truncated
        return (self.state.copy(), np.array([cost]), np.array([terminated]), np.array([truncated]),
                {"distance": np.array([float(result.distance[0])]), "goal": np.array([goal])})


class GolfCartEnv(gym.Env):
    """Gymnasium view of one wheel: ``reset(seed=..., options={'start': pos})``, ``step(a)``."""

    metadata = {"render_modes": []}

    def __init__(self, dynamics: Dynamics, task: TaskSettings = TaskSettings()):
        self.task = task
        self._vec = GolfCartVecEnv(dynamics, 1, task)
        # Beyond these the episode has long ended: the forbidden set bounds pos and vel.
        high = np.array([2.0 + abs(task.target), 1.0, task.max_voltage])
        self.observation_space = gym.spaces.Box(-high, high, dtype=np.float64)
        self.action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        unknown = set(options) - {"start"}
        if unknown:
            raise ValueError(f"GolfCartEnv.reset: unknown option(s) {sorted(unknown)}; known: ['start']")
        start = options.get("start")
        if start is None:
            start = self.np_random.uniform(-self.task.start_range, self.task.start_range)
        obs = self._vec.reset(seed=None if seed is None else int(self.np_random.integers(2**63)), starts=start)
        return obs[0], {"distance": 0.0}

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"GolfCartEnv.step: action must be 0 or 1, got {action!r}")
        if self._vec.done[0]:
            raise RuntimeError("GolfCartEnv.step called on a finished episode; call reset() first")
        obs, cost, terminated, truncated, info = self._vec.step(np.array([action]))
        return (obs[0], -float(cost[0]), bool(terminated[0]), bool(truncated[0]),
                {"cost": float(cost[0]), "distance": float(info["distance"][0]), "goal": bool(info["goal"][0])})
