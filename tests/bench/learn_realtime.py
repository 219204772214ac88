"""Learning from scratch on the virtual cart in real time, alone and with sim actors beside it.

    python tests/bench/learn_realtime.py [--minutes M] [--sims N] [--sim knn|physics] [--learner-set K=V ...]

Two runs, one after the other, each M minutes (default 10) of the whole system as processes:
a virtual cart (real-time priority), the hardware actor on it and a fresh learner; the second
run adds N sim actors (default 2, pace 'snapshot'). From the cart's episode summaries: when
its 24th successful episode ended (the paper's hardware run had 24 successes in 150 episodes,
31,751 steps = 10 min 35 s of interaction), in minutes of interaction (the cart's steps x 20
ms, as the paper counts) and in wall-clock minutes (with the repositioning between episodes).
After each run, the final snapshot's greedy success from the 100 fixed starts on the physics
plant (the virtual cart's model). The last line is one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

import zenoh  # noqa: E402

from protocol import wire  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint  # noqa: E402

PAPER = {"successes": 24, "episodes": 150, "steps": 31_751, "minutes": 10 + 35 / 60}


def one_run(args, out: Path, sims: int) -> dict:
    processes = Processes(out / "logs")
    endpoint, run = free_endpoint(), f"learn-{os.getpid()}-{sims}"
    watcher = Watcher(run, endpoint)
    episodes_sub = watcher.session.declare_subscriber(watcher.keys.episodes("cart-0"), zenoh.handlers.FifoChannel(10_000))
    snapshot_sub = watcher.session.declare_subscriber(watcher.keys.snapshot, zenoh.handlers.RingChannel(1))
    successes: list[dict] = []
    episodes = 0
    latest: wire.Snapshot | None = None
    try:
        processes.start("cart", "virtual-cart", "--seed", str(args.seed), "--realtime")
        port = processes.port_of("cart")
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"),
                        *(["--set", *args.learner_set] if args.learner_set else []))
        for index in range(sims):
            processes.start(f"sim-{index}", "sim-actor", "--run", run, "--connect", endpoint, "--id", f"sim-l-{index}",
                            "--sim", args.sim, "--wheels", str(args.wheels), "--state-dir", str(out / f"sim-{index}"),
                            "--seed", str(args.seed + 1 + index))
        processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint, "--seed", str(args.seed),
                        "--state-dir", str(out / "cart-0"))
        began = time.monotonic()
        while time.monotonic() - began < args.minutes * 60:
            time.sleep(1.0)
            while (sample := episodes_sub.try_recv()) is not None:
                episode = wire.decode(sample.payload.to_bytes(), expect="episode")
                if episode.end == "aborted":
                    continue
                episodes += 1
                if episode.success:
                    successes.append({"steps": episode.first_seq + episode.steps, "wall_min": (time.monotonic() - began) / 60,
                                      "episode": episodes})
            sample = snapshot_sub.try_recv()
            if sample is not None:
                latest = wire.decode(sample.payload.to_bytes(), expect="snapshot")
            watcher.poll()
            print(f"[{sims} sims] {time.monotonic() - began:5.0f} s  cart episodes {episodes}  successes {len(successes)}"
                  f"  learner iteration {watcher.get('learner', 'iteration'):.0f}"
                  f"  cart took {watcher.get('cart-0', 'snapshots_taken'):.0f} snapshots", file=sys.stderr, flush=True)
        watcher.poll()
        learner = dict(watcher.status.get("learner", {}))
        cart = dict(watcher.status.get("cart-0", {}))
        processes.stop("actor")
    finally:
        watcher.close()
        processes.stop_all()
    greedy = _greedy(latest) if latest is not None else None
    reached = successes[PAPER["successes"] - 1] if len(successes) >= PAPER["successes"] else None
    return {"episodes": episodes, "successes": len(successes),
            "snapshots": int(learner.get("snapshots_published", 0)),          # a count (a version is a clock)
            "snapshots_taken_by_cart": int(cart.get("snapshots_taken", 0)),
            "learner_iterations": int(learner.get("iteration", 0)),
            "minutes_to_24_successes": round(reached["steps"] * 0.02 / 60, 2) if reached else None,
            "wall_minutes_to_24_successes": round(reached["wall_min"], 2) if reached else None,
            "episodes_to_24_successes": reached["episode"] if reached else None,
            "greedy_success_rate": greedy["success_rate"] if greedy else None,
            "greedy_mean_steps_to_goal": greedy["mean_steps_to_goal"] if greedy else None}


def _greedy(snapshot: wire.Snapshot) -> dict:
    from simulator.evaluation import evaluate
    from simulator.plant import PlantDynamics, load_params

    return evaluate([snapshot.layers], PlantDynamics(load_params()), scales=[snapshot.input_scale],
                    features=snapshot.features)[0].as_dict()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0)
    parser.add_argument("--sims", type=int, default=2)
    parser.add_argument("--sim", choices=("knn", "physics"), default="knn")
    parser.add_argument("--wheels", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learner-set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--only", choices=("alone", "with_sim"), help="one of the two runs only")
    parser.add_argument("--out", default="/tmp/dcmotor-learn-realtime")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    alone = one_run(args, out / "alone", 0) if args.only in (None, "alone") else {}
    with_sim = one_run(args, out / "with_sim", args.sims) if args.only in (None, "with_sim") else {}
    report = {
        "minutes_to_24_successes": alone.get("minutes_to_24_successes"),
        "minutes_to_24_successes_with_sim": with_sim.get("minutes_to_24_successes"),
        "wall_minutes_to_24_successes": alone.get("wall_minutes_to_24_successes"),
        "wall_minutes_to_24_successes_with_sim": with_sim.get("wall_minutes_to_24_successes"),
        "greedy_success_rate": alone.get("greedy_success_rate"),
        "greedy_success_rate_with_sim": with_sim.get("greedy_success_rate"),
        "episodes": alone.get("episodes"), "episodes_with_sim": with_sim.get("episodes"),
        "snapshots": alone.get("snapshots"), "snapshots_with_sim": with_sim.get("snapshots"),
        "alone": alone, "with_sim": with_sim, "paper_hardware": PAPER,
        "minutes": args.minutes, "sims": args.sims, "sim": args.sim, "learner_set": args.learner_set,
    }
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
