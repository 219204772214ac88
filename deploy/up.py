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
import json
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from protocol import transport, wire
from protocol.commandline import InputError, Parser, stop_event
from protocol.golfcart import DEFAULT_DATA_DIR
from protocol.keys import RunKeys
from protocol.telemetry import merge_recordings
from simulator import choice as simulator_choice

PAPER = "the paper's hardware run: 24 successful episodes of 150 in 10 min 35 s"


@dataclass
class Child:
    name: str
    command: list[str]
    log: Path
    process: subprocess.Popen | None = None

    def start(self) -> "Child":
        self.log.parent.mkdir(parents=True, exist_ok=True)
        handle = open(self.log, "w")
        self.process = subprocess.Popen(self.command, stdout=handle, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                        start_new_session=True)  # Ctrl-C reaches dcmotor up only; it stops us in order
        return self

    def alive(self) -> bool:
        return self.process is not None and self.process.poll() is None

    def stop(self, timeout_s: float = 15.0) -> int | None:
        if self.process is None:
            return None
        if self.alive():
            self.process.send_signal(signal.SIGTERM)
        try:
            return self.process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.process.kill()
            return self.process.wait()


@dataclass
class Watch:
    """What the heartbeats say."""

    learner: dict[str, float] = field(default_factory=dict)
    actors: dict[str, dict[str, float]] = field(default_factory=dict)
    snapshot: wire.Snapshot | None = None


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor up", description="learner, hardware actor on a virtual (or real) "
                                     "cart and sim actors as processes on this machine, with a Rerun recording")
    parser.add_argument("--minutes", type=float, default=None, help="stop after this long (default 3 unless --episodes)")
    parser.add_argument("--episodes", type=int, default=None, help="stop after the cart has run this many episodes")
    parser.add_argument("--port", help="a real cart's serial device (default: start a virtual cart)")
    parser.add_argument("--sims", type=int, default=2, help="sim actor processes (default 2; 0 for none)")
    parser.add_argument("--sim", choices=("auto", "knn", "physics"), default="auto",
                        help="sim actors' simulator: auto = the 1-NN model of the recordings where they are present, "
                             "else the physics plant")
    parser.add_argument("--wheels", type=int, default=4, help="wheels per sim actor (default 4)")
    parser.add_argument("--out", default="runs", help="folder for the run (default runs/)")
    parser.add_argument("--rerun-connect", metavar="URL", help="also stream to a live Rerun viewer")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learner-set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings for the learner")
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
    children = plan_children(args, run, out, endpoint, sim)
    print(f"dcmotor up: run '{run}' in {out}; {why}")
    watch, stopped_by = supervise(args, run, endpoint, children)
    print(f"dcmotor up: stopping ({stopped_by}) ...", flush=True)
    for name in ("actor", "sims", "learner", "cart"):
        for child in children:
            if child.name.split(":")[0] == name:
                child.stop()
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


def plan_children(args, run: str, out: Path, endpoint: str, sim: str) -> list[Child]:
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
                      out / "logs" / "learner.log")]
    if not args.port:
        children.append(Child("cart", [*dcmotor, "virtual-cart", "--seed", str(args.seed), "--realtime",
                                       "--record", str(out / "virtual_cart.jsonl")], out / "logs" / "virtual_cart.log"))
    children.append(Child("actor", [*dcmotor, "actor", "--port", args.port or "{port}", *actor_net, "--connect", endpoint,
                                    "--state-dir", str(out / "cart-0"), "--seed", str(args.seed), *rerun("cart-0"),
                                    *(["--episodes", str(args.episodes)] if args.episodes else [])],
                          out / "logs" / "actor.log"))
    for index in range(args.sims):
        actor = f"sim-up-{index}"
        children.append(Child(f"sims:{index}", [*dcmotor, "sim-actor", "--id", actor, "--sim", sim, "--wheels",
                                                str(args.wheels), *actor_net, "--connect", endpoint, "--seed", str(args.seed + 1 + index),
                                                "--state-dir", str(out / actor), *rerun(actor)], out / "logs" / f"{actor}.log"))
    return children


