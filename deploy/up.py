"""``dcmotor up``: the whole system on one machine, as separate processes, on embedded defaults.

A learner, a virtual cart (or a real one with ``--port``), the hardware actor on it and a few
sim actors, all on loopback, each logging into the run's Rerun recording. Secure by default:
it makes an Ed25519 key for the run (``<run>/keys``), the learner signs every snapshot with it
and the actors act only on snapshots its public half verifies. A progress bar
follows the run from the processes' heartbeats; it stops after ``--minutes`` or ``--episodes``
(the cart's) or at Ctrl-C, stopping every child (the actor first, so the motor is at 0), then
tests the final policy greedily from the 100 fixed starts, merges the recording, and says
in plain words what was learned and what to do next.
"""

from __future__ import annotations

import argparse
import shutil
import socket
import sys
import time
from pathlib import Path

from actor.commands.sim import sims_niceness
from actor.partition import CpuListError, Partition, check_request, format_list
from deploy.closing import closing_lines
from deploy.supervise import Child, supervise
from learner.service.settings import learner_nfq
from protocol.commandline import InputError, Parser, whole
from protocol.golfcart import DEFAULT_DATA_DIR
from simulator import choice as simulator_choice


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor up", description="learner, hardware actor on a virtual (or real) "
                                     "cart and sim actors as processes on this machine, with a Rerun recording")
    parser.add_argument("--minutes", type=float, default=None, help="stop after this long (default 3 unless --episodes)")
    parser.add_argument("--episodes", type=int, default=None, help="stop after the cart has run this many episodes")
    parser.add_argument("--port", help="a real cart's serial device (default: start a virtual cart)")
    parser.add_argument("--sims", type=int, default=2, help="sim actor processes (default 2; 0 for none)")
    parser.add_argument("--sim", choices=("model", "auto", "knn", "physics"), default="model",
                        help="sim actors' simulator: model (default) = the learner's model of the cart, the shipped "
                             "plant recalibrated on the cart's own rows as they arrive; knn = the paper's 1-NN model of "
                             "the recordings; physics = the shipped plant; auto = knn where the recordings are, else "
                             "physics")
    parser.add_argument("--wheels", type=int, default=4, help="wheels per sim actor (default 4)")
    parser.add_argument("--out", default="runs", help="folder for the run (default runs/)")
    parser.add_argument("--rerun-connect", metavar="URL", help="also stream to a live Rerun viewer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learner-set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings for the learner")
    parser.add_argument("--device-starts", type=whole(0, 100), default=20,
                        help="with --port: greedy test of the final policy on the device from this many of the fixed "
                             "starts (default 20; 0: none)")
    parser.add_argument("--partition", default="auto", metavar="auto|off|CPUS",
                        help="the control loop and the virtual cart on a core of their own, everything else on the "
                             "others, and as root the threads of the kernel's unbound workqueue (the serial bytes) above "
                             "normal work; put back at exit (default auto: the highest-numbered CPU; off: none; or a "
                             "CPU list)")
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    if args.minutes is None and args.episodes is None:
        args.minutes = 3.0
    problem = None
    if args.minutes is not None and not args.minutes > 0:
        problem = f"--minutes must be > 0, got {args.minutes}"
    elif args.episodes is not None and args.episodes < 1:
        problem = f"--episodes must be >= 1, got {args.episodes}"
    elif args.sims < 0 or args.wheels < 1:
        problem = "--sims must be >= 0 and --wheels >= 1"
    elif args.port and not Path(args.port).exists():
        problem = f"--port {args.port}: no such serial device"
    else:
        try:
            check_request(args.partition)
            learner_nfq(args.learner_set)  # a setting the learner would refuse stops the run before it starts
        except CpuListError as error:
            problem = f"--partition: {error}"
        except ValueError as error:
            problem = f"--learner-set: {error}"
    if problem:
        print(f"{prog}: {problem}", file=sys.stderr)
        return 2
    sim, why = choose_simulator(args.sim)
    if sim is None:
        print(f"{prog}: {why}", file=sys.stderr)
        return 2
    run = time.strftime("up-%Y%m%d-%H%M%S")
    out = Path(args.out) / run
    try:
        out.mkdir(parents=True, exist_ok=False)
    except OSError as error:
        print(f"{prog}: --out {args.out}: cannot create the run folder ({error})", file=sys.stderr)
        return 2
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    make_run_keys(out)
    print(f"dcmotor up: run '{run}' in {out}; {why}")
    with Partition(args.partition, who=prog) as partition:
        children = plan_children(args, run, out, endpoint, sim, partition)
        stopped_by = "an error"
        try:
            watch, stopped_by = supervise(args, run, endpoint, children, partition)
        finally:
            print(f"dcmotor up: stopping ({stopped_by}) ...", flush=True)
            for name in ("actor", "sims", "learner", "cart"):
                for child in children:
                    if child.name.split(":")[0] == name:
                        child.stop()
    if partition.restored:
        print(f"dcmotor up: put back: {'; '.join(partition.restored)}", flush=True)
    summary = closing_lines(args, run, out, watch, sim, why, children)
    print(summary)
    latest = Path(args.out) / "latest"
    try:
        if latest.is_symlink() or latest.exists():
            latest.unlink() if latest.is_symlink() else shutil.rmtree(latest)
        latest.symlink_to(run)
    except OSError:
        pass
    return 0


