"""The policy file: a learned Q network as JSON (no pickle), the features it reads, its input scale,
the simulator it was trained on and free metadata.

| field         | meaning                                                             |
|---------------|---------------------------------------------------------------------|
| format        | ``dcmotor-rl/q-network``                                            |
| version       | 1 (fields added since are optional)                                 |
| features      | state features in order, from ``protocol.policy.FEATURES``          |
| input_scale   | one factor per feature                                              |
| layers        | ``[{"weight": fan_in x fan_out, "bias": fan_out}]``, sigmoid after each |
| simulator     | ``{"kind": "knn", "data": [...]}`` or ``{"kind": "physics", "params": file or null}`` |
| meta          | anything the writer wants to keep (settings, figures)               |

Written by ``dcmotor train`` and ``dcmotor up``, read by ``dcmotor evaluate`` and the benchmarks.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from protocol.commandline import read_json
from protocol.policy import DEFAULT_FEATURES, Weights, feature_columns

POLICY_FORMAT = "dcmotor-rl/q-network"
POLICY_VERSION = 1
"""Fields added since (``simulator``) are optional: files without them read as before, and a
build that predates them ignores them, so the version stays 1."""
SIMULATOR_KINDS = ("knn", "physics")


class PolicyError(ValueError):
    """A policy file is missing, unreadable or malformed; the message names the file and the field."""


def save_policy(path: str | os.PathLike, weights: Weights, input_scale, meta: dict | None = None,
                features: Sequence[str] = DEFAULT_FEATURES, simulator: dict | None = None) -> None:
    """Write a Q network as JSON (no pickle): layer shapes and values, the features it reads, input scale,
    the simulator it was trained on (``simulator_record``) and metadata."""
    document = {
        "format": POLICY_FORMAT, "version": POLICY_VERSION,
        "features": list(features),
        "input_scale": [float(v) for v in input_scale],
        "layers": [{"weight": np.asarray(w, np.float64).tolist(), "bias": np.asarray(b, np.float64).tolist()}
                   for w, b in weights],
        "meta": meta or {},
    }
    if simulator is not None:
        document["simulator"] = check_simulator_record(simulator, str(path))
    Path(path).write_text(json.dumps(document, indent=1))


def simulator_record(kind: str, data: Sequence[str | os.PathLike] = (), params: str | os.PathLike | None = None) -> dict:
    """What a policy file keeps of the simulator that trained it: ``{"kind": "knn", "data": [files]}``
    or ``{"kind": "physics", "params": file or null (the shipped one)}``; paths made absolute."""
    if kind == "knn":
        return {"kind": "knn", "data": [str(Path(p).resolve()) for p in data]}
    return {"kind": "physics", "params": None if params is None else str(Path(params).resolve())}


def check_simulator_record(record: object, where: str) -> dict:
    """``record`` if it is a simulator record (``simulator_record``); PolicyError naming the field otherwise."""
    if not isinstance(record, dict) or record.get("kind") not in SIMULATOR_KINDS:
        raise PolicyError(f"{where}: field 'simulator' must be an object whose 'kind' is {' or '.join(SIMULATOR_KINDS)}, "
                          f"got {record!r}")
    if record["kind"] == "knn":
        data = record.get("data")
        if not isinstance(data, list) or not data or not all(isinstance(p, str) and p for p in data):
            raise PolicyError(f"{where}: field 'simulator.data' must list the 1-NN simulator's .npz files, got {data!r}")
        return {"kind": "knn", "data": list(data)}
    params = record.get("params")
    if params is not None and not (isinstance(params, str) and params):
        raise PolicyError(f"{where}: field 'simulator.params' must be a parameter file or null, got {params!r}")
    return {"kind": "physics", "params": params}


@dataclass
class SavedPolicy:
    """A policy file's content (``read_policy``)."""

    weights: Weights
    input_scale: np.ndarray
    features: tuple[str, ...]
    """State features the network reads (files without the field: the paper's three)."""
    meta: dict
    simulator: dict | None = None
    """The simulator it was trained on (``simulator_record``); None for files written before it was kept."""


def read_policy(path: str | os.PathLike) -> SavedPolicy:
    """Read a policy written by save_policy; errors (PolicyError) name the file and what is wrong."""
    path = Path(path)
    document = read_json(path, "policy file", PolicyError)
    if not isinstance(document, dict) or document.get("format") != POLICY_FORMAT:
        raise PolicyError(f"{path}: not a {POLICY_FORMAT} file (field 'format')")
    if document.get("version") != POLICY_VERSION:
        raise PolicyError(f"{path}: policy version {document.get('version')!r} not understood (this build reads {POLICY_VERSION})")
    try:
        weights = [(np.asarray(layer["weight"], np.float32), np.asarray(layer["bias"], np.float32))
                   for layer in document["layers"]]
        scale = np.asarray(document["input_scale"], np.float32)
        features = document.get("features", list(DEFAULT_FEATURES))
        if not isinstance(features, list) or not all(isinstance(name, str) for name in features):
            raise ValueError(f"'features' must be a list of names, got {features!r}")
        features = tuple(features)
        feature_columns(features)
    except (KeyError, TypeError, ValueError, OverflowError) as error:
        raise PolicyError(f"{path}: malformed field in policy ({error})") from error
    fan_in = len(features) + 1
    for index, (w, b) in enumerate(weights):
        if w.ndim != 2 or w.shape[0] != fan_in or b.shape != (w.shape[1],):
            raise PolicyError(f"{path}: layer {index} has weight {w.shape} and bias {b.shape}, which do not chain")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise PolicyError(f"{path}: layer {index} holds non-finite weights (NaN or infinite)")
        fan_in = w.shape[1]
    if fan_in != 1 or scale.shape != (len(features),):
        raise PolicyError(f"{path}: the network must end in one output and input_scale hold {len(features)} factors")
    if not np.isfinite(scale).all():
        raise PolicyError(f"{path}: field 'input_scale' holds non-finite factors")
    meta = document.get("meta", {})
    if not isinstance(meta, dict):
        raise PolicyError(f"{path}: field 'meta' must be an object")
    simulator = document.get("simulator")
    if simulator is not None:
        simulator = check_simulator_record(simulator, str(path))
    return SavedPolicy(weights, scale, features, meta, simulator)


def load_policy(path: str | os.PathLike) -> tuple[Weights, np.ndarray, dict]:
    """(weights, input_scale, meta) of a policy file (``read_policy`` has the features too)."""
    saved = read_policy(path)
    return saved.weights, saved.input_scale, saved.meta
