"""PNG figures in the manner of the paper's Fig. 2 (one run) and Fig. 3 (a sweep)."""

from __future__ import annotations

import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only; never a window
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

MOVING_WINDOW = 30
"""The paper smooths per-episode loss with a moving average of 30 episodes."""


def moving_average(values: np.ndarray, window: int = MOVING_WINDOW) -> np.ndarray:
    """Trailing moving average; the first points average over what exists so far."""
    values = np.asarray(values, dtype=np.float64)
    cumulative = np.cumsum(np.insert(values, 0, 0.0))
    counts = np.minimum(np.arange(1, len(values) + 1), window)
    return (cumulative[1:] - cumulative[np.arange(1, len(values) + 1) - counts]) / counts


def plot_run(curves: dict[str, dict[str, np.ndarray]], path: str | os.PathLike, title: str = "") -> Path:
    """Loss (moving average) and cumulative training successes per episode.

    ``curves`` maps a label to {"loss": (seeds, episodes), "success": (seeds, episodes)}; seeds
    are averaged, as in the paper's figures.
    """
    figure, (loss_axis, success_axis) = plt.subplots(1, 2, figsize=(11, 4))
    for label, curve in curves.items():
        loss = np.atleast_2d(curve["loss"]).mean(axis=0)
        success = np.cumsum(np.atleast_2d(curve["success"]), axis=1).mean(axis=0)
        episodes = np.arange(1, len(loss) + 1)
        loss_axis.plot(episodes, moving_average(loss), label=label)
        success_axis.plot(episodes, success, label=label)
    loss_axis.set(xlabel="episode", ylabel=f"training loss (moving average, {MOVING_WINDOW})", yscale="log")
    success_axis.set(xlabel="episode", ylabel="training successes so far")
    for axis in (loss_axis, success_axis):
        axis.grid(alpha=0.3)
        if len(curves) > 1:
            axis.legend(fontsize=8)
    if title:
        figure.suptitle(title)
    return _save(figure, path)


def plot_trajectories(times: np.ndarray, positions: np.ndarray, path: str | os.PathLike, goal: float = 0.05,
                      title: str = "greedy policy from the 100 fixed starts") -> Path:
    """Position trajectories (the left panel of the paper's Fig. 2); positions is (steps, episodes)."""
    figure, axis = plt.subplots(figsize=(6, 4))
    axis.plot(times, positions, lw=0.6, alpha=0.7)
    axis.axhspan(-goal, goal, color="green", alpha=0.15, label="goal")
    axis.set(xlabel="step", ylabel="position (rev)", title=title)
    axis.legend(loc="upper right")
    return _save(figure, path)


def _save(figure, path: str | os.PathLike) -> Path:
    figure.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path, dpi=110)
    plt.close(figure)
    return path
