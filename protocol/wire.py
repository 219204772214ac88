"""Messages on the wire: msgpack maps with a schema version, validated field by field.

Every message is a msgpack map with ``schema`` (this build: ``SCHEMA``) and ``kind``; numeric
arrays travel as little-endian bytes whose length the row count fixes. A snapshot is an
envelope: its body's msgpack bytes, exactly as signed, and the signature over them
(``protocol.signing``), so a receiver verifies the bytes it got, never a re-encoding. ``decode``
checks the size, the msgpack, the version, the kind, every field's type, every array's shape,
that every float is finite and every value in range, and raises a ``WireError`` subclass that
says which field is wrong. ``encode`` runs the same checks on the bytes it made, so a bad message
never leaves. A receiver counts and logs such errors and goes on (``Rejections``).
``protocol/WIRE.md`` is the same contract in prose for a client in another language, and
``protocol/conformance/`` holds the verdicts a decoder must reach, as files.

Nothing here is pickle: msgspec encodes and decodes plain msgpack against typed structs.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Union

import msgspec
import numpy as np

from protocol.policy import GreedyPolicy, Weights

# the limits and the error classes are part of this module's namespace: every process names them wire.X
from protocol.wire_schema import (  # noqa: F401
    BATCH_HEADER_DECODER,
    BODY_DECODER,
    DECODER,
    ENCODER,
    END_CODES,
    END_NAMES,
    HEADER_DECODER,
    KINDS,
    MAX_LAYERS,
    MAX_MESSAGE_BYTES,
    MAX_ROWS,
    MAX_WIDTH,
    SCHEMA,
    SIGNATURE_BYTES,
    START_RULES,
    STATE_WIDTH,
    TRANSITION_ARRAYS,
    InvalidFieldError,
    MalformedMessageError,
    MessageTooLargeError,
    OnWire,
    OnWireAck,
    OnWireDirections,
    OnWireEpisode,
    OnWireLayer,
    OnWireModel,
    OnWireSnapshot,
    OnWireSnapshotBody,
    OnWireStatus,
    OnWireTransitions,
    UnknownKindError,
    UnknownSchemaError,
    WireError,
    check_values,
)

log = logging.getLogger(__name__)


# --- the messages as the processes use them -------------------------------------------------------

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
    """What the cart (a real actor) does next."""
    t_wall: float = field(default_factory=time.time)
    signature: bytes = b""
    """Ed25519 over the body's bytes (``protocol.signing``); empty: unsigned."""
    sim_directions: Directions | None = None
    """What simulator actors do next (None: ``directions``)."""
    body: bytes = field(default=b"", init=False, repr=False, compare=False)
    """The body's msgpack exactly as received (``decode``) or signed (``SnapshotSigner``); a changed
    copy (``dataclasses.replace``) has none and is encoded afresh, so it never carries old bytes."""

    def policy(self) -> GreedyPolicy:
        """The greedy policy of this network (one lane)."""
        stacked = [(w[None], b[None, None]) for w, b in self.layers]
        return GreedyPolicy(stacked, np.asarray(self.input_scale, np.float32), self.features)

    def directions_for(self, source: str) -> Directions:
        """The directions an actor of ``source`` ('real' or 'sim') follows."""
        return self.sim_directions if source == "sim" and self.sim_directions is not None else self.directions


@dataclass(frozen=True)
class Model:
    """The learner's model of the cart: a physics-plant parameter document (``simulator.plant``'s
    file format: ``format``, ``motor``, ``effects``) that sim actors run, with a version that only
    grows and figures of how well it predicts the cart's latest rows."""

    learner: str
    version: int
    params: dict
    """``{"format": ..., "motor": {name: value}, "effects": {effect: {name: value, "enabled": bool}}}``."""
    figures: dict[str, float] = field(default_factory=dict)
    rows: int = 0
    """The cart's transitions it was fitted on."""
    t_wall: float = field(default_factory=time.time)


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


Message = Union[Transitions, Episode, Snapshot, Ack, Status, Model]


# --- encoding -------------------------------------------------------------------------------------

