"""Messages on the wire: msgpack maps with a schema version, validated field by field.

Every message is a msgpack map with ``schema`` (this build: ``SCHEMA``) and ``kind``; numeric
arrays travel as little-endian bytes whose length the row count fixes. ``decode`` checks the
size, the msgpack, the version, the kind, every field's type, every array's shape, that every
float is finite and every value in range, and raises a ``WireError`` subclass that says which
field is wrong. A receiver counts and logs such errors and goes on (``Rejections``).
``protocol/WIRE.md`` is the same contract in prose for a client in another language.

Nothing here is pickle: msgspec encodes and decodes plain msgpack against typed structs.
"""

from __future__ import annotations

import logging
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Annotated, Literal, Union

import msgspec
import numpy as np

from protocol.keys import actor_source, check_actor
from protocol.policy import (
    FEATURES,
    VALUE_TRANSFORMS,
    GreedyPolicy,
    Weights,
    check_chain,
    feature_columns,
)

log = logging.getLogger(__name__)

SCHEMA = 1
"""The schema version this build writes and the only one it reads."""
MAX_MESSAGE_BYTES = 8 << 20
"""Larger payloads are refused before they are parsed."""
MAX_ROWS = 65_536
"""Transitions in one batch at most."""
MAX_LAYERS, MAX_WIDTH = 8, 1024
STATE_WIDTH = len(FEATURES)
END_CODES = {"none": 0, "forbidden": 1, "time_limit": 2, "aborted": 3}
"""Why a transition ended its episode: it did not, it entered the forbidden set (terminal),
the episode reached its step limit (truncated), or the actor stopped it (device lost, shutdown)."""
END_NAMES = {code: name for name, code in END_CODES.items()}
START_RULES = ("uniform", "gaussian")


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


class _Wire(msgspec.Struct, tag_field="kind", forbid_unknown_fields=True):
    schema: int


class _Transitions(_Wire, tag="transitions"):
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


class _Episode(_Wire, tag="episode"):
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


class _Layer(msgspec.Struct, forbid_unknown_fields=True):
    fan_in: Annotated[int, msgspec.Meta(ge=1, le=MAX_WIDTH)]
    fan_out: Annotated[int, msgspec.Meta(ge=1, le=MAX_WIDTH)]
    weight: bytes
    bias: bytes


class _Directions(msgspec.Struct, forbid_unknown_fields=True):
    epsilon: float
    start_rule: Literal["uniform", "gaussian"]
    start_width: float


class _Snapshot(_Wire, tag="snapshot"):
    learner: Name
    version: Annotated[int, msgspec.Meta(ge=1)]
    iteration: NonNegative
    dataset_rows: NonNegative
    features: Annotated[list[str], msgspec.Meta(min_length=1, max_length=len(FEATURES))]
    input_scale: Annotated[list[float], msgspec.Meta(min_length=1, max_length=len(FEATURES))]
    value_transform: str
    layers: Annotated[list[_Layer], msgspec.Meta(min_length=1, max_length=MAX_LAYERS)]
    directions: _Directions
    t_wall: float
    signature: Annotated[bytes, msgspec.Meta(max_length=512)] = b""


class _Ack(_Wire, tag="ack"):
    learner: Name
    actor: Name
    upto: NonNegative
    ranges: Annotated[list[tuple[NonNegative, NonNegative]], msgspec.Meta(max_length=256)]
    t_wall: float


class _Status(_Wire, tag="status"):
    role: Literal["actor", "learner", "router", "up"]
    id: Name
    t_wall: float
    values: Annotated[dict[Annotated[str, msgspec.Meta(max_length=64)], float], msgspec.Meta(max_length=256)]
    text: Annotated[str, msgspec.Meta(max_length=512)] = ""


class _Header(msgspec.Struct):
    """Read first, so that an unknown version is named as such rather than as a type error."""

    schema: object = None
    kind: object = None


_DECODER = msgspec.msgpack.Decoder(Union[_Transitions, _Episode, _Snapshot, _Ack, _Status])
_HEADER = msgspec.msgpack.Decoder(_Header)
_ENCODER = msgspec.msgpack.Encoder()
KINDS = ("transitions", "episode", "snapshot", "ack", "status")


# --- the messages as the processes use them -------------------------------------------------------

