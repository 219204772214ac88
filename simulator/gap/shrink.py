"""How far the gap shrinks: held-out errors before and after the chosen effects, and the policy gap.

The policy gap: one greedy NFQ policy, learned in the simulator before the effects were added, is
run from the 100 fixed starts in that simulator, in the simulator after, and in the "real" system
where one can be run (a plant, in the self-test); success rate and steps to goal in each.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from simulator.dynamics import Dynamics
from simulator.evaluation import PolicyLearner, evaluate
from simulator.gap.models import METRICS, Model, Starts
from simulator.knn import KnnDynamics
from simulator.plant import PlantDynamics, PlantParams


@dataclass(frozen=True)
class PolicySettings:
    """The NFQ run whose greedy policy measures the policy gap."""

    episodes: int = 150
    """Training episodes in the simulator before (the paper runs 300)."""
    seed: int = 0
    """Seeds the NFQ run."""


def rmse_pair(before: dict[str, np.ndarray], after: dict[str, np.ndarray]) -> dict[str, list[float]]:
    return {metric: [math.sqrt(float(np.mean(before[metric]))), math.sqrt(float(np.mean(after[metric])))]
            for metric in METRICS}


def shrink_intervals(before: dict[str, np.ndarray], after: dict[str, np.ndarray], starts: Starts,
                     resamples: int = 300, confidence: float = 0.9, seed: int = 0) -> dict[str, list[float]]:
    """Per metric: interval of the relative RMSE shrink 1 - after/before, from a bootstrap over episodes."""
    episode_ids = np.unique(starts.rows, return_inverse=True)[1]
    count = episode_ids.max() + 1
    picks = np.random.default_rng(seed).integers(0, count, (resamples, count))
    tail = (1 - confidence) / 2
    out = {}
    for metric in METRICS:
        sums = [np.bincount(episode_ids, weights=values[metric], minlength=count) for values in (before, after)]
        counts = np.bincount(episode_ids, minlength=count)
        drawn_counts = counts[picks].sum(axis=1)
        b, a = (np.sqrt(s[picks].sum(axis=1) / drawn_counts) for s in sums)
        low, high = np.quantile(1 - a / b, [tail, 1 - tail])
        out[metric] = [float(low), float(high)]
    return out


def dynamics_of(model: Model | PlantParams, seed: int = 0) -> Dynamics:
    if isinstance(model, PlantParams):
        return PlantDynamics(model, seed=seed)
    if model.knn is not None:
        return model.knn
    return PlantDynamics(model.params, seed=seed)


def policy_gap(before: Model, after: Model, real: PlantParams | KnnDynamics | None, learn_policy: PolicyLearner,
               settings: PolicySettings = PolicySettings(), real_note: str = "") -> dict:
    """Learn in ``before`` with ``learn_policy``, run greedily in before / after / real; each: success
    rate and steps to goal."""
    network = learn_policy(dynamics_of(before, settings.seed), settings.episodes, settings.seed)
    systems = {"simulator_before": dynamics_of(before), "simulator_after": dynamics_of(after)}
    if isinstance(real, PlantParams):
        systems["real"] = PlantDynamics(real, seed=settings.seed)
    elif real is not None:
        systems["real"] = real
    out: dict = {"trained_in": before.name, "training_episodes": settings.episodes,
                 "training_successes": network.meta.get("training_successes")}
    for name, dynamics in systems.items():
        evaluation = evaluate([network.weights], dynamics, scales=[network.input_scale], features=network.features)[0]
        steps = evaluation.mean_steps_to_goal
        out[name] = {"success_rate": evaluation.success_rate,
                     "mean_steps_to_goal": None if math.isnan(steps) else steps,
                     "failures": evaluation.failures}
    if "real" not in systems:
        out["real"] = None
        out["real_note"] = real_note or "no real system can be run here"
    return out
