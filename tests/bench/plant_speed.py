"""Speed of the physics plant's batch path (what a learner trains on) and of the single-wheel API.

    python tests/bench/plant_speed.py

Prints wheel-steps per second of ``GolfCartVecEnv(PlantDynamics(shipped params))`` for several
numbers of wheels, and control steps per second of ``Plant.advance`` (20 ms at a time). Both run
the same kernel (``simulator.plant.kernel``), compiled before the clock starts. The last line is
one JSON object.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from simulator.env import GolfCartVecEnv  # noqa: E402
from simulator.plant import Plant, PlantDynamics, load_params  # noqa: E402


def vec_rate(n: int, steps: int) -> float:
    env = GolfCartVecEnv(PlantDynamics(load_params(), n=n, seed=0), n=n, seed=0)
    env.reset()
    rng = np.random.default_rng(0)
    actions = rng.integers(0, 2, (steps, n))
    began = time.perf_counter()
    for t in range(steps):
        env.step(actions[t])
        if env.done.all():
            env.reset()
    return n * steps / (time.perf_counter() - began)


def plant_rate(steps: int) -> float:
    plant = Plant(load_params(), seed=0)
    began = time.perf_counter()
    for t in range(steps):
        plant.advance(0.5 if (t // 25) % 2 else -0.5, 0.02)
        plant.encoder_counts()
    return steps / (time.perf_counter() - began)


def main() -> int:
    vec_rate(1, 5)  # the plant's numba kernel is compiled (or loaded from its cache) before any clock starts
    plant_rate(5)
    result = {"substeps_per_control_step": int(round(0.02 / load_params().motor["substep_s"]))}
    for n in (1, 64, 1024):
        rate = vec_rate(n, 300 if n < 1024 else 100)
        result[f"vec_env_wheel_steps_per_s_n{n}"] = round(rate)
        print(f"GolfCartVecEnv(PlantDynamics), {n:>5} wheels: {rate:>12,.0f} wheel-steps/s")
    rate = plant_rate(500)
    result["plant_advance_steps_per_s"] = round(rate)
    print(f"Plant.advance(20 ms) + encoder_counts(): {rate:,.0f} steps/s (real time needs 50)")
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
