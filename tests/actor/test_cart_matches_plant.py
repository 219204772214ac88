"""The virtual cart and ``PlantDynamics`` are one model: the sims that run the plant see the cart's delay.

The issue asked to settle a one-step latency difference between them. Driven by the same actions
from the same start (sensor noise off, both), the wheel's position on the cart (through the real
pty and the actor's ``CartEnvironment``) and in the plant simulator agree step for step; shifted by
one step either way they do not. So the plant in the sims counts the command's delay exactly as
the cart does.
"""

from __future__ import annotations

import numpy as np

from actor.driver import SerialCart
from actor.environments import CartEnvironment
from protocol.task import TaskSettings
from simulator.env import GolfCartVecEnv
from simulator.plant import PlantDynamics, load_params
from simulator.virtual_cart.device import VirtualCart

TASK = TaskSettings()


def the_actions() -> np.ndarray:
    """Full drive, coast, drive again, then random: accelerations, braking and reversals."""
    rng = np.random.default_rng(3)
    return np.r_[np.ones(8), np.zeros(14), np.ones(6), rng.integers(0, 2, 40)].astype(int)


def plant_positions(actions: np.ndarray) -> np.ndarray:
    params = load_params().with_effects(off=["sensor_noise"])
    env = GolfCartVecEnv(PlantDynamics(params, n=1, seed=0), 1, TASK, seed=0)
    env.reset(starts=np.array([0.0]))
    return np.array([env.step(np.array([a]))[0][0, 0] for a in actions])


def cart_positions(actions: np.ndarray) -> np.ndarray:
    cart = VirtualCart(seed=0, keep_records=False, effects_off=["sensor_noise"])
    port = cart.open()
    cart.start()
    environment = CartEnvironment(SerialCart(port), TASK)
    try:
        environment.connect()
        for _ in range(30):  # at rest, the pending command settled to 0
            environment._exchange(0.0)
        start = environment._position
        moved = np.array([environment.step(np.array([a])).next_states[0, 0] for a in actions])
    finally:
        environment.stop()
        cart.stop()
    return moved - (start - TASK.target)


def rmse(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.sqrt(np.mean((a - b) ** 2)))


def test_the_virtual_cart_moves_as_the_plant_says_with_no_step_of_latency_between_them():
    actions = the_actions()
    sim, real = plant_positions(actions), cart_positions(actions)
    aligned = rmse(sim, real)
    cart_one_step_later = rmse(sim[:-1], real[1:])
    cart_one_step_earlier = rmse(sim[1:], real[:-1])
    assert aligned < 0.01, f"cart and plant differ by {aligned:.4f} rev RMS under the same actions"
    assert aligned < cart_one_step_later / 3 and aligned < cart_one_step_earlier / 3, (
        aligned, cart_one_step_later, cart_one_step_earlier)
