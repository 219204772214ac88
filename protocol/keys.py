"""Zenoh key expressions of a run: who publishes what, under ``dcmotor/<run>/``.

| key                                      | publisher        | message (``protocol.wire``) |
|------------------------------------------|------------------|-----------------------------|
| ``dcmotor/<run>/actor/<id>/transitions`` | actor ``<id>``   | ``Transitions``             |
| ``dcmotor/<run>/actor/<id>/episodes``    | actor ``<id>``   | ``Episode``                 |
| ``dcmotor/<run>/actor/<id>/status``      | actor ``<id>``   | ``Status``                  |
| ``dcmotor/<run>/learner/snapshot``       | the learner      | ``Snapshot`` (also a queryable: a get returns the newest) |
| ``dcmotor/<run>/learner/ack/<id>``       | the learner      | ``Ack`` for actor ``<id>``  |
| ``dcmotor/<run>/learner/model``          | the learner      | ``Model``: its model of the cart, for sim actors (also a queryable) |
| ``dcmotor/<run>/learner/status``         | the learner      | ``Status``                  |
| ``dcmotor/<run>/learner/status/<id>``    | the learner      | ``Status``: its figures about actor ``<id>`` |
| ``dcmotor/<run>/alive/actor/<id>``       | liveliness token of actor ``<id>`` |    |
| ``dcmotor/<run>/alive/learner``          | liveliness token of the learner    |    |

A run name and an actor id are 1-64 characters of letters, digits, ``_``, ``-`` and ``.``;
an actor id starts with ``cart-`` (hardware, real transitions) or ``sim-`` (a simulator).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "dcmotor"
_NAME = re.compile(r"[A-Za-z0-9_.\-]{1,64}")
ACTOR_PREFIXES = {"cart-": "real", "sim-": "sim"}
"""Actor id prefix -> the kind of transitions that actor makes."""


def check_run(run: str) -> str:
    """The run name, or a ValueError naming what is wrong with it."""
    if not isinstance(run, str) or not _NAME.fullmatch(run) or run.strip(".") == "":
        raise ValueError(f"run name {run!r} is not 1-64 letters, digits, '_', '-' or '.' (Zenoh keys cannot hold "
                         "'/', '*', '$', '#', '?', spaces or an empty name)")
    return run


def check_actor(actor: str) -> str:
    """The actor id, or a ValueError naming what is wrong with it."""
    if not isinstance(actor, str) or not _NAME.fullmatch(actor) or not any(actor.startswith(p) for p in ACTOR_PREFIXES):
        raise ValueError(f"actor id {actor!r} must be 'cart-...' (hardware) or 'sim-...' (simulator), "
                         "then letters, digits, '_', '-' or '.', 64 characters at most")
    if actor in ACTOR_PREFIXES:
        raise ValueError(f"actor id {actor!r} needs a name after the prefix")
    return actor


def actor_source(actor: str) -> str:
    """'real' for a hardware actor, 'sim' for a simulator."""
    return next(kind for prefix, kind in ACTOR_PREFIXES.items() if check_actor(actor).startswith(prefix))


@dataclass(frozen=True)
class RunKeys:
    """Every key of one run."""

    run: str

    def __post_init__(self) -> None:
        check_run(self.run)

    @property
    def base(self) -> str:
        return f"{ROOT}/{self.run}"

    def transitions(self, actor: str = "*") -> str:
        return f"{self.base}/actor/{_actor_part(actor)}/transitions"

    def transitions_wake(self) -> str:
        """A key among every actor's transitions that no actor may send on (its id is no actor's):
        the learner wakes its own receiver with it at a stop, a put that never leaves its session."""
        return f"{self.base}/actor/wake/transitions"

    def episodes(self, actor: str = "*") -> str:
        return f"{self.base}/actor/{_actor_part(actor)}/episodes"

    def actor_status(self, actor: str = "*") -> str:
        return f"{self.base}/actor/{_actor_part(actor)}/status"

    @property
    def snapshot(self) -> str:
        return f"{self.base}/learner/snapshot"

    def ack(self, actor: str = "*") -> str:
        return f"{self.base}/learner/ack/{_actor_part(actor)}"

    @property
    def model(self) -> str:
        """The learner's model of the cart, for the sim actors (latest wins; queryable)."""
        return f"{self.base}/learner/model"

    @property
    def learner_status(self) -> str:
        return f"{self.base}/learner/status"

    def learner_status_of(self, actor: str = "*") -> str:
        """The learner's heartbeat about one actor (what it holds of it), one key per actor."""
        return f"{self.base}/learner/status/{_actor_part(actor)}"

    def alive_actor(self, actor: str = "*") -> str:
        return f"{self.base}/alive/actor/{_actor_part(actor)}"

    @property
    def alive_learner(self) -> str:
        return f"{self.base}/alive/learner"

    @property
    def everything(self) -> str:
        return f"{self.base}/**"

    def actor_of(self, key: str) -> str | None:
        """The actor id in an actor key, an ack key or a learner's status about an actor, else None."""
        parts = str(key).split("/")
        prefix = self.base.split("/")
        if parts[:len(prefix)] != prefix or len(parts) < len(prefix) + 2:
            return None
        rest = parts[len(prefix):]
        if rest[0] == "actor" and len(rest) == 3:
            return rest[1]
        if rest[0] == "learner" and rest[1] in ("ack", "status") and len(rest) == 3:
            return rest[2]
        return None


def _actor_part(actor: str) -> str:
    """An actor id checked, or the wildcard ``*`` (every actor) as it is."""
    return actor if actor == "*" else check_actor(actor)
