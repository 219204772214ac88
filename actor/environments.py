"""What an actor acts in: a simulator (many wheels per call) or the cart over its serial link.

Both give the actor loop the same view, n wheels with states in ``protocol.policy.FEATURES``
order (pos error, vel, voltage applied now, pending command) and one call per control step:

| method           | simulator (``SimEnvironment``)        | cart (``CartEnvironment``)                          |
|------------------|---------------------------------------|-----------------------------------------------------|
| ``begin(w, s)``  | reset wheels ``w`` at starts ``s``    | drive the wheel to the start, let it settle 0.5 s   |
| ``step(a)``      | one step of every running wheel       | wait for the next status (the clock), answer it     |
| ``stop()``       | nothing                               | command 0 and close the port                        |

The actuation delay is the task's (``protocol.task``): the command an action sets is sent in
answer to the *next* status, so the answer to a status is ready before the status arrives
and the policy runs in the ~19 ms after the answer. Entering the forbidden set answers 0 at
once instead. The cart's episodes end like the simulator's: forbidden (terminal) or 250 steps.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from actor.driver import CartError, CartLateReplyError
from protocol.task import TaskSettings, classify_one, is_forbidden, ramp_one
from protocol.wire import END_CODES

log = logging.getLogger(__name__)

FORBIDDEN, TIME_LIMIT = END_CODES["forbidden"], END_CODES["time_limit"]


class DeviceLost(RuntimeError):
    """The device went away mid-run (the cart's driver raised a ``CartError``); the motor has been
    commanded 0 where the port still worked."""


@dataclass
class StepOutcome:
    """One control step of every wheel (rows of wheels not running are left as they were)."""

    next_states: np.ndarray   # (n, 4)
    costs: np.ndarray         # (n,)
    end: np.ndarray           # (n,) END_CODES: 0 running on, 1 forbidden, 2 time limit
    command: np.ndarray       # (n,) the command sent this step
    period_ms: np.ndarray     # (n,) time since the previous step
    reply_ms: np.ndarray      # (n,) status received -> answer sent (the cart), else 0
    device_reply_ms: np.ndarray
    late: np.ndarray          # (n,) the step came late or statuses were skipped


class SimEnvironment:
    """``n`` simulated wheels over any ``simulator.dynamics.Dynamics``."""

    kind = "sim"

    def __init__(self, dynamics, n: int, task: TaskSettings, simulator: str, seed: int | None = None):
        from simulator.env import (
            GolfCartVecEnv,  # the actor's only simulator import, for sim actors
        )

        self.env = GolfCartVecEnv(dynamics, n, task, seed=seed)
        self.n, self.task, self.simulator = n, task, simulator
        self._last_step = np.full(n, time.monotonic())
        self._next_params = None  # a newer model of the cart, set by the courier's thread
        self.model_version = 0

    def use_model(self, model) -> str | None:
        """Run a ``protocol.wire.Model`` from the next step on (the courier's thread calls this; the
        swap happens in the loop's); None, or why it cannot be run (the model in use stays)."""
        from simulator.plant import ParamsError, PlantDynamics, params_from_document

        if not isinstance(self.env.dynamics, PlantDynamics):
            return f"a model message for a {self.simulator} simulator, which runs no plant"
        try:
            params = params_from_document(model.params, f"model version {model.version}")
        except ParamsError as error:
            return str(error)
        self._next_params = (params, model.version)
        return None

    def states(self) -> np.ndarray:
        return np.column_stack([self.env.state, self.env.pending])

    def begin(self, wheels: np.ndarray, starts: np.ndarray) -> np.ndarray:
        self.env.reset_wheels(wheels, starts)
        self._last_step[wheels] = time.monotonic()
        return self.states()[wheels]

    def running(self) -> np.ndarray:
        return ~self.env.done

    def step(self, actions: np.ndarray) -> StepOutcome:
        if self._next_params is not None:
            (params, version), self._next_params = self._next_params, None
            try:
                self.env.dynamics.set_params(params)
                self.model_version = version
            except ValueError as error:  # another latency: the wheels' command buffers would not fit
                log.warning("model version %d not run: %s", version, error)
        live = ~self.env.done
        _, cost, terminated, truncated, _ = self.env.step(actions)
        now = time.monotonic()
        period = np.where(live, (now - self._last_step) * 1e3, 0.0)
        self._last_step[live] = now
        end = np.where(terminated, FORBIDDEN, np.where(truncated, TIME_LIMIT, 0))
        zeros = np.zeros(self.n)
        return StepOutcome(self.states(), cost, end, self.env.pending.copy(), period, zeros, zeros, np.zeros(self.n, bool))

    def recover(self, should_stop, lost: DeviceLost) -> bool:
        return True

    def stop(self) -> None:
        pass


@dataclass(frozen=True)
class RepositionSettings:
    """How the cart is brought to an episode's start between episodes (as the authors did: a
    ramped drive toward the start, stop, settle half a second; the episode starts where the
    wheel came to rest, which is what its first state says)."""

    max_command: float = 0.7
    """Largest command of the first approach (the authors: 0.7); each further one uses less."""
    gain: float = 4.0
    """Command per revolution of error, before clipping."""
    kick: float = 0.3
    """Smallest command while off target; it grows while the wheel does not move (stiction)."""
    kick_growth: float = 0.02
    """Added to the kick per step the wheel stays still."""
    stop_within: float = 0.02
    """Stop driving this close to the start (or once past it), revolutions."""
    accept_within: float = 0.05
    """After settling, closer than this is good enough; otherwise approach again."""
    attempts: int = 4
    settle_s: float = 0.5
    """Time at command 0 before the episode starts."""
    timeout_s: float = 8.0
    """Give up and start where the wheel is after this long."""


class CartEnvironment:
    """One wheel behind a ``actor.driver.SerialCart``; its status frames are the clock."""

    kind = "real"
    simulator = "cart"
    n = 1

    def __init__(self, cart, task: TaskSettings, reposition: RepositionSettings = RepositionSettings()):
        self.cart, self.task, self.reposition = cart, task, reposition
        self._position = 0.0      # absolute, rev
        self._voltage = 0.0       # command applied now (sent at the previous status)
        self._pending = 0.0       # command sent at the last status (applied from the next)
        self._velocity = 0.0
        self._received_ns = 0
        self._steps = 0
        self.late_steps = 0
        self.statuses = 0
        self.between_steps: Callable[[], object] | None = None
        """Called after each status answered between episodes (repositioning, settling): the loop
        takes a new snapshot there (``ActorLoop.poll_snapshot``), not only at the next step."""

    # -- the exchange --------------------------------------------------------------------

    def connect(self) -> None:
        reading = self.cart.connect()  # the handshake answers its first clean status with 0
        self._position, self._received_ns = reading.position, reading.received_ns
        self._voltage = self._pending = self._velocity = 0.0

    def recover(self, should_stop, lost: DeviceLost) -> bool:
        """After a late answer, acknowledge the firmware's error; after anything else (or if that
        fails), reconnect with growing pauses. False if told to stop first."""
        if isinstance(lost.__cause__, CartLateReplyError) and self.cart.is_connected:
            try:
                reading = self.cart.acknowledge()
                self.cart.send_voltage(0.0)
                self._position, self._received_ns = reading.position, reading.received_ns
                self._voltage = self._pending = self._velocity = 0.0
                log.warning("%s: a late answer stopped the motor; acknowledged, going on", self.cart.port)
                return True
            except CartError as error:
                log.warning("%s: acknowledging failed (%s); reconnecting", self.cart.port, error)
        pause = 0.2
        while not should_stop():
            self.cart.disconnect()
            try:
                self.connect()
                log.info("%s: reconnected", self.cart.port)
                return True
            except CartError as error:
                log.warning("%s: reconnect failed (%s); next try in %.1f s", self.cart.port, error, pause)
            deadline = time.monotonic() + pause
            while time.monotonic() < deadline and not should_stop():
                time.sleep(0.05)
            pause = min(pause * 2, 5.0)
        return False

    def _exchange(self, command: float, in_episode: bool = False):
        """Wait for the next status and answer it with ``command`` (in an episode: 0 once the
        wheel is in the forbidden set). Returns (reading, command sent, velocity, period ms, reply ms)."""
        try:
            reading = self.cart.read_status()
            position = reading.position
            velocity = position - self._position
            if in_episode and is_forbidden(position - self.task.target, velocity, self.task):
                command = 0.0
            self.cart.send_voltage(command)
        except CartError as error:
            raise DeviceLost(str(error)) from error
        sent_ns = time.perf_counter_ns()
        if not in_episode and self.between_steps is not None:
            self.between_steps()  # answered already: the status's window is not what it spends
        period_ms = (reading.received_ns - self._received_ns) / 1e6
        self.statuses += 1
        self._position, self._received_ns = position, reading.received_ns
        self._voltage, self._pending = self._pending, command
        return reading, command, velocity, period_ms, (sent_ns - reading.received_ns) / 1e6

    def states(self) -> np.ndarray:
        return np.array([[self._position - self.task.target, self._velocity, self._voltage, self._pending]])

    def running(self) -> np.ndarray:
        return np.array([self._steps < self.task.episode_steps])

    def step(self, actions: np.ndarray) -> StepOutcome:
        command = ramp_one(self._pending, int(actions[0]), self.task)
        reading, sent, velocity, period_ms, reply_ms = self._exchange(command, in_episode=True)
        self._velocity = velocity
        self._steps += 1
        pos = self._position - self.task.target
        cost, forbidden, _ = classify_one(pos, velocity, self._voltage, self.task)
        end = FORBIDDEN if forbidden else TIME_LIMIT if self._steps >= self.task.episode_steps else 0
        late = reading.skipped_frames > 0 or period_ms > 1.25 * self.task.control_period_s * 1e3
        self.late_steps += bool(late)
        if end:
            self._steps = self.task.episode_steps  # nothing runs until begin()
        one = np.ones(1)
        return StepOutcome(self.states(), np.array([cost]), np.array([end]), np.array([sent]), one * period_ms,
                           one * reply_ms, one * reading.reply_ms, np.array([late]))

    # -- between episodes ------------------------------------------------------------------

    def begin(self, wheels: np.ndarray, starts: np.ndarray) -> np.ndarray:
        """Drive the wheel to the start (every status answered), command 0, settle; state 0."""
        settings, task = self.reposition, self.task
        target = float(starts[0]) + task.target
        deadline = time.monotonic() + settings.timeout_s
        for attempt in range(settings.attempts):
            error = target - self._position
            if abs(error) < settings.accept_within or time.monotonic() > deadline:
                break
            self._approach(target, settings.max_command * 0.75 ** attempt, deadline)
            self._settle()
        self._steps = 0
        return self.states()

    def _approach(self, target: float, limit: float, deadline: float) -> None:
        """Ramp toward the start until close to it or past it."""
        settings, task = self.reposition, self.task
        side = np.sign(target - self._position)
        kick, command = settings.kick, self._pending
        while time.monotonic() < deadline:
            error = target - self._position
            if abs(error) < settings.stop_within or np.sign(error) != side:
                return
            kick = kick + settings.kick_growth if abs(self._velocity) < 1e-4 else settings.kick
            wanted = side * min(limit, max(kick, settings.gain * abs(error)))
            if abs(self._position) > task.forbidden_pos - 0.05 and np.sign(wanted) == np.sign(self._position):
                return  # never push on toward the steering lock (back toward the centre is fine)
            command = _toward(command, float(wanted), task)
            _, _, self._velocity, _, _ = self._exchange(command)

    def _settle(self) -> None:
        """Ramp the command to 0, then hold 0 for ``settle_s``."""
        command = self._pending
        while command != 0.0:
            command = _toward(command, 0.0, self.task)
            _, _, self._velocity, _, _ = self._exchange(command)
        until = time.monotonic() + self.reposition.settle_s
        while time.monotonic() < until:
            _, _, self._velocity, _, _ = self._exchange(0.0)

    def stop(self) -> None:
        self.cart.disconnect()  # commands 0 if the port still works


def _toward(command: float, wanted: float, task: TaskSettings) -> float:
    """One 0.1 ramp step from ``command`` toward ``wanted`` (the firmware accepts any byte, but
    the motor is driven as the learner drives it)."""
    if abs(wanted - command) < task.voltage_step / 2:
        return round(wanted / task.voltage_step) * task.voltage_step + 0.0
    return ramp_one(command, 1 if wanted > command else 0, task)
