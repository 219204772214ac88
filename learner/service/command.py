"""``dcmotor learner``: the learner process as a command (``build_parser``, ``main``).

Every input (settings, the Zenoh configuration, recorded sessions, the signing key) is checked
before the session opens; a refusal is one line naming it, exit status 2. ``--sim-weight``,
``--sim-weight-halflife`` and ``--sim-window`` are ``LearnerSettings`` fields (their defaults live
there); ``--preset`` and ``--set`` make its ``nfq``.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from learner.core.settings import PRESETS
from learner.service.checkpoint import CheckpointError
from learner.service.process import LearnerService
from learner.service.settings import LearnerSettings, learner_nfq
from protocol import telemetry, transport
from protocol.commandline import (
    Parser,
    default_state_dir,
    number,
    settings_from,
    settings_options,
    stop_event,
    whole,
)
from protocol.golfcart import DataError, load_transitions, session_files
from protocol.signing import SnapshotSigner
from simulator.plant import ParamsError, load_params

log = logging.getLogger("dcmotor.learner")

FEEDING = ("sim_weight", "sim_weight_halflife", "sim_window", "fit_intake_sim_rows", "real_share", "iteration_budget_s")
CART = ("cart_epsilon", "cart_epsilon_final", "cart_epsilon_episodes", "validate_every_s", "validate_every_iterations",
        "model_every_s", "model_min_episodes", "model_window_episodes")
"""``LearnerSettings`` fields a user sets from the command line."""


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="dcmotor learner", description="refit NFQ continuously on every actor's transitions and "
                                                        "publish a weight snapshot after every iteration")
    parser.add_argument("--state-dir", metavar="DIR", default=None,
                        help="dataset, checkpoint and version reservation (default ~/.local/state/dcmotor-rl/<run>/learner); "
                             "a restart with the same directory resumes")
    parser.add_argument("--data", nargs="+", metavar="NPZ", help="recorded golf-cart sessions to learn from before any actor comes")
    parser.add_argument("--preset", choices=PRESETS, default="tuned", help="NFQ settings to start from (default tuned)")
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="NFQSettings fields, e.g. gamma=0.98")
    settings_options(parser, LearnerSettings, FEEDING, "what the fit keeps")
    settings_options(parser, LearnerSettings, CART, "the cart, the published network and the model of the cart")
    parser.add_argument("--model-params", metavar="FILE", default=None,
                        help="the plant parameter file the model of the cart starts from (default: the shipped one)")
    parser.add_argument("--signing-key", metavar="FILE", help="sign every snapshot with this Ed25519 key (dcmotor keys: "
                                                            "snapshot-signing.key); actors with --verify-key need it")
    parser.add_argument("--seconds", type=number(0, above=True), help="stop after this long")
    parser.add_argument("--threads", type=whole(1), default=1, help="torch threads (default 1)")
    parser.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))
    transport.add_options(parser, listens_by_default=True)
    telemetry.add_options(parser)
    return parser


def main(argv: list[str]) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    prog = parser.prog
    logging.basicConfig(level=args.log_level, format="%(asctime)s learner %(levelname)s %(message)s")
    try:
        nfq = learner_nfq(args.set, args.preset)
        if args.model_params:
            load_params(args.model_params)  # a bad file is refused here, naming it
        settings = settings_from(args, LearnerSettings, nfq=nfq, model_prior=args.model_params)
        config = transport.config_from_options(args, listens_by_default=True)
        data = [str(p) for p in session_files(args.data)] if args.data else None
        if data:
            load_transitions(data)  # refused here, with the file named, rather than in the fit process
        if args.signing_key:
            SnapshotSigner(args.signing_key, args.run)
    except (ValueError, DataError, ParamsError, transport.TransportError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    sys.setswitchinterval(0.001)  # the receiver and the committer take turns quickly
    state_dir = Path(args.state_dir) if args.state_dir else default_state_dir(args.run, "learner")
    stop = stop_event(args.seconds)
    try:
        with transport.open_session(config, "learner session", should_stop=stop.is_set) as session:
            service = LearnerService(settings, session, args.run, state_dir, data, args.rerun_save, args.rerun_connect,
                                     args.threads, args.signing_key)
            log.info("learner %s on run '%s', state in %s", service.id, args.run, state_dir)
            service.run(stop.is_set)
    except (transport.TransportError, CheckpointError) as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 2
    except RuntimeError as error:
        print(f"{prog}: {error}", file=sys.stderr)
        return 1
    return 0
