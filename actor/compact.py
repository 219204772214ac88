"""The compact form of a checked snapshot: what the courier puts in the loop's slot.

A snapshot is decoded, validated, its signature verified and its version checked once, by the
courier (``actor.courier.snapshots``). It hands the loop only what acting needs, in a form the
loop reads back with ``struct`` and ``np.frombuffer`` (no msgpack, no validation of the wire's
rules again): the loop checks the form is whole and the version newer than its own, and builds
its ``GreedyPolicy``. A torn write never reaches it (``PolicySlot``'s sequence counter and CRC);
a form that is not whole is refused by name (``CompactFormError``), and the loop keeps its policy.

Little-endian, every part 4-byte aligned:

| bytes                     | what                                                                    |
|---------------------------|-------------------------------------------------------------------------|
| 4                         | magic ``DCP1``                                                          |
| 8                         | version (int64)                                                         |
| 8                         | t_wall (float64): when the learner made it                              |
| 8, 8                      | directions: epsilon, start width (float64)                              |
| 4                         | start rule, number of features, number of layers, 0 (uint8 each)       |
| 4 x features              | feature indices into ``protocol.policy.FEATURES`` (uint32)              |
| 4 x features              | input scale (float32)                                                   |
| 8 x layers                | fan_in, fan_out per layer (uint32)                                      |
| 4 x (fan_in + 1) x fan_out per layer | W (fan_in, fan_out) then b (fan_out,), float32, layer by layer |
"""

from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from protocol import wire
from protocol.policy import FEATURES, GreedyPolicy

MAGIC = b"DCP1"
_HEADER = struct.Struct("<4sqdddBBBB")


class CompactFormError(ValueError):
    """Bytes in the slot that are not a whole compact snapshot, or not a newer one."""


@dataclass(frozen=True)
class SlotPolicy:
    """What the loop acts on: the policy, its version, the learner's directions, when it was made."""

    policy: GreedyPolicy
    version: int
    directions: wire.Directions
    t_wall: float


def pack(snapshot: wire.Snapshot, source: str = "real") -> bytes:
    """The compact form of a snapshot that has passed every check (``wire.decode``, signature, version),
    with the directions an actor of ``source`` follows (``Snapshot.directions_for``)."""
    d = snapshot.directions_for(source)
    parts = [_HEADER.pack(MAGIC, int(snapshot.version), float(snapshot.t_wall), float(d.epsilon), float(d.start_width),
                          wire.START_RULES.index(d.start_rule), len(snapshot.features), len(snapshot.layers), 0),
             np.array([FEATURES.index(name) for name in snapshot.features], "<u4").tobytes(),
             np.asarray(snapshot.input_scale, "<f4").tobytes(),
             np.array([np.shape(w) for w, _ in snapshot.layers], "<u4").tobytes()]
    for w, b in snapshot.layers:
        parts += [np.ascontiguousarray(w, "<f4").tobytes(), np.ascontiguousarray(b, "<f4").tobytes()]
    return b"".join(parts)


def unpack(payload: bytes, newer_than: int) -> SlotPolicy:
    """The policy in ``payload``; CompactFormError if it is not whole or its version is not above ``newer_than``."""
    if len(payload) < _HEADER.size:
        raise CompactFormError(f"{len(payload)} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, t_wall, epsilon, start_width, rule, features, layers, _ = _HEADER.unpack_from(payload)
    if magic != MAGIC:
        raise CompactFormError(f"magic {magic!r}, expected {MAGIC!r}")
    if version <= newer_than:
        raise CompactFormError(f"snapshot version {version} is not newer than {newer_than}")
    if rule >= len(wire.START_RULES) or not 0 < features <= len(FEATURES) or layers == 0:
        raise CompactFormError(f"start rule {rule}, {features} features, {layers} layers: not a compact snapshot")
    offset = _HEADER.size
    columns, offset = _take(payload, offset, "<u4", features), offset + 4 * features
    if columns.max() >= len(FEATURES):
        raise CompactFormError(f"feature index {int(columns.max())} beyond the {len(FEATURES)} features")
    scale, offset = _take(payload, offset, "<f4", features), offset + 4 * features
    shapes, offset = _take(payload, offset, "<u4", 2 * layers).reshape(layers, 2), offset + 8 * layers
    chain = [features + 1, *shapes[:, 1].tolist()]
    if shapes[:, 0].tolist() != chain[:-1] or chain[-1] != 1:
        raise CompactFormError(f"layers {shapes.tolist()} do not chain from {features} features and the action to one output")
    stacked = []
    for fan_in, fan_out in shapes.tolist():
        w = _take(payload, offset, "<f4", fan_in * fan_out).reshape(fan_in, fan_out)
        b = _take(payload, offset + 4 * fan_in * fan_out, "<f4", fan_out)
        offset += 4 * (fan_in + 1) * fan_out
        stacked.append((w[None], b[None, None]))
    if offset != len(payload):
        raise CompactFormError(f"{len(payload)} bytes, {offset} expected from its header")
    try:
        policy = GreedyPolicy(stacked, scale, tuple(FEATURES[i] for i in columns.tolist()))
    except ValueError as error:  # a feature named twice
        raise CompactFormError(str(error)) from None
    return SlotPolicy(policy, version, wire.Directions(epsilon, wire.START_RULES[rule], start_width), t_wall)


def _take(payload: bytes, offset: int, dtype: str, count: int) -> np.ndarray:
    if offset + 4 * count > len(payload):
        raise CompactFormError(f"{len(payload)} bytes end before the arrays its header names")
    return np.frombuffer(payload, dtype, count, offset)