def encode(message: Message) -> bytes:
    """The msgpack bytes of a message, decoded again as a receiver would: a bad message never leaves
    (every limit of ``protocol.wire_schema``, the status's 256 values and 64-character names too)."""
    data = ENCODER.encode(_to_wire(message))
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageTooLargeError(f"{type(message).__name__} of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    decode(data, _KIND_OF[type(message)])
    return data


def _to_wire(message: Message) -> OnWire:
    if isinstance(message, Transitions):
        count = message.count
        columns = {}
        for name, (dtype, width) in TRANSITION_ARRAYS.items():
            value = np.asarray(message.arrays[name])
            expected = (count,) if width == 1 else (count, width)
            if value.shape != expected:
                raise InvalidFieldError(f"transitions.{name}: shape {value.shape}, expected {expected}")
            columns[name] = np.ascontiguousarray(value, dtype=dtype).tobytes()
        return OnWireTransitions(schema=SCHEMA, actor=message.actor, source=message.source, simulator=message.simulator,
                            first_seq=int(message.first_seq), count=count, **columns)
    if isinstance(message, Episode):
        return OnWireEpisode(schema=SCHEMA, **{k: getattr(message, k) for k in OnWireEpisode.__struct_fields__ if k != "schema"})
    if isinstance(message, Snapshot):
        return OnWireSnapshot(schema=SCHEMA, body=message.body or snapshot_body(message), signature=bytes(message.signature))
    if isinstance(message, Ack):
        return OnWireAck(schema=SCHEMA, learner=message.learner, actor=message.actor, upto=int(message.upto),
                    ranges=[(int(lo), int(hi)) for lo, hi in message.ranges], t_wall=float(message.t_wall))
    if isinstance(message, Model):
        params = message.params
        return OnWireModel(schema=SCHEMA, learner=message.learner, version=int(message.version),
                           format=str(params.get("format", "")), motor={str(k): float(v) for k, v in params["motor"].items()},
                           effects={str(e): {str(k): v if isinstance(v, bool) else float(v) for k, v in values.items()}
                                    for e, values in params["effects"].items()},
                           figures={str(k): float(v) for k, v in message.figures.items()}, rows=int(message.rows),
                           t_wall=float(message.t_wall))
    if isinstance(message, Status):
        return OnWireStatus(schema=SCHEMA, role=message.role, id=message.id, t_wall=float(message.t_wall),
                       values={str(k): float(v) for k, v in message.values.items()}, text=message.text)
    raise TypeError(f"not a wire message: {type(message).__name__}")


_KIND_OF = {Transitions: "transitions", Episode: "episode", Snapshot: "snapshot", Ack: "ack", Status: "status",
            Model: "model"}


def snapshot_body(snapshot: Snapshot) -> bytes:
    """The msgpack of a snapshot's body, made afresh from its fields (what a signer signs)."""
    layers = [OnWireLayer(fan_in=int(np.shape(w)[0]), fan_out=int(np.shape(w)[1]),
                          weight=np.ascontiguousarray(w, "<f4").tobytes(), bias=np.ascontiguousarray(b, "<f4").tobytes())
              for w, b in snapshot.layers]
    d, s = snapshot.directions, snapshot.sim_directions
    return ENCODER.encode(OnWireSnapshotBody(
        learner=snapshot.learner, version=int(snapshot.version), iteration=int(snapshot.iteration),
        dataset_rows=int(snapshot.dataset_rows), features=list(snapshot.features),
        input_scale=[float(v) for v in snapshot.input_scale], value_transform=snapshot.value_transform, layers=layers,
        directions=OnWireDirections(float(d.epsilon), d.start_rule, float(d.start_width)), t_wall=float(snapshot.t_wall),
        sim_directions=None if s is None else OnWireDirections(float(s.epsilon), s.start_rule, float(s.start_width))))


def with_body(snapshot: Snapshot, body: bytes) -> Snapshot:
    """``snapshot`` carrying ``body`` as the bytes it travels as (they must be its own fields' encoding)."""
    object.__setattr__(snapshot, "body", bytes(body))
    return snapshot


# --- decoding -------------------------------------------------------------------------------------

def decode(data: bytes | bytearray | memoryview, expect: str | None = None, stored: bool = False) -> Message:
    """Parse and validate one message; ``expect`` is the kind the key it came on carries. ``stored``:
    a record a learner's own store wrote (checksummed) after this decode had validated it; the
    values are not checked again, only the types and shapes (a restart's replay of the cart's
    one-row batches spent 80 % of its time in range checks)."""
    if len(data) > MAX_MESSAGE_BYTES:
        raise MessageTooLargeError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}; not parsed")
    header = _header(data, HEADER_DECODER, "not a msgpack map")
    if header.kind not in KINDS:
        raise UnknownKindError(f"unknown message kind {header.kind!r}; known: {', '.join(KINDS)}")
    if expect is not None and header.kind != expect:
        raise UnknownKindError(f"a '{header.kind}' message on a key that carries '{expect}'")
    try:
        wire = DECODER.decode(data)
    except msgspec.DecodeError as error:
        raise MalformedMessageError(f"{header.kind}: {error}") from None
    arrays = check_values(wire, values=not stored)
    if isinstance(wire, OnWireSnapshot):
        try:
            body = BODY_DECODER.decode(wire.body)
        except msgspec.DecodeError as error:
            raise MalformedMessageError(f"snapshot.body: {error}") from None
        return with_body(_from_wire(body, check_values(body), wire.signature), wire.body)
    return _from_wire(wire, arrays)