def supervise(args, run: str, endpoint: str, children: list[Child]) -> tuple[Watch, str]:
    """Start everything, follow the heartbeats with a progress bar, return why it stopped."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    watch = Watch()
    interrupted = stop_event()
    config = zenoh.Config()
    for key, value in (("mode", "peer"), ("scouting/multicast/enabled", False), ("connect/endpoints", [endpoint]),
                       ("listen/endpoints", ["tcp/127.0.0.1:0"])):
        config.insert_json5(key, json.dumps(value))
    keys = RunKeys(run)
    began = time.monotonic()
    with transport.open_session(config, "watcher of dcmotor up") as session:
        statuses = session.declare_subscriber(f"{keys.base}/**/status", zenoh.handlers.FifoChannel(1024))
        snapshots = session.declare_subscriber(keys.snapshot, zenoh.handlers.RingChannel(1))
        next(c for c in children if c.name == "learner").start()
        cart = next((c for c in children if c.name == "cart"), None)
        if cart is not None:
            cart.start()
            port = _read_port(cart)
            actor = next(c for c in children if c.name == "actor")
            actor.command = [port if part == "{port}" else part for part in actor.command]
        for child in children:
            if child.process is None:
                child.start()
        total = args.episodes if args.episodes else args.minutes * 60
        with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.fields[figures]}"),
                      TimeElapsedColumn(), refresh_per_second=2) as progress:
            task = progress.add_task("episodes" if args.episodes else "time", total=total, figures="starting ...")
            reason = "time is up"
            while True:
                _drain(statuses, snapshots, watch)
                cart_figures = watch.actors.get("cart-0", {})
                done = cart_figures.get("episodes", 0) if args.episodes else time.monotonic() - began
                progress.update(task, completed=min(done, total), figures=_figures(watch))
                if done >= total:
                    break
                if interrupted.is_set():
                    reason = "interrupted"
                    break
                dead = [c.name for c in children if not c.alive()]
                if dead and (args.episodes is None or "actor" not in dead):
                    reason = f"{', '.join(dead)} exited (see its log)"
                    break
                if dead:  # the actor stops itself after --episodes
                    break
                time.sleep(0.5)
        _drain(statuses, snapshots, watch)
    signal.signal(signal.SIGINT, signal.default_int_handler)  # a second Ctrl-C cuts the summary short
    return watch, reason


def _read_port(cart: Child, timeout_s: float = 20.0) -> str:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        text = cart.log.read_text() if cart.log.exists() else ""
        line = text.splitlines()[0] if text else ""
        if line.startswith("/dev/"):
            return line.strip()
        if not cart.alive():
            raise RuntimeError(f"the virtual cart exited: {text[-500:]}")
        time.sleep(0.05)
    raise RuntimeError("the virtual cart did not print its port")


def _drain(statuses, snapshots, watch: Watch) -> None:
    while (sample := statuses.try_recv()) is not None:
        try:
            status = wire.decode(sample.payload.to_bytes(), expect="status")
        except wire.WireError:
            continue
        if status.role == "learner":
            watch.learner = status.values
        elif status.role == "actor":
            watch.actors[status.id] = status.values
    sample = snapshots.try_recv()
    if sample is not None:
        try:
            watch.snapshot = wire.decode(sample.payload.to_bytes(), expect="snapshot")
        except wire.WireError:
            pass


def _figures(watch: Watch) -> str:
    """The progress bar's text: what a person can read (counts and ages, not version stamps)."""
    cart = watch.actors.get("cart-0", {})
    sims = [v for k, v in watch.actors.items() if k.startswith("sim-")]
    loss = watch.learner.get("loss")
    loss_text = f"{loss:.4f}" if loss is not None else "-"
    taken = int(cart.get("snapshots_taken", 0))
    age = cart.get("snapshot_age_s")
    age_text = f", newest {age:.1f} s old" if taken and age is not None else ""
    return (f"cart episodes {int(cart.get('episodes', 0))}, successes {int(cart.get('successes', 0))} | "
            f"sim episodes {int(sum(s.get('episodes', 0) for s in sims))} | learner iteration "
            f"{int(watch.learner.get('iteration', 0))}, loss {loss_text} | cart took {taken} snapshots{age_text}")


