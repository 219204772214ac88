"""What a courier is started with, as one typed value across the process seam (msgspec JSON).

The hardware actor's loop starts its courier as a process of its own (``python -m actor.courier
RING CAPACITY LAUNCH``); a sim actor runs it as a thread. Either way the courier gets one
``CourierLaunch``; across the process seam it travels as JSON, and is checked as it is decoded
(types, the run name, the actor id): ``LaunchError`` names what is wrong.

| field                              | what                                                        |
|------------------------------------|-------------------------------------------------------------|
| ``identity``                       | ``CourierIdentity``: run, actor, simulator, state folder, verify key |
| ``settings``                       | ``CourierSettings``: how often it does what (``preset``, ``--drain-seconds``) |
| ``zenoh_config``, ``connect``, ``listen`` | where its session goes (``network``: ``protocol.transport.NetworkOptions``) |
| ``rerun_save``, ``rerun_connect``  | its part of the run's Rerun recording                        |
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import msgspec

from actor.courier.settings import CourierIdentity, CourierSettings
from protocol.keys import check_actor, check_run
from protocol.transport import NetworkOptions


class LaunchError(ValueError):
    """Launch settings that are not a valid ``CourierLaunch``."""


class CourierLaunch(msgspec.Struct, frozen=True, forbid_unknown_fields=True):
    """Everything one courier is started with."""

    identity: CourierIdentity
    settings: CourierSettings = msgspec.field(default_factory=CourierSettings)
    zenoh_config: str | None = None
    connect: tuple[str, ...] | None = None
    listen: tuple[str, ...] | None = None
    rerun_save: str | None = None
    rerun_connect: str | None = None

    def __post_init__(self) -> None:
        check_run(self.identity.run)
        check_actor(self.identity.actor)

    @property
    def network(self) -> NetworkOptions:
        return NetworkOptions(self.identity.run, self.zenoh_config, self.connect, self.listen)

    def encode(self) -> str:
        return msgspec.json.encode(self, enc_hook=_encode_path).decode()

    @classmethod
    def decode(cls, text: str | bytes) -> "CourierLaunch":
        """The launch ``text`` encodes; LaunchError naming the field otherwise."""
        try:
            return msgspec.json.decode(text, type=cls, dec_hook=_decode_path)
        except (msgspec.ValidationError, msgspec.DecodeError) as error:
            raise LaunchError(f"courier launch settings: {error}") from None


def _encode_path(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    raise NotImplementedError(f"cannot encode {type(value).__name__}")


def _decode_path(kind: type, value: Any) -> Any:
    if kind is Path and isinstance(value, str):
        return Path(value)
    raise NotImplementedError(f"cannot decode {kind}")