# name: (dtype, columns); each array has ``count`` rows
TRANSITION_ARRAYS: dict[str, tuple[str, int]] = {
    "episode": ("<i8", 1), "step": ("<i4", 1), "t_monotonic": ("<f8", 1), "t_wall": ("<f8", 1),
    "state": ("<f8", STATE_WIDTH), "action": ("u1", 1), "command": ("<f8", 1), "cost": ("<f8", 1),
    "next_state": ("<f8", STATE_WIDTH), "end": ("u1", 1), "policy_version": ("<i8", 1), "period_ms": ("<f4", 1),
}


@dataclass(frozen=True)
class Transitions:
    """A batch of one actor's transitions with sequence numbers first_seq .. first_seq + count - 1.

    States are rows in ``protocol.policy.FEATURES`` order: (pos, vel, voltage, pending); pos is
    the error to the target in revolutions, vel rev per step, voltage and pending normalised
    commands in [-1, 1].
    """

    actor: str
    source: str
    simulator: str
    first_seq: int
    arrays: dict[str, np.ndarray]

    @property
    def count(self) -> int:
        return len(self.arrays["action"])

    @property
    def seqs(self) -> np.ndarray:
        return np.arange(self.first_seq, self.first_seq + self.count, dtype=np.int64)

    def __getitem__(self, name: str) -> np.ndarray:
        return self.arrays[name]


@dataclass(frozen=True)
class Episode:
    """One finished episode of one actor (its transitions travel in Transitions batches)."""

    actor: str
    episode: int
    steps: int
    cost: float
    success: bool
    start_requested: float
    start_actual: float
    epsilon: float
    policy_version: int
    end: str
    first_seq: int
    t_wall: float


@dataclass(frozen=True)
class Directions:
    """What the learner asks actors to do in their next episodes."""

    epsilon: float
    """Probability of a uniformly random action instead of the greedy one."""
    start_rule: str = "uniform"
    """'uniform': starts in [-width, width]; 'gaussian': N(0, width) clipped to the start range."""
    start_width: float = 0.5


@dataclass(frozen=True)
class Snapshot:
    """A Q network to act on, with a version that only ever grows, and directions."""

    learner: str
    version: int
    iteration: int
    dataset_rows: int
    layers: Weights
    features: tuple[str, ...]
    input_scale: tuple[float, ...]
    value_transform: str
    directions: Directions
    t_wall: float = field(default_factory=time.time)
    signature: bytes = b""

    def policy(self) -> GreedyPolicy:
        """The greedy policy of this network (one lane)."""
        stacked = [(w[None], b[None, None]) for w, b in self.layers]
        return GreedyPolicy(stacked, np.asarray(self.input_scale, np.float32), self.features)


@dataclass(frozen=True)
class Ack:
    """Every sequence number below ``upto``, and those in ``ranges`` ([lo, hi) pairs), is stored."""

    learner: str
    actor: str
    upto: int
    ranges: tuple[tuple[int, int], ...] = ()
    t_wall: float = field(default_factory=time.time)


@dataclass(frozen=True)
class Status:
    """A heartbeat: who, when, and named figures (counters, rates)."""

    role: str
    id: str
    values: dict[str, float]
    text: str = ""
    t_wall: float = field(default_factory=time.time)


Message = Union[Transitions, Episode, Snapshot, Ack, Status]


# --- encoding -------------------------------------------------------------------------------------