def _header(data: bytes | bytearray | memoryview, decoder: msgspec.msgpack.Decoder, malformed: str):
    """The fields ``decoder`` reads first, of a message whose schema version this build reads."""
    try:
        header = decoder.decode(data)
    except msgspec.DecodeError as error:
        raise MalformedMessageError(f"{malformed}: {error}") from None
    if header.schema != SCHEMA:
        raise UnknownSchemaError(f"schema version {header.schema!r} not understood (this build reads {SCHEMA})")
    return header


EPISODE_ENDS = (END_CODES["forbidden"], END_CODES["time_limit"])
"""The ``end`` codes that end an episode (``aborted`` is no row's: an episode message's)."""


@dataclass(frozen=True)
class BatchHeader:
    """A stored transitions batch as ``peek_transitions`` reads it: who sent it, which rows, and how
    many episodes ended in it (rows whose ``end`` is forbidden or time_limit)."""

    actor: str
    source: str
    first_seq: int
    count: int
    episodes_ended: int


def peek_transitions(data: bytes | bytearray | memoryview) -> BatchHeader:
    """A transitions message's header, its arrays unread (about 40x cheaper than ``decode``): for
    records a store wrote itself, checksummed and validated by ``decode`` when they arrived, when
    only their numbers matter (a restart's replay). Wrong schema or kind: the errors ``decode`` raises."""
    header = _header(data, BATCH_HEADER_DECODER, "not a transitions message")
    if header.kind != "transitions":
        raise UnknownKindError(f"a '{header.kind}' message where 'transitions' are stored")
    ended = int(np.isin(np.frombuffer(header.end, dtype=np.uint8), EPISODE_ENDS).sum())
    return BatchHeader(header.actor, header.source, header.first_seq, header.count, ended)


def _from_wire(wire: OnWire | OnWireSnapshotBody, arrays: dict | None, signature: bytes = b"") -> Message:
    if isinstance(wire, OnWireTransitions):
        return Transitions(wire.actor, wire.source, wire.simulator, wire.first_seq, arrays)
    if isinstance(wire, OnWireEpisode):
        return Episode(**{k: getattr(wire, k) for k in OnWireEpisode.__struct_fields__ if k != "schema"})
    if isinstance(wire, OnWireSnapshotBody):
        d, s = wire.directions, wire.sim_directions
        return Snapshot(wire.learner, wire.version, wire.iteration, wire.dataset_rows, arrays["layers"],
                        tuple(wire.features), tuple(wire.input_scale), wire.value_transform,
                        Directions(d.epsilon, d.start_rule, d.start_width), wire.t_wall, signature,
                        None if s is None else Directions(s.epsilon, s.start_rule, s.start_width))
    if isinstance(wire, OnWireAck):
        return Ack(wire.learner, wire.actor, wire.upto, tuple(tuple(r) for r in wire.ranges), wire.t_wall)
    if isinstance(wire, OnWireModel):
        params = {"format": wire.format, "motor": dict(wire.motor), "effects": {k: dict(v) for k, v in wire.effects.items()}}
        return Model(wire.learner, wire.version, params, dict(wire.figures), wire.rows, wire.t_wall)
    assert isinstance(wire, OnWireStatus)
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
