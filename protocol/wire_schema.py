"""What is legal on the wire: the limits, the error classes, the msgspec structs whose field names
are the msgpack map keys, and the value checks beyond types (shapes, finite values, ranges).

``protocol.wire`` builds on it (the messages as the processes use them, ``encode``, ``decode``) and
re-exports the limits and errors, so that every process names them as ``wire.X``; ``WIRE.md`` is
the same contract in prose.
"""

from __future__ import annotations

import math
from typing import Annotated, Literal, Union

import msgspec
import numpy as np

from protocol.keys import actor_source, check_actor
from protocol.policy import FEATURES, VALUE_TRANSFORMS, Weights, check_chain, feature_columns

SCHEMA = 2
"""The schema version this build writes and the only one it reads (1 put the snapshot's signature
inside the map it signed; 2 signs the snapshot's body bytes as sent)."""
MAX_MESSAGE_BYTES = 8 << 20
"""Larger payloads are refused before they are parsed."""
MAX_ROWS = 65_536
"""Transitions in one batch at most."""
MAX_LAYERS, MAX_WIDTH = 8, 1024
STATE_WIDTH = len(FEATURES)
END_CODES = {"none": 0, "forbidden": 1, "time_limit": 2, "aborted": 3}
"""Why an episode ended: it did not, it entered the forbidden set (terminal), it reached its step
limit (truncated), or the actor stopped it (device lost, shutdown). A transition's ``end`` is one
of the first three (``ROW_END_MAX``): an aborted episode's rows simply stop, and only its
``episode`` message says 'aborted'."""
ROW_END_MAX = END_CODES["time_limit"]
END_NAMES = {code: name for name, code in END_CODES.items()}
START_RULES = ("uniform", "gaussian")
SIGNATURE_BYTES = 64
"""An Ed25519 signature; a snapshot's ``signature`` is empty (unsigned) or this long."""


class WireError(ValueError):
    """A message that cannot be accepted; the text names the field and what is wrong."""


class MessageTooLargeError(WireError):
    """The payload exceeds MAX_MESSAGE_BYTES."""


class MalformedMessageError(WireError):
    """Not msgpack, not a map, a field of the wrong type, missing or unknown."""


class UnknownSchemaError(WireError):
    """A schema version this build does not read."""


class UnknownKindError(WireError):
    """A ``kind`` this build does not know, or not the one the key carries."""


class InvalidFieldError(WireError):
    """A well-typed field with a wrong shape, a non-finite value or a value out of range."""


# --- the typed structs on the wire (field names are the msgpack map keys) ---------------------

NonNegative = Annotated[int, msgspec.Meta(ge=0)]
Name = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]


class OnWire(msgspec.Struct, tag_field="kind", forbid_unknown_fields=True):
    schema: int


class OnWireTransitions(OnWire, tag="transitions"):
    actor: Name
    source: Literal["real", "sim"]
    simulator: Annotated[str, msgspec.Meta(max_length=32)]
    first_seq: NonNegative
    count: Annotated[int, msgspec.Meta(ge=1, le=MAX_ROWS)]
    episode: bytes
    step: bytes
    t_monotonic: bytes
    t_wall: bytes
    state: bytes
    action: bytes
    command: bytes
    cost: bytes
    next_state: bytes
    end: bytes
    policy_version: bytes
    period_ms: bytes


class OnWireEpisode(OnWire, tag="episode"):
    actor: Name
    episode: NonNegative
    steps: NonNegative
    cost: float
    success: bool
    start_requested: float
    start_actual: float
    epsilon: float
    policy_version: NonNegative
    end: Literal["forbidden", "time_limit", "aborted"]
    first_seq: NonNegative
    t_wall: float


class OnWireLayer(msgspec.Struct, forbid_unknown_fields=True):
    fan_in: Annotated[int, msgspec.Meta(ge=1, le=MAX_WIDTH)]
    fan_out: Annotated[int, msgspec.Meta(ge=1, le=MAX_WIDTH)]
    weight: bytes
    bias: bytes


class OnWireDirections(msgspec.Struct, forbid_unknown_fields=True):
    epsilon: float
    start_rule: Literal["uniform", "gaussian"]
    start_width: float


class OnWireSnapshotBody(msgspec.Struct, forbid_unknown_fields=True):
    """What a snapshot says; its msgpack travels as the ``body`` bytes that the signature covers."""

    learner: Name
    version: Annotated[int, msgspec.Meta(ge=1)]
    iteration: NonNegative
    dataset_rows: NonNegative
    features: Annotated[list[str], msgspec.Meta(min_length=1, max_length=len(FEATURES))]
    input_scale: Annotated[list[float], msgspec.Meta(min_length=1, max_length=len(FEATURES))]
    value_transform: str
    layers: Annotated[list[OnWireLayer], msgspec.Meta(min_length=1, max_length=MAX_LAYERS)]
    directions: OnWireDirections
    t_wall: float
    sim_directions: OnWireDirections | None = None
    """What simulator actors do (None: the same as ``directions``, which the cart follows)."""