def encode(message: Message) -> bytes:
    """The msgpack bytes of a message (validated as a receiver would: a bad message never leaves)."""
    wire = _to_wire(message)
    _check_values(wire)
    data = _ENCODER.encode(wire)
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageTooLargeError(f"{type(message).__name__} of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    return data


def _to_wire(message: Message) -> _Wire:
    if isinstance(message, Transitions):
        count = message.count
        columns = {}
        for name, (dtype, width) in TRANSITION_ARRAYS.items():
            value = np.asarray(message.arrays[name])
            expected = (count,) if width == 1 else (count, width)
            if value.shape != expected:
                raise InvalidFieldError(f"transitions.{name}: shape {value.shape}, expected {expected}")
            columns[name] = np.ascontiguousarray(value, dtype=dtype).tobytes()
        return _Transitions(schema=SCHEMA, actor=message.actor, source=message.source, simulator=message.simulator,
                            first_seq=int(message.first_seq), count=count, **columns)
    if isinstance(message, Episode):
        return _Episode(schema=SCHEMA, **{k: getattr(message, k) for k in _Episode.__struct_fields__ if k != "schema"})
    if isinstance(message, Snapshot):
        layers = [_Layer(fan_in=int(np.shape(w)[0]), fan_out=int(np.shape(w)[1]),
                         weight=np.ascontiguousarray(w, "<f4").tobytes(), bias=np.ascontiguousarray(b, "<f4").tobytes())
                  for w, b in message.layers]
        d = message.directions
        return _Snapshot(schema=SCHEMA, learner=message.learner, version=int(message.version), iteration=int(message.iteration),
                         dataset_rows=int(message.dataset_rows), features=list(message.features),
                         input_scale=[float(v) for v in message.input_scale], value_transform=message.value_transform,
                         layers=layers, directions=_Directions(float(d.epsilon), d.start_rule, float(d.start_width)),
                         t_wall=float(message.t_wall), signature=bytes(message.signature))
    if isinstance(message, Ack):
        return _Ack(schema=SCHEMA, learner=message.learner, actor=message.actor, upto=int(message.upto),
                    ranges=[(int(lo), int(hi)) for lo, hi in message.ranges], t_wall=float(message.t_wall))
    if isinstance(message, Status):
        return _Status(schema=SCHEMA, role=message.role, id=message.id, t_wall=float(message.t_wall),
                       values={str(k): float(v) for k, v in message.values.items()}, text=message.text)
    raise TypeError(f"not a wire message: {type(message).__name__}")


def signed_bytes(snapshot: Snapshot) -> bytes:
    """The bytes a snapshot's signature covers: the message encoded with an empty signature."""
    wire = _to_wire(snapshot)
    wire.signature = b""
    return _ENCODER.encode(wire)


# --- decoding -------------------------------------------------------------------------------------

def decode(data: bytes | bytearray | memoryview, expect: str | None = None) -> Message:
    """Parse and validate one message; ``expect`` is the kind the key it came on carries."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageTooLargeError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}; not parsed")
    try:
        header = _HEADER.decode(data)
    except msgspec.DecodeError as error:
        raise MalformedMessageError(f"not a msgpack map: {error}") from None
    if header.schema != SCHEMA:
        raise UnknownSchemaError(f"schema version {header.schema!r} not understood (this build reads {SCHEMA})")
    if header.kind not in KINDS:
        raise UnknownKindError(f"unknown message kind {header.kind!r}; known: {', '.join(KINDS)}")
    if expect is not None and header.kind != expect:
        raise UnknownKindError(f"a '{header.kind}' message on a key that carries '{expect}'")
    try:
        wire = _DECODER.decode(data)
    except msgspec.DecodeError as error:
        raise MalformedMessageError(f"{header.kind}: {error}") from None
    return _from_wire(wire, _check_values(wire))


def _finite(name: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise InvalidFieldError(f"{name}: not a finite number")


def _array(name: str, data: bytes, dtype: str, shape: tuple[int, ...]) -> np.ndarray:
    expected = int(np.prod(shape)) * np.dtype(dtype).itemsize
    if len(data) != expected:
        raise InvalidFieldError(f"{name}: {len(data)} bytes, expected {expected} ({np.dtype(dtype).name} x {shape})")
    array = np.frombuffer(data, dtype=dtype).reshape(shape)
    if array.dtype.kind == "f" and not np.isfinite(array).all():
        raise InvalidFieldError(f"{name}: holds NaN or infinite values")
    return array


def _check_values(wire: _Wire) -> dict[str, object] | None:
    """Shapes, finiteness and ranges beyond what the typed decode checks; the arrays decoded."""
    if isinstance(wire, _Transitions):
        _check_actor(wire.actor, wire.source)
        arrays = {name: _array(f"transitions.{name}", getattr(wire, name), dtype,
                               (wire.count,) if width == 1 else (wire.count, width))
                  for name, (dtype, width) in TRANSITION_ARRAYS.items()}
        _range("transitions.action", arrays["action"], 0, 1)
        _range("transitions.end", arrays["end"], 0, max(END_NAMES))
        for name in ("episode", "step", "policy_version"):
            _range(f"transitions.{name}", arrays[name], 0, None)
        for name in ("state", "next_state"):
            _range(f"transitions.{name} (commands)", arrays[name][:, 2:], -1.0, 1.0)
            _range(f"transitions.{name} (pos, vel)", arrays[name][:, :2], -1e3, 1e3)
        _range("transitions.command", arrays["command"], -1.0, 1.0)
        _range("transitions.cost", arrays["cost"], 0.0, 1e3)
        _range("transitions.period_ms", arrays["period_ms"], 0.0, 1e7)
        return arrays
    elif isinstance(wire, _Episode):
        _check_actor(wire.actor, None)
        _finite("episode", wire.cost, wire.start_requested, wire.start_actual, wire.epsilon, wire.t_wall)
        if not 0.0 <= wire.epsilon <= 1.0:
            raise InvalidFieldError(f"episode.epsilon: {wire.epsilon} outside [0, 1]")
    elif isinstance(wire, _Snapshot):
        return {"layers": _check_snapshot(wire)}
    elif isinstance(wire, _Ack):
        _check_actor(wire.actor, None)
        _finite("ack.t_wall", wire.t_wall)
        if any(lo >= hi or lo < wire.upto for lo, hi in wire.ranges):
            raise InvalidFieldError("ack.ranges: each range must be [lo, hi) with upto <= lo < hi")
    elif isinstance(wire, _Status):
        _finite("status", wire.t_wall, *wire.values.values())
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


def _check_snapshot(wire: _Snapshot) -> Weights:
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
    d = wire.directions
    _finite("snapshot.directions", d.epsilon, d.start_width)
    if not 0.0 <= d.epsilon <= 1.0 or not 0.0 <= d.start_width <= 1.0:
        raise InvalidFieldError("snapshot.directions: epsilon and start_width must lie in [0, 1]")
    _finite("snapshot.t_wall", wire.t_wall)
    layers = []
    for index, layer in enumerate(wire.layers):
        w = _array(f"snapshot.layers[{index}].weight", layer.weight, "<f4", (layer.fan_in, layer.fan_out))
        b = _array(f"snapshot.layers[{index}].bias", layer.bias, "<f4", (layer.fan_out,))
        layers.append((w, b))
    try:
        check_chain(layers, len(wire.features))
    except ValueError as error:
        raise InvalidFieldError(f"snapshot.layers: {error} (features: {', '.join(wire.features)})") from None
    return layers


def _from_wire(wire: _Wire, arrays: dict | None) -> Message:
    if isinstance(wire, _Transitions):
        return Transitions(wire.actor, wire.source, wire.simulator, wire.first_seq, arrays)
    if isinstance(wire, _Episode):
        return Episode(**{k: getattr(wire, k) for k in _Episode.__struct_fields__ if k != "schema"})
    if isinstance(wire, _Snapshot):
        d = wire.directions
        return Snapshot(wire.learner, wire.version, wire.iteration, wire.dataset_rows, arrays["layers"],
                        tuple(wire.features), tuple(wire.input_scale), wire.value_transform,
                        Directions(d.epsilon, d.start_rule, d.start_width), wire.t_wall, wire.signature)
    if isinstance(wire, _Ack):
        return Ack(wire.learner, wire.actor, wire.upto, tuple(tuple(r) for r in wire.ranges), wire.t_wall)
    assert isinstance(wire, _Status)
    return Status(wire.role, wire.id, dict(wire.values), wire.text, wire.t_wall)


# --- receivers ------------------------------------------------------------------------------------

class Rejections:
    """Counts and logs messages a receiver refused, by error class; never raises."""

    def __init__(self, owner: str, log_every: int = 100):
        self.owner = owner
        self.log_every = log_every
        self.by_kind: Counter[str] = Counter()
        self.total = 0

    def note(self, error: WireError, key: str) -> None:
        self.total += 1
        self.by_kind[type(error).__name__] += 1
        if self.total <= 10 or self.total % self.log_every == 0:
            log.warning("%s: refused a message on %s (%d refused so far): %s", self.owner, key, self.total, error)

    def decode(self, data: bytes, key: str, expect: str | None = None) -> Message | None:
        """``decode``, with a refusal counted and logged and None returned instead of raising."""
        try:
            return decode(data, expect)
        except WireError as error:
            self.note(error, key)
            return None
