"""Which simulator a command runs on (``--sim``, ``--data``, ``--params``), decided and checked before any work.

The rule, the same for ``dcmotor train``, ``evaluate``, ``reference`` and ``sim-actor`` (whose
``--sim`` is physics unless told otherwise, and never auto):

- ``--sim knn`` is the paper's 1-NN over ``--data`` (default: the shared recordings); ``--params``
  with it is refused, since the 1-NN model would not read it.
- ``--sim physics`` is the identified plant of ``--params`` (default: the shipped file); ``--data``
  with it is refused, for the same reason.
- ``--sim auto`` (the default): ``--params`` alone means physics, ``--data`` means 1-NN, both at
  once are refused (say which with ``--sim``); with neither, 1-NN where the shared recordings are
  present, else physics.
- ``dcmotor evaluate`` without ``--sim``, ``--data`` or ``--params`` uses the simulator recorded in
  the policy file (``simulator.evaluation.simulator_record``); files older than the record get ``auto``.

A command for which an option means something besides the simulator (``reference pid`` tunes its
gains on ``--params``; ``reference authors_nets`` reads its networks from ``--data``) says so, and
the option is then not refused.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

from protocol.commandline import InputError
from protocol.golfcart import DEFAULT_DATA_DIR, DataError, session_files
from simulator.dynamics import Dynamics

SIM_CHOICES = ("auto", "knn", "physics")
MODEL = "model"
"""A sim actor's simulator that follows the learner's model of the cart (``protocol.wire.Model``)."""


def add_simulator_options(parser: argparse.ArgumentParser, recorded: bool = False, default: str | None = None) -> None:
    """``--sim``, ``--data``, ``--params``; ``recorded``: the default is the policy file's own simulator;
    ``default``: a command that runs one kind unless told otherwise (``dcmotor sim-actor``: physics)
    offers knn and physics only, that one by default."""
    if default is not None:
        parser.add_argument("--sim", choices=(*SIM_CHOICES[1:], MODEL), default=default,
                            help=f"simulator: knn (the paper's 1-NN over recorded data), physics (the identified "
                                 f"plant) or model (the learner's model of the cart: the plant of --params, or the "
                                 f"shipped one, until the learner publishes its own) (default {default})")
    else:
        shown = ("the one the policy was trained on (recorded in the file), else auto" if recorded else "auto")
        parser.add_argument("--sim", choices=SIM_CHOICES, default=None,
                            help=f"simulator: knn (the paper's 1-NN over recorded data), physics (the identified plant) "
                                 f"or auto: physics when only --params is given, 1-NN when --data is given or the shared "
                                 f"recordings are present, else physics (default: {shown})")
    parser.add_argument("--data", nargs="+", default=None,
                        help=f"golf-cart .npz files or directories for the 1-NN simulator (default {DEFAULT_DATA_DIR}); "
                             f"refused with --sim physics, which would not read them")
    parser.add_argument("--params", default=None,
                        help="physics plant parameter file (default: the shipped one); refused with --sim knn, "
                             "which would not read it")


@dataclass(frozen=True)
class SimulatorChoice:
    """A decided simulator: ``knn`` over ``data`` (session files) or ``physics`` of ``params`` (None: shipped)."""

    kind: str
    data: tuple[Path, ...] = ()
    params: Path | None = None
    why: str = ""
    """Why this one (for the line a command prints)."""

    def record(self) -> dict:
        """The policy file's ``simulator`` field for this choice."""
        from protocol.policy_file import simulator_record
        return simulator_record(self.kind, self.data, self.params)