class OnWireSnapshot(OnWire, tag="snapshot"):
    """The envelope: the body's bytes exactly as signed, and the signature (empty: unsigned)."""

    body: bytes
    signature: bytes = b""


class OnWireAck(OnWire, tag="ack"):
    learner: Name
    actor: Name
    upto: NonNegative
    ranges: Annotated[list[tuple[NonNegative, NonNegative]], msgspec.Meta(max_length=256)]
    t_wall: float


class OnWireStatus(OnWire, tag="status"):
    role: Literal["actor", "learner", "router", "up"]
    id: Name
    t_wall: float
    values: Annotated[dict[Annotated[str, msgspec.Meta(max_length=64)], float], msgspec.Meta(max_length=256)]
    text: Annotated[str, msgspec.Meta(max_length=512)] = ""


Key = Annotated[str, msgspec.Meta(min_length=1, max_length=64)]


class OnWireModel(OnWire, tag="model"):
    """The learner's model of the cart: a physics-plant parameter document the sim actors run."""

    learner: Name
    version: Annotated[int, msgspec.Meta(ge=1)]
    format: Annotated[str, msgspec.Meta(max_length=32)]
    motor: Annotated[dict[Key, float], msgspec.Meta(max_length=32)]
    effects: Annotated[dict[Key, Annotated[dict[Key, Union[bool, float]], msgspec.Meta(max_length=32)]],
                       msgspec.Meta(max_length=64)]
    figures: Annotated[dict[Key, float], msgspec.Meta(max_length=64)]
    rows: NonNegative
    t_wall: float


class OnWireHeader(msgspec.Struct):
    """Read first, so that an unknown version is named as such rather than as a type error."""

    schema: object = None
    kind: object = None


class OnWireBatchHeader(msgspec.Struct):
    """What a transitions message says of itself; its arrays are skipped (``wire.peek_transitions``)."""

    schema: object = None
    kind: object = None
    actor: str = ""
    source: str = ""
    first_seq: int = 0
    count: int = 0
    end: bytes = b""


DECODER = msgspec.msgpack.Decoder(Union[OnWireTransitions, OnWireEpisode, OnWireSnapshot, OnWireAck, OnWireStatus,
                                          OnWireModel])
HEADER_DECODER = msgspec.msgpack.Decoder(OnWireHeader)
BATCH_HEADER_DECODER = msgspec.msgpack.Decoder(OnWireBatchHeader)
BODY_DECODER = msgspec.msgpack.Decoder(OnWireSnapshotBody)
ENCODER = msgspec.msgpack.Encoder()
KINDS = ("transitions", "episode", "snapshot", "ack", "status", "model")


# name: (dtype, columns); each array has ``count`` rows
TRANSITION_ARRAYS: dict[str, tuple[str, int]] = {
    "episode": ("<i8", 1), "step": ("<i4", 1), "t_monotonic": ("<f8", 1), "t_wall": ("<f8", 1),
    "state": ("<f8", STATE_WIDTH), "action": ("u1", 1), "command": ("<f8", 1), "cost": ("<f8", 1),
    "next_state": ("<f8", STATE_WIDTH), "end": ("u1", 1), "policy_version": ("<i8", 1), "period_ms": ("<f4", 1),
}


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise InvalidFieldError(f"{name}: not a finite number")


_DTYPES = {name: np.dtype(dtype) for name, (dtype, _) in TRANSITION_ARRAYS.items()}
FLOAT32 = np.dtype("<f4")


def _array(name: str, data: bytes, dtype: np.dtype, shape: tuple[int, ...], values: bool = True) -> np.ndarray:
    # a replay decodes every stored batch (the cart sends a row per batch): math.prod, not np.prod
    expected = math.prod(shape) * dtype.itemsize
    if len(data) != expected:
        raise InvalidFieldError(f"{name}: {len(data)} bytes, expected {expected} ({dtype.name} x {shape})")
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    if values and dtype.kind == "f" and not np.isfinite(array).all():
        raise InvalidFieldError(f"{name}: holds NaN or infinite values")
    return array


