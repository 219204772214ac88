"""Whom a courier speaks for (``CourierIdentity``) and how often it does what (``CourierSettings``).

Every default is written once, here. The one a user may set, ``drain_seconds``, is a flag of
``dcmotor actor`` and ``dcmotor sim-actor`` made from its field (``protocol.commandline``).
How an actor sends depends on what it is (``preset``):

| actor                              | batches                          | unacknowledged rows   | priority         |
|------------------------------------|----------------------------------|-----------------------|------------------|
| the cart                           | every tick (10 ms)               | no bound (never waits) | INTERACTIVE_HIGH |
| a simulator paced at 50 Hz         | every tick                       | at most 200k          | INTERACTIVE_HIGH |
| a simulator not paced at 50 Hz     | 1024 rows, or 0.25 s             | at most 200k          | DATA_LOW         |

A free-running simulator's courier ticks every 50 ms, the others' every 10 ms.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path

from protocol.keys import actor_source

SIMULATOR_FLOW = {"max_unacked_rows": 200_000}
"""Simulators run no further ahead of the learner than 200k unacknowledged rows (CourierSettings)."""
GATHERED_BATCHES = {"min_batch_rows": 1024, "max_batch_wait_s": 0.25, "urgent": False}
"""How simulators that are not paced at 50 Hz send: large batches (a paced one, like the cart, sends every tick)."""
FREE_RUNNING = {"tick_s": 0.05}
"""A free-running simulator's courier ticks every 50 ms: its batches gather a thousand rows anyway,
and every tick costs the CPU it shares with the fit a wake-up and some Python."""


@dataclass(frozen=True)
class CourierIdentity:
    """Whom a courier speaks for, whom it trusts, and where it keeps what survives a restart."""

    run: str
    actor: str
    simulator: str
    """What the actor acts in ('cart', 'knn', 'physics'), named in every batch it sends."""
    state_dir: Path
    """The journal and the newest snapshot version live here (one directory per actor id; keep it
    to keep the numbering)."""
    verify_key: str | None = None
    """The learner's public key: act only on snapshots it signed (``protocol.signing``)."""


@dataclass(frozen=True)
class CourierSettings:
    """How often an actor's courier does what, and how much it sends at once."""

    tick_s: float = 0.01
    batch_rows: int = 2048
    """Transitions per message at most."""
    min_batch_rows: int = 1
    """Rows gathered before a batch goes out, unless ``max_batch_wait_s`` has passed since the last
    one. The hardware actor sends every tick (1, 0 s: latency matters); free-running simulators
    gather (a message costs the learner about as much as a thousand rows in it)."""
    max_batch_wait_s: float = 0.0
    urgent: bool = True
    """Send transitions at Zenoh priority INTERACTIVE_HIGH, which the learner takes before the rest
    (the cart, and actors paced at 50 Hz); gathering simulators send at DATA_LOW."""
    max_unacked_rows: int = 0
    """Take no more rows from the loop while this many are unacknowledged (0: no bound, the
    hardware actor: its loop never waits). A simulator then waits on its full ring, so that it
    produces no faster than the learner stores: flow control, as a rate limiter would."""
    resend_after_s: float = 2.0
    """Send a batch again when it is unacknowledged this long and the learner has acknowledged
    nothing new meanwhile (a slow learner is not flooded); each further resend waits twice as
    long, up to ``resend_max_s``. A batch the learner has overtaken (it holds later ones) was
    lost on the way and goes again at once, as does everything when a learner (re)appears."""
    resend_max_s: float = 30.0
    resend_every_s: float = 0.1
    """How often the journal is scanned for batches to send again."""
    resend_window_rows: int = 65_536
    """Rows sent in the last ``resend_after_s`` and not yet acknowledged, at most, before a resend
    waits: resending keeps pace with what the learner takes in (as TCP's window does) instead of
    flooding it after an outage."""
    sync_every_s: float = 0.5
    status_every_s: float = 1.0
    telemetry_every_s: float = 0.25
    drain_seconds: float = 3.0
    """At a stop, wait this long for the learner to acknowledge what is left (the rest stays in the
    journal and goes out at the next start)."""


def preset(actor: str, gathers: bool, free_running: bool = False) -> CourierSettings:
    """The settings an actor sends with (module doc): a simulator's flow bound, large batches for
    one that ``gathers`` (not paced at 50 Hz), and a slower tick for one ``free_running``."""
    changes = {**(SIMULATOR_FLOW if actor_source(actor) == "sim" else {}), **(GATHERED_BATCHES if gathers else {}),
               **(FREE_RUNNING if free_running else {})}
    return dataclasses.replace(CourierSettings(), **changes)
