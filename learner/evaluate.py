"""Greedy evaluation from 100 fixed start positions, and saving/loading learned policies."""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol, Sequence

import numpy as np

from protocol.cli_input import read_json
from protocol.policy import DEFAULT_FEATURES, GreedyPolicy, Weights, feature_columns
from learner.rollout import Episodes, run_episodes
from protocol.task import TaskSettings
from simulator.dynamics import Dynamics
from simulator.env import GolfCartVecEnv


class Controller(Protocol):
    """Anything that steers wheels: plain numpy, one call per control step for n wheels at once."""

    def reset(self, n: int) -> None:
        """Start an episode for ``n`` wheels (clears integrators, step counters)."""

    def act(self, states: np.ndarray) -> np.ndarray:
        """(n,) actions (0 or 1) for (n, 4) rows (pos, vel, voltage, pending): ``protocol.policy.FEATURES``."""


class GreedyController:
    """One Q network's greedy policy as a ``Controller`` (for loops that hand it 4-wide rows)."""

    def __init__(self, weights: Weights, input_scale=None, features: Sequence[str] = DEFAULT_FEATURES):
        stacked = [(np.asarray(w)[None], np.asarray(b)[None, None, :]) for w, b in weights]
        scale = None if input_scale is None else np.asarray(input_scale, np.float32)[None]
        self.policy = GreedyPolicy(stacked, scale, features)

    def reset(self, n: int) -> None:
        pass

    def act(self, states: np.ndarray) -> np.ndarray:
        return self.policy(np.asarray(states)[None, :, self.policy.columns])[0]


EVAL_SEED = 20210507
EVAL_STARTS = 100


def fixed_starts(n: int = EVAL_STARTS, seed: int = EVAL_SEED, task: TaskSettings = TaskSettings()) -> np.ndarray:
    """The evaluation's start positions: uniform in [-0.5, 0.5] from a fixed seed."""
    return np.random.default_rng(seed).uniform(-task.start_range, task.start_range, n)


@dataclass
class Evaluation:
    success_rate: float
    """Fraction of episodes in the goal set at step 250 (the paper's success)."""
    mean_steps_to_goal: float
    """Mean steps until the wheel entered the goal set for good, over successful episodes."""
    mean_cost: float
    """Mean summed cost per episode."""
    failures: int
    """Episodes that ended in the forbidden set."""
    episodes: int

    def as_dict(self) -> dict:
        return asdict(self)


def greedy_episodes(policies: list[Weights], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                    starts: np.ndarray | None = None, scales: list | None = None,
                    features: Sequence[str] = DEFAULT_FEATURES) -> Episodes:
    """Every policy run greedily from every start in one batch; wheel i*k + j is policy i, start j."""
    starts = fixed_starts(task=task) if starts is None else np.asarray(starts, dtype=np.float64)
    lanes, k = len(policies), len(starts)
    stacked = [(np.stack([p[layer][0] for p in policies]), np.stack([p[layer][1] for p in policies])[:, None, :])
               for layer in range(len(policies[0]))]
    policy = GreedyPolicy(stacked, None if scales is None else np.asarray(scales, np.float32), features)
    env = GolfCartVecEnv(dynamics, lanes * k, task, seed=EVAL_SEED)  # the same noise for every evaluation
    if tuple(features) == DEFAULT_FEATURES:  # the paper's state: no column selection on the acting path
        return run_episodes(env, lambda states, t: policy(states.reshape(lanes, k, 3)).reshape(-1), np.tile(starts, lanes))
    width = len(policy.columns)
    return run_episodes(env, lambda states, t: policy(states[:, policy.columns].reshape(lanes, k, width)).reshape(-1),
                        np.tile(starts, lanes), with_pending=True)


def summarise(played: Episodes, lanes: int, task: TaskSettings) -> list[Evaluation]:
    """One Evaluation per lane of ``played``, whose wheels are ``lanes`` blocks of equal size."""
    success = played.success(task.episode_steps, task).reshape(lanes, -1)
    steps = played.steps_to_goal(task.episode_steps, task).reshape(lanes, -1)
    cost = played.total_cost.reshape(lanes, -1)
    failures = (played.terminal.any(axis=0)).reshape(lanes, -1)
    results = []
    for lane in range(lanes):
        reached = steps[lane][~np.isnan(steps[lane])]
        results.append(Evaluation(
            success_rate=float(success[lane].mean()),
            mean_steps_to_goal=float(reached.mean()) if reached.size else float("nan"),
            mean_cost=float(cost[lane].mean()), failures=int(failures[lane].sum()), episodes=success.shape[1]))
    return results


def evaluate(policies: list[Weights], dynamics: Dynamics, task: TaskSettings = TaskSettings(),
             starts: np.ndarray | None = None, scales: list | None = None,
             features: Sequence[str] = DEFAULT_FEATURES) -> list[Evaluation]:
    """Run each policy greedily from every start at once; one Evaluation per policy."""
    return summarise(greedy_episodes(policies, dynamics, task, starts, scales, features), len(policies), task)


def controller_episodes(controller: Controller, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                        starts: np.ndarray | None = None) -> Episodes:
    """A controller (``learner.controllers.Controller``) run from every start at once, as ``greedy_episodes``."""
    starts = fixed_starts(task=task) if starts is None else np.asarray(starts, dtype=np.float64)
    env = GolfCartVecEnv(dynamics, len(starts), task, seed=EVAL_SEED)
    controller.reset(len(starts))
    return run_episodes(env, lambda states, t: controller.act(states), starts, with_pending=True)


def evaluate_controller(controller: Controller, dynamics: Dynamics, task: TaskSettings = TaskSettings(),
                        starts: np.ndarray | None = None) -> Evaluation:
    """The same figures as ``evaluate`` for any controller acting on (pos, vel, voltage, pending) rows."""
    return summarise(controller_episodes(controller, dynamics, task, starts), 1, task)[0]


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