def closing_lines(args, run: str, out: Path, watch: Watch, sim: str, why: str, children: list[Child]) -> str:
    """The closing lines: what was learned, in plain words, and what to do next."""
    lines = [""]
    cart = watch.actors.get("cart-0", {})
    sims = [v for k, v in watch.actors.items() if k.startswith("sim-")]
    minutes = float(cart.get("rows", 0)) * 0.02 / 60
    lines.append(f"The {'real' if args.port else 'virtual'} cart ran {int(cart.get('episodes', 0))} episodes "
                 f"({minutes:.1f} min of steps, more with the repositioning between episodes), "
                 f"{int(cart.get('successes', 0))} of them ending on target; the sim actors ran "
                 f"{int(sum(s.get('episodes', 0) for s in sims))} episodes in {sim}.")
    lines.append(f"The learner ran {int(watch.learner.get('iteration', 0))} NFQ iterations on "
                 f"{int(watch.learner.get('stored_rows', 0)):,} stored transitions and published a snapshot "
                 f"after each (the last is version {int(watch.learner.get('version', 0))}; versions only grow).")
    if watch.snapshot is not None:
        evaluation, policy = _evaluate(watch.snapshot, out)
        lines.append(f"Greedy test: the final policy, run without exploration from the 100 fixed starts on the physics "
                     f"plant (the virtual cart's model), succeeded from {round(evaluation.success_rate * 100)} of them "
                     f"(success: at step 250 the wheel is within 0.05 rev = 18 degrees of the target and moving slower "
                     f"than 0.01 rev per step); mean steps to goal {evaluation.mean_steps_to_goal:.0f}, "
                     f"{evaluation.failures} left the allowed range.")
        lines.append(f"For comparison, {PAPER}; this run's cart had {int(cart.get('successes', 0))} successes in "
                     f"{int(cart.get('episodes', 0))} episodes.")
        lines.append(f"Policy saved to {policy}.")
    else:
        lines.append("No snapshot came from the learner, so there is no policy to test (see logs/learner.log).")
    lines.append(f"Simulator: {why}.")
    recording = _merge(out)
    lines.append("Next:")
    if watch.snapshot is not None:
        lines.append(f"  dcmotor evaluate {out / 'policy.json'} --sim physics     # the greedy test again, or --sim knn")
    if recording is not None:
        lines.append(f"  rerun {recording}                        # open the recording (where there is a display)")
        lines.append(f"  rerun --serve-web {recording}            # headless: serve it, then open the printed URL in a browser")
    lines.append(f"  logs of every process: {out / 'logs'}")
    return "\n".join(lines)


def _evaluate(snapshot: wire.Snapshot, out: Path):
    from protocol.policy_file import save_policy
    from simulator.evaluation import evaluate
    from simulator.plant import PlantDynamics, load_params

    evaluation = evaluate([snapshot.layers], PlantDynamics(load_params()), scales=[snapshot.input_scale],
                          features=snapshot.features)[0]
    path = out / "policy.json"
    save_policy(path, snapshot.layers, snapshot.input_scale,
                meta={"snapshot_version": snapshot.version, "learner": snapshot.learner, "trained_on": "dcmotor up",
                      "greedy_physics": evaluation.as_dict()}, features=snapshot.features)
    return evaluation, path


def _merge(out: Path) -> Path | None:
    parts = sorted((out / "rerun").glob("*.rrd"))
    if not parts:
        return None
    try:
        return merge_recordings(parts, out / "recording.rrd")
    except (OSError, RuntimeError) as error:
        print(f"dcmotor up: could not merge the recording parts in {out / 'rerun'}: {error}", file=sys.stderr)
        return None