def choose_simulator(choice: str) -> tuple[str | None, str]:
    """The sim actors' simulator (decided by ``simulator.choice``) and the sentence that says why."""
    if choice == simulator_choice.MODEL:
        return choice, ("sim actors run the learner's model of the cart: the shipped physics plant, recalibrated on "
                        "the cart's own rows as they arrive (motor gain and time constant)")
    try:
        decided = simulator_choice.choose_simulator(argparse.Namespace(sim=choice, data=None, params=None))
    except InputError:
        return None, f"--sim knn needs the golf-cart recordings at {DEFAULT_DATA_DIR}, and there are none"
    if decided.kind == "knn":
        return "knn", (f"sim actors use the paper's 1-NN simulator over the recordings in {DEFAULT_DATA_DIR} "
                       "(a model of the real cart, not of the virtual one: the gap is part of the test)")
    if choice == "auto":
        return "physics", (f"no golf-cart recordings at {DEFAULT_DATA_DIR}, so the sim actors use the physics plant "
                           "identified from them (the virtual cart's own model, with other noise)")
    return "physics", "sim actors use the physics plant identified from the recordings"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_run_keys(out: Path) -> tuple[Path, Path]:
    """The run's snapshot-signing key and its public half, in ``out/keys`` (as ``dcmotor keys``
    makes them for a deployment; the private one mode 0600)."""
    from deploy.credentials import make_signing_key

    folder = out / "keys"
    folder.mkdir(mode=0o700, parents=True, exist_ok=True)
    private, public = make_signing_key()
    signing, verify = folder / "snapshot-signing.key", folder / "snapshot-verify.pub"
    signing.touch(mode=0o600)
    signing.write_bytes(private)
    verify.write_bytes(public)
    return signing, verify


def plan_children(args, run: str, out: Path, endpoint: str, sim: str, partition: Partition) -> list[Child]:
    """Every child's command; the learner signs with ``out/keys`` and the actors verify with it."""
    dcmotor = [sys.executable, "-m", "deploy.cli"]
    signing, verify = out / "keys" / "snapshot-signing.key", out / "keys" / "snapshot-verify.pub"
    net = ["--run", run]
    actor_net = [*net, "--verify-key", str(verify)]
    parts = out / "rerun"

    def rerun(name: str) -> list[str]:
        flags = ["--rerun-save", str(parts / f"{name}.rrd")]
        return flags + (["--rerun-connect", args.rerun_connect] if args.rerun_connect else [])

    children = [Child("learner", [*dcmotor, "learner", *net, "--signing-key", str(signing), "--listen", endpoint,
                                  "--state-dir", str(out / "learner"),
                                  *rerun("learner"), *(["--set", *args.learner_set] if args.learner_set else [])],
                      out / "logs" / "learner.log", label="learner (and its fit)")]
    if not args.port:
        children.append(Child("cart", [*dcmotor, "virtual-cart", "--seed", str(args.seed), "--realtime",
                                       "--record", str(out / "virtual_cart.jsonl")], out / "logs" / "virtual_cart.log",
                              side="control", label="virtual cart"))
    placement = format_list(partition.control) if partition.split.split else "off"  # the split decided here
    children.append(Child("actor", [*dcmotor, "actor", "--port", args.port or "{port}", *actor_net, "--connect", endpoint,
                                    "--state-dir", str(out / "cart-0"), "--seed", str(args.seed), *rerun("cart-0"),
                                    "--partition", placement, *(["--episodes", str(args.episodes)] if args.episodes else [])],
                          out / "logs" / "actor.log", side=None))
    for index in range(args.sims):
        actor = f"sim-up-{index}"
        children.append(Child(f"sims:{index}", [*dcmotor, "sim-actor", "--id", actor, "--sim", sim, "--wheels",
                                                str(args.wheels), "--nice", str(sims_niceness(args.sims)),
                                                *actor_net, "--connect", endpoint,
                                                "--seed", str(args.seed + 1 + index),
                                                "--state-dir", str(out / actor), *rerun(actor)], out / "logs" / f"{actor}.log",
                              label="sim actors"))
    return children
