"""Learning from scratch on the virtual cart in real time, alone and with sim actors beside it.

    python tests/bench/learn_realtime.py [--minutes M] [--sims N] [--sim model|knn|physics] [--starts-seed S]
                                         [--learner-set K=V ...] [--only alone|with_sim]

Two runs, one after the other, of the whole system as processes: a virtual cart (real-time
priority), the hardware actor on it and a fresh learner; the second run adds N sim actors
(default 2, 4 wheels each). The CPUs are partitioned as ``dcmotor up`` does it
(``actor.partition``): the virtual cart and the control loop on the last CPU, the learner, the
sims and this benchmark on the others (without it the virtual cart, a stand-in for a
microcontroller, shared a CPU with the fit and the sims: 444 firmware timeouts in 10 minutes). Each run lasts until the cart has had M minutes of interaction
(default 10: its steps x 20 ms, as the paper counts; the repositioning between episodes comes on
top) or 2.5 M minutes of wall clock.

Per run, from the cart's heartbeat and episode summaries:

| key                        | meaning                                                              |
|----------------------------|----------------------------------------------------------------------|
| ``greedy_by_minute``       | {minute: greedy success} of the snapshot the cart was using at 1, 2, 3, 5 and 10 minutes of interaction, on the physics plant (the virtual cart's model), from 100 starts of ``--starts-seed`` (default: the fixed evaluation's) |
| ``steps_by_minute``        | the same snapshots' mean steps to goal                               |
| ``minutes_to_24_successes``| minutes of interaction until the cart's 24th successful episode ended (the paper's hardware run: 24 of 150 in 10 min 35 s) |
| ``iterations_per_minute``  | the learner's NFQ iterations per wall-clock minute                   |
| ``snapshots_taken``        | distinct snapshots the cart acted on (its loop's own count, a count, not a version) |
| ``snapshots_published``    | snapshots the learner published (a count)                             |
| ``device_lost``            | times the actor lost the device (a firmware timeout: an answer over 50 ms late), each aborting the open episode |

The last line is one JSON object: the keys above for the cart alone, the same with ``_with_sim``,
and both runs in full.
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
from actor.commands.sim import sims_niceness  # noqa: E402
from actor.partition import Partition, format_list  # noqa: E402
from tests.system import Processes, Watcher, free_endpoint, remove_run_folder  # noqa: E402

PAPER = {"successes": 24, "episodes": 150, "steps": 31_751, "minutes": 10 + 35 / 60}
CHECKPOINTS = (1, 2, 3, 5, 10)
"""Minutes of cart interaction at which the snapshot in use is kept for its greedy test."""


def one_run(args, out: Path, sims: int) -> dict:
    with Partition("auto", who="learn_realtime") as partition:
        return _one_run(args, out, sims, partition)


def _one_run(args, out: Path, sims: int, partition: Partition) -> dict:
    processes = Processes(out / "logs", partition)
    endpoint, run = free_endpoint(), f"learn-{os.getpid()}-{sims}"
    watcher = Watcher(run, endpoint)
    episodes_sub = watcher.session.declare_subscriber(watcher.keys.episodes("cart-0"), zenoh.handlers.FifoChannel(10_000))
    snapshot_sub = watcher.session.declare_subscriber(watcher.keys.snapshot, zenoh.handlers.FifoChannel(4096))
    recent: dict[int, bytes] = {}  # version -> payload, the last few hundred
    kept: dict[int, bytes] = {}    # minute -> the payload of the snapshot in use then
    in_use_versions: set[int] = set()
    successes: list[float] = []
    episodes, minutes = 0, 0.0
    checkpoints = [m for m in CHECKPOINTS if m <= args.minutes]
    try:
        processes.start("cart", "virtual-cart", "--seed", str(args.seed), "--realtime", side="control")
        port = processes.port_of("cart")
        processes.start("learner", "learner", "--run", run, "--listen", endpoint, "--state-dir", str(out / "learner"),
                        *(["--set", *args.learner_set] if args.learner_set else []), side="rest")
        for index in range(sims):
            processes.start(f"sim-{index}", "sim-actor", "--run", run, "--connect", endpoint, "--id", f"sim-l-{index}",
                            "--sim", args.sim, "--wheels", str(args.wheels), "--state-dir", str(out / f"sim-{index}"),
                            "--seed", str(args.seed + 1 + index), "--nice", str(sims_niceness(sims)), side="rest")
        placement = format_list(partition.control) if partition.split.split else "off"
        processes.start("actor", "actor", "--port", port, "--run", run, "--connect", endpoint, "--seed", str(args.seed),
                        "--state-dir", str(out / "cart-0"), "--partition", placement)
        partition.place_self("rest", "this benchmark")  # after the actor, which splits itself from all the CPUs
        began = time.monotonic()
        while minutes < args.minutes and time.monotonic() - began < 2.5 * args.minutes * 60:
            time.sleep(0.5)
            while (sample := episodes_sub.try_recv()) is not None:
                episode = wire.decode(sample.payload.to_bytes(), expect="episode")
                if episode.end == "aborted":
                    continue
                episodes += 1
                if episode.success:
                    successes.append((episode.first_seq + episode.steps) * 0.02 / 60)
            while (sample := snapshot_sub.try_recv()) is not None:
                payload = sample.payload.to_bytes()
                recent[wire.decode(payload, expect="snapshot").version] = payload
            for version in sorted(recent)[:-400]:
                del recent[version]
            watcher.poll()
            cart = watcher.status.get("cart-0", {})
            minutes = float(cart.get("rows", 0)) * 0.02 / 60
            in_use = int(cart.get("snapshot_in_use", 0))
            if in_use:
                in_use_versions.add(in_use)
            for minute in checkpoints:
                if minute not in kept and minutes >= minute and in_use:
                    usable = [v for v in recent if v <= in_use]
                    if usable:
                        kept[minute] = recent[max(usable)]
            print(f"[{sims} sims] {time.monotonic() - began:5.0f} s  cart {minutes:5.2f} min  episodes {episodes}  "
                  f"successes {len(successes)}  snapshots in use {len(in_use_versions)}", file=sys.stderr, flush=True)
        wall_minutes = (time.monotonic() - began) / 60
        watcher.poll()
        learner = dict(watcher.status.get("learner", {}))
        processes.stop("actor")
    finally:
        watcher.close()
        processes.stop_all()
    greedy = {minute: _greedy(wire.decode(payload, expect="snapshot"), args.starts_seed) for minute, payload in kept.items()}
    reached = successes[PAPER["successes"] - 1] if len(successes) >= PAPER["successes"] else None
    return {"greedy_by_minute": {str(m): greedy[m]["success_rate"] if m in greedy else None for m in checkpoints},
            "steps_by_minute": {str(m): greedy[m]["mean_steps_to_goal"] if m in greedy else None for m in checkpoints},
            "minutes_to_24_successes": round(reached, 2) if reached is not None else None,
            "iterations_per_minute": round(float(learner.get("iteration", 0)) / wall_minutes, 1),
            # the loop's own count; the versions seen in heartbeats (one a second) are a lower bound
            "snapshots_taken": int(cart.get("snapshots_taken", len(in_use_versions))),
            "snapshots_published": int(learner.get("snapshots_published", 0)),
            "episodes": episodes, "successes": len(successes),
            "interaction_minutes": round(minutes, 2), "wall_minutes": round(wall_minutes, 2),
            "learner_iterations": int(learner.get("iteration", 0)),
            "device_lost": processes.log("actor").count("device lost"), "partition": partition.line(), "learner": learner}


def _greedy(snapshot: wire.Snapshot, starts_seed: int) -> dict:
    from simulator.evaluation import evaluate, fixed_starts
    from simulator.plant import PlantDynamics, load_params

    return evaluate([snapshot.layers], PlantDynamics(load_params()), starts=fixed_starts(seed=starts_seed),
                    scales=[snapshot.input_scale], features=snapshot.features)[0].as_dict()


def main() -> int:
    from simulator.evaluation import EVAL_SEED

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="minutes of cart interaction per run")
    parser.add_argument("--sims", type=int, default=2)
    parser.add_argument("--sim", choices=("model", "knn", "physics"), default="model")
    parser.add_argument("--wheels", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--starts-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--learner-set", nargs="*", default=[], metavar="KEY=VALUE")
    parser.add_argument("--only", choices=("alone", "with_sim"), help="one of the two runs only")
    parser.add_argument("--out", default="/tmp/dcmotor-learn-realtime")
    parser.add_argument("--keep", action="store_true", help="keep the run folder (datasets, journals, logs) once its figures are read")
    args = parser.parse_args()
    out = Path(args.out) / time.strftime("%Y%m%d-%H%M%S")
    alone = one_run(args, out / "alone", 0) if args.only in (None, "alone") else {}
    with_sim = one_run(args, out / "with_sim", args.sims) if args.only in (None, "with_sim") else {}
    keys = ("greedy_by_minute", "steps_by_minute", "minutes_to_24_successes", "iterations_per_minute", "snapshots_taken",
            "device_lost")
    report = {**{k: alone.get(k) for k in keys}, **{f"{k}_with_sim": with_sim.get(k) for k in keys},
              "alone": alone, "with_sim": with_sim, "paper_hardware": PAPER, "minutes": args.minutes,
              "sims": args.sims, "sim": args.sim, "starts_seed": args.starts_seed, "learner_set": args.learner_set}
    if alone and with_sim:
        report["with_sim_at_least_alone"] = all(
            (with_sim["greedy_by_minute"].get(m) or 0) >= (alone["greedy_by_minute"].get(m) or 0)
            for m in alone["greedy_by_minute"])
    remove_run_folder(out, args.keep)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main())