def choose_simulator(args: argparse.Namespace, recorded: dict | None = None, source: str = "",
                     data_used_otherwise: bool = False, params_used_otherwise: bool = False) -> SimulatorChoice:
    """The simulator ``args`` ask for (module doc), with its files checked to exist; InputError otherwise.

    ``recorded``: a policy file's simulator record, used when no option names one (``source``
    names the file); ``*_used_otherwise``: the command reads that option for something else too."""
    sim, data, params = args.sim, args.data, args.params
    if sim == MODEL:
        if data:
            raise InputError("--data is the 1-NN simulator's recordings; --sim model runs a plant (drop it)")
        return SimulatorChoice(MODEL, (), _params_file(params, "--params"),
                               "the learner's model of the cart, starting from the shipped plant" if params is None
                               else f"the learner's model of the cart, starting from {params}")
    if sim is None and recorded is not None and not data and not params:
        return _from_record(recorded, source)
    sim = sim or "auto"
    if sim == "knn" and params and not params_used_otherwise:
        raise InputError("--params is the physics plant's parameter file; --sim knn would not read it "
                         "(drop it, or use --sim physics)")
    if sim == "physics" and data and not data_used_otherwise:
        raise InputError("--data is the 1-NN simulator's recordings; --sim physics would not read them "
                         "(drop it, or use --sim knn)")
    if sim == "auto":
        if data and params and not (data_used_otherwise or params_used_otherwise):
            raise InputError("--data (1-NN) and --params (physics) name two simulators; choose one with --sim knn "
                             "or --sim physics")
        if params and not data:
            sim, why = "physics", "--params given"
        elif data:
            sim, why = "knn", "--data given"
        elif DEFAULT_DATA_DIR.is_dir() and any(DEFAULT_DATA_DIR.glob("*.npz")):
            sim, why = "knn", f"auto: the shared recordings at {DEFAULT_DATA_DIR} are present"
        else:
            sim, why = "physics", f"auto: no recordings at {DEFAULT_DATA_DIR}"
    else:
        why = f"--sim {sim}"
    if sim == "knn":
        try:
            files = tuple(session_files(list(data) if data else DEFAULT_DATA_DIR))
        except DataError as error:
            raise InputError(f"--data: {error}") from None
        return SimulatorChoice("knn", files, None, why)
    return SimulatorChoice("physics", (), _params_file(params, "--params"), why)


def _from_record(recorded: dict, source: str) -> SimulatorChoice:
    why = f"the one {source} was trained on"
    hint = "; name another with --sim, --data or --params"
    if recorded["kind"] == "knn":
        try:
            files = tuple(session_files(recorded["data"]))
        except DataError as error:
            raise InputError(f"{source}: field 'simulator' records the 1-NN simulator over files that are gone "
                             f"({error}){hint}") from None
        return SimulatorChoice("knn", files, None, why)
    try:
        return SimulatorChoice("physics", (), _params_file(recorded["params"], f"{source}: field 'simulator.params'"), why)
    except InputError as error:
        raise InputError(f"{error}{hint}") from None


def _params_file(params: str | None, what: str) -> Path | None:
    if params is None:
        return None
    path = Path(params)
    if not path.is_file():
        raise InputError(f"{what} {path}: {'is a directory, not a parameter file' if path.is_dir() else 'no such file'}")
    return path


def build_simulator(choice: SimulatorChoice, what: str = "", wheels: int = 1,
                    seed: int | None = None) -> tuple[Dynamics, str]:
    """The chosen simulator, loaded (files validated: DataError/ParamsError become InputError), and a
    one-line description that says why it was chosen. ``wheels``, ``seed``: the physics plant's slots
    to start with and the seed of its noise (the 1-NN model has neither)."""
    if choice.kind == "knn":
        from simulator.knn import KnnDynamics
        try:
            dynamics = KnnDynamics.from_files(list(choice.data))
        except ValueError as error:  # DataError, or recordings without both actions
            raise InputError(f"{what or '--data'}: {error}") from None
        description = (f"1-NN over {len(dynamics)} recorded transitions "
                       f"({len(dynamics.transitions.sources)} files)")
    else:
        from simulator.plant import ParamsError, PlantDynamics, load_params
        try:
            params = load_params(choice.params)
        except ParamsError as error:
            raise InputError(f"{what or '--params'}: {error}") from None
        dynamics = PlantDynamics(params, n=wheels, seed=seed)
        description = f"physics plant ({choice.params or 'shipped parameters'})" if choice.kind != MODEL else \
            "the learner's model of the cart"
    return dynamics, f"{description}; {choice.why}" if choice.why else description