def check_values(wire: OnWire, values: bool = True) -> dict[str, object] | None:
    """Shapes, finiteness and ranges beyond what the typed decode checks; the arrays decoded. With
    ``values`` False a transitions message's shapes only (``wire.decode(stored=True)``)."""
    if isinstance(wire, OnWireTransitions):
        arrays = {name: _array(f"transitions.{name}", getattr(wire, name), _DTYPES[name],
                               (wire.count,) if width == 1 else (wire.count, width), values)
                  for name, (_, width) in TRANSITION_ARRAYS.items()}
        if not values:
            return arrays
        _check_actor(wire.actor, wire.source)
        _range("transitions.action", arrays["action"], 0, 1)
        _range("transitions.end", arrays["end"], 0, ROW_END_MAX)
        for name in ("episode", "step", "policy_version"):
            _range(f"transitions.{name}", arrays[name], 0, None)
        for name in ("state", "next_state"):
            _range(f"transitions.{name} (commands)", arrays[name][:, 2:], -1.0, 1.0)
            _range(f"transitions.{name} (pos, vel)", arrays[name][:, :2], -1e3, 1e3)
        _range("transitions.command", arrays["command"], -1.0, 1.0)
        _range("transitions.cost", arrays["cost"], 0.0, 1e3)
        _range("transitions.period_ms", arrays["period_ms"], 0.0, 1e7)
        return arrays
    elif isinstance(wire, OnWireEpisode):
        _check_actor(wire.actor, None)
        _finite("episode", wire.cost, wire.start_requested, wire.start_actual, wire.epsilon, wire.t_wall)
        if not 0.0 <= wire.epsilon <= 1.0:
            raise InvalidFieldError(f"episode.epsilon: {wire.epsilon} outside [0, 1]")
    elif isinstance(wire, OnWireSnapshotBody):
        return {"layers": _check_snapshot(wire)}
    elif isinstance(wire, OnWireSnapshot):
        if len(wire.signature) not in (0, SIGNATURE_BYTES):
            raise InvalidFieldError(f"snapshot.signature: {len(wire.signature)} bytes, expected 0 (unsigned) or "
                                    f"{SIGNATURE_BYTES} (Ed25519)")
    elif isinstance(wire, OnWireAck):
        _check_actor(wire.actor, None)
        _finite("ack.t_wall", wire.t_wall)
        if any(lo >= hi or lo < wire.upto for lo, hi in wire.ranges):
            raise InvalidFieldError("ack.ranges: each range must be [lo, hi) with upto <= lo < hi")
    elif isinstance(wire, OnWireStatus):
        _finite("status", wire.t_wall, *wire.values.values())
    elif isinstance(wire, OnWireModel):
        _finite("model", wire.t_wall, *wire.motor.values(), *wire.figures.values(),
                *(float(v) for values in wire.effects.values() for v in values.values()))
    return None


def _range(name: str, values: np.ndarray, low: float, high: float | None) -> None:
    if values.size and (values.min() < low or (high is not None and values.max() > high)):
        bound = f"[{low}, {high}]" if high is not None else f">= {low}"
        raise InvalidFieldError(f"{name}: values {values.min()}..{values.max()} outside {bound}")


def _check_actor(actor: str, source: str | None) -> None:
    try:
        check_actor(actor)
    except ValueError as error:
        raise InvalidFieldError(f"actor: {error}") from None
    if source is not None and actor_source(actor) != source:
        raise InvalidFieldError(f"source '{source}' does not match actor '{actor}' (cart- is real, sim- is sim)")


def _check_snapshot(wire: OnWireSnapshotBody) -> Weights:
    try:
        feature_columns(wire.features)
    except ValueError as error:
        raise InvalidFieldError(f"snapshot.features: {error}") from None
    if len(wire.input_scale) != len(wire.features):
        raise InvalidFieldError(f"snapshot.input_scale: {len(wire.input_scale)} factors for {len(wire.features)} features")
    _finite("snapshot.input_scale", *wire.input_scale)
    if any(v == 0 or abs(v) > 1e6 for v in wire.input_scale):
        raise InvalidFieldError("snapshot.input_scale: factors must be non-zero and at most 1e6")
    if wire.value_transform not in VALUE_TRANSFORMS:
        raise InvalidFieldError(f"snapshot.value_transform: {wire.value_transform!r} not one of {', '.join(VALUE_TRANSFORMS)}")
    for name, d in (("directions", wire.directions), ("sim_directions", wire.sim_directions)):
        if d is None:
            continue
        _finite(f"snapshot.{name}", d.epsilon, d.start_width)
        if not 0.0 <= d.epsilon <= 1.0 or not 0.0 <= d.start_width <= 1.0:
            raise InvalidFieldError(f"snapshot.{name}: epsilon and start_width must lie in [0, 1]")
    _finite("snapshot.t_wall", wire.t_wall)
    layers = []
    for index, layer in enumerate(wire.layers):
        w = _array(f"snapshot.layers[{index}].weight", layer.weight, FLOAT32, (layer.fan_in, layer.fan_out))
        b = _array(f"snapshot.layers[{index}].bias", layer.bias, FLOAT32, (layer.fan_out,))
        layers.append((w, b))
    try:
        check_chain(layers, len(wire.features))
    except ValueError as error:
        raise InvalidFieldError(f"snapshot.layers: {error} (features: {', '.join(wire.features)})") from None
    return layers
