"""Controllers on the virtual cart in real time: the PC side of the serial protocol, one episode per start.

    python tests/bench/cart_loop.py DIR [--starts 20] [--starts-seed S] [--seeds 0 1]

runs the tuned classical controllers and every policy file in DIR (``controllers.py
--save-networks DIR``) on virtual carts; last line one JSON object (``controllers.py``'s ``cart`` key).

Each episode powers up a fresh virtual cart (``dcmotor virtual-cart`` in its own process, so that
it never waits on this one's interpreter: the physics plant behind a pty, at rest at the start
position), connects ``actor.driver.SerialCart`` and
runs 250 steps at the firmware's 50 Hz. The actuation delay is the task's: the reply to status k
is the command decided at status k-1 (the pending one), so the state at status k is (pos, vel,
the command sent at k-1 (applied now), the command sent at k (pending)). Entering the forbidden set
commands 0 and ends the episode. The outcome goes through the simulators' success measures
(``simulator.rollout.Episodes``), so the figures mean the same.
"""

from __future__ import annotations

import argparse
import gc
import json
import signal
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO))

import numpy as np  # noqa: E402

from actor.driver import CartError, SerialCart  # noqa: E402
from protocol.policy_file import read_policy  # noqa: E402
from protocol.task import TaskSettings, classify_one, ramp_one  # noqa: E402
from simulator.evaluation import EVAL_SEED, Controller, Evaluation, GreedyController, evaluations_of, fixed_starts  # noqa: E402
from simulator.rollout import Episodes  # noqa: E402


def cart_episode(controller: Controller, start: float, task: TaskSettings, seed: int, params: str | None = None
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    """(states (T, 3), actions, costs, next states, steps run) of one real-time episode."""
    controller.reset(1)
    command = [sys.executable, "-m", "deploy.cli", "virtual-cart", "--seed", str(seed),
               "--start-position", repr(start + task.target), "--duration", str(task.episode_steps * 0.02 + 30)]
    if params:
        command += ["--params", params]
    device = subprocess.Popen(command, cwd=REPO, stdout=subprocess.PIPE, text=True)
    try:
        port = device.stdout.readline().strip()
        if not port:
            raise CartError("the virtual cart did not start")
        return _run_episode(controller, port, task)
    finally:
        device.send_signal(signal.SIGTERM)
        try:
            device.wait(10)
        except subprocess.TimeoutExpired:
            device.kill()
            device.wait()


def _run_episode(controller: Controller, port: str, task: TaskSettings
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, int]:
    steps = task.episode_steps
    states, next_states = np.zeros((steps, 3)), np.zeros((steps, 3))
    actions, costs = np.zeros(steps, dtype=np.int64), np.zeros(steps)
    with SerialCart(port) as link:
        reading = link.read_status()                       # status 0: at rest, nothing decided yet
        link.send_voltage(0.0)
        previous = reading.position
        voltage = pending = 0.0
        state = (reading.position - task.target, 0.0, 0.0)
        ran = 0
        for t in range(steps):
            action = int(controller.act(np.array([[*state, pending]]))[0])
            voltage, pending = pending, ramp_one(pending, action, task)  # the env's update
            reading = link.read_status()                   # status t + 1
            link.send_voltage(pending)                     # the reply: the command decided at status t
            pos = reading.position - task.target
            nxt = (pos, reading.position - previous, voltage)
            previous = reading.position
            cost, forbidden, _ = classify_one(*nxt, task)
            states[t], next_states[t], actions[t], costs[t] = state, nxt, action, cost
            state, ran = nxt, t + 1
            if forbidden:
                break                                      # leaving the with-block commands 0 at once
    return states, actions, costs, next_states, ran


def evaluate_on_cart(controller: Controller, starts: np.ndarray, task: TaskSettings = TaskSettings(), seed: int = 0,
                     params: str | None = None) -> tuple[Evaluation, int]:
    """The evaluation's figures for ``controller`` from ``starts`` on virtual carts; also the count of link errors."""
    steps, n = task.episode_steps, len(starts)
    played = Episodes(states=np.zeros((steps, n, 3)), pending=np.zeros((steps, n)), actions=np.zeros((steps, n), int),
                      costs=np.zeros((steps, n)), next_states=np.zeros((steps, n, 3)),
                      terminal=np.zeros((steps, n), bool), live=np.zeros((steps, n), bool), max_distance=np.zeros(n))
    errors = 0
    gc.collect()
    gc.disable()  # no collector pauses in the 50 Hz loop
    try:
        for i, start in enumerate(starts):
            try:
                s, a, c, ns, ran = cart_episode(controller, float(start), task, seed + i, params)
            except CartError:
                errors += 1
                continue
            played.states[:ran, i], played.actions[:ran, i], played.costs[:ran, i] = s[:ran], a[:ran], c[:ran]
            played.next_states[:ran, i], played.live[:ran, i] = ns[:ran], True
            played.terminal[ran - 1, i] = c[ran - 1] == task.forbidden_cost
            played.next_states[ran:, i] = ns[ran - 1]
    finally:
        gc.enable()
    return evaluations_of(played, 1, task)[0], errors


def cart_report(classical: dict, networks: dict[str, list], starts: np.ndarray, settings,
                task: TaskSettings = TaskSettings()) -> dict:
    """Figures on the cart of each classical controller and, per simulator learned in, the mean over its networks."""
    from controllers import mean_over
    report: dict = {"starts": len(starts)}
    for key, (controller, _) in classical.items():
        result, errors = evaluate_on_cart(controller, starts, task)
        report[key] = {**result.as_dict(), "link_errors": errors}
    for learned, nets in networks.items():
        rows = []
        for network in nets:
            result, errors = evaluate_on_cart(GreedyController(network, settings.input_scale, settings.features), starts, task)
            rows.append({**result.as_dict(), "link_errors": errors})
        report[f"nfq_tuned_learned_in_{learned}"] = mean_over(rows)
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("folder", help="policy files written by controllers.py --save-networks")
    parser.add_argument("--starts", type=int, default=20)
    parser.add_argument("--starts-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--seeds", type=int, nargs="*", default=None, help="only the networks of these training seeds")
    args = parser.parse_args()
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from learner.core.settings import NFQSettings
    from learner.references.command import tuned_classical
    task = TaskSettings()
    classical = {name: tuned_classical(name, task) for name in ("pid", "bang_bang")}
    networks: dict[str, list] = {}
    for path in sorted(Path(args.folder).glob("*.json")):
        saved = read_policy(path)
        if args.seeds is not None and saved.meta.get("seed") not in args.seeds:
            continue
        networks.setdefault(saved.meta.get("learned_in", path.stem), []).append(saved.weights)
    starts = fixed_starts(seed=args.starts_seed, task=task)[:args.starts]
    print(json.dumps(cart_report(classical, networks, starts, NFQSettings.tuned(), task)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
