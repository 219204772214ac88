"""The ``dcmotor`` command: one entry point, one subcommand per job.

Each subcommand lives in the package that owns it and is imported only when run, so that
``dcmotor virtual-cart`` never loads torch and ``dcmotor train`` never loads pyserial.
"""

from __future__ import annotations

import importlib
import sys

SUBCOMMANDS = {
    "train": ("learner.commands.train:main", "learn in simulation (the main job): NFQ on the 1-NN or physics simulator"),
    "evaluate": ("deploy.evaluate:main", "run a saved policy greedily from the 100 fixed starts"),
    "reference": ("learner.references.command:main", "the controllers NFQ is measured against (oracle, PID, bang-bang, the authors' nets, SB3 DQN)"),
    "reproduce": ("learner.commands.reproduce:main", "the paper's Fig. 3 sweeps and best-settings run, next to the paper's numbers"),
    "identify": ("simulator.plant.identify:main", "fit the physics plant's effects to golf-cart sessions"),
    "virtual-cart": ("simulator.virtual_cart:main", "serve the physics plant on a pseudo-terminal, speaking the firmware's protocol"),
    "learner": ("learner.service.command:main", "the learner process: refit NFQ on every actor's transitions, publish snapshots"),
    "actor": ("actor.commands.hardware:main", "the hardware actor: drive the cart at 50 Hz over its serial port"),
    "sim-actor": ("actor.commands.sim:main", "simulator actors (1-NN or physics), one process each"),
    "router": ("deploy.router:main", "a Zenoh router for actors and learners on other machines"),
    "keys": ("deploy.credentials:main", "certificates, passwords, the snapshot-signing key and Zenoh configs for a deployment"),
    "up": ("deploy.up:main", "the whole system on this machine: learner, virtual cart, hardware actor, sim actors"),
    "gap": ("deploy.gap:main", "diagnose the sim-to-real gap: where it lies, which unmodelled effect, how far it shrinks"),
}


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print("usage: dcmotor <command> [options]\n\ncommands:")
        for name, (_, help_text) in SUBCOMMANDS.items():
            print(f"  {name:<14} {help_text}")
        print("\n'dcmotor <command> --help' describes a command's options.")
        return 0
    name, rest = argv[0], argv[1:]
    if name not in SUBCOMMANDS:
        print(f"dcmotor: unknown command '{name}'; known: {', '.join(SUBCOMMANDS)}", file=sys.stderr)
        return 2
    module_name, function_name = SUBCOMMANDS[name][0].split(":")
    function = getattr(importlib.import_module(module_name), function_name)
    return int(function(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
