"""Rerun logging: every process of a run logs into one recording, under agreed entity paths.

| entity path                         | what                                                        |
|-------------------------------------|-------------------------------------------------------------|
| ``actor/cart-*/{position,velocity,voltage,action,cost,step_period_ms,reply_ms,late_steps,snapshot_version}`` | the hardware actor, per step |
| ``actor/sim-*/{episodes,success}``  | a sim actor, per episode                                    |
| ``actor/<id>/episode_cost``         | every actor, per episode                                    |
| ``learner/{loss,epochs,iteration_s,snapshot_version,rows/<actor>}`` | the learner, per iteration  |
| ``learner/q_function``, ``learner/greedy_policy`` | images over position x velocity (voltage 0)   |

Timelines: ``step`` (an actor's sequence number), ``episode``, ``iteration``, and ``wall``
(seconds since the epoch) on everything, so that the processes line up. The recording id is
derived from the run name, so processes on different machines join one recording without
talking to each other. Sinks: a file (``--rerun-save``: one per process; ``dcmotor up`` merges
them) and/or a live viewer (``--rerun-connect``, gRPC). Logging runs off the control loop only.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
from pathlib import Path

import numpy as np

log = logging.getLogger(__name__)

APPLICATION = "dcmotor-rl"


def percentiles(values, quantiles: tuple[int, ...] = (50, 99)) -> dict[str, float]:
    """``{"p50": .., "p99": .., "max": ..}`` of ``values`` (the figures every latency and timing
    summary reports); an empty dict when there are none."""
    values = np.asarray(values, dtype=np.float64)
    if values.size == 0:
        return {}
    figures = {f"p{q}": float(v) for q, v in zip(quantiles, np.percentile(values, quantiles))}
    figures["max"] = float(values.max())
    return figures


def recording_id(run: str) -> str:
    return f"dcmotor-rl-{run}"


def add_options(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("logging (Rerun)")
    group.add_argument("--rerun-save", metavar="PATH", help="write this process's part of the run's recording (.rrd)")
    group.add_argument("--rerun-connect", metavar="URL", help="stream to a live Rerun viewer or server, e.g. "
                                                              "rerun+http://127.0.0.1:9876/proxy")


class Telemetry:
    """One process's logging into the run's recording; does nothing when no sink is set."""

    def __init__(self, run: str, save: str | None = None, connect: str | None = None, blueprint=None):
        self.enabled = bool(save or connect)
        self._rec = None
        if not self.enabled:
            return
        import rerun as rr  # imported only where logging is on

        self._rr = rr
        self._rec = rr.RecordingStream(APPLICATION, recording_id=recording_id(run))
        sinks = []
        if save:
            Path(save).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(save)))
        if connect:
            sinks.append(rr.GrpcSink(connect))
        self._rec.set_sinks(*sinks, default_blueprint=blueprint)

    def columns(self, entity: str, times: dict[str, np.ndarray], values: np.ndarray) -> None:
        """Many scalars at once: ``times`` maps timeline -> sequence ints (or 'wall' -> seconds)."""
        if self._rec is None or len(values) == 0:
            return
        rr = self._rr
        indexes = [rr.TimeColumn(name, timestamp=np.asarray(t, np.float64)) if name == "wall"
                   else rr.TimeColumn(name, sequence=np.asarray(t, np.int64)) for name, t in times.items()]
        self._rec.send_columns(entity, indexes=indexes, columns=rr.Scalars.columns(scalars=np.asarray(values, np.float64)))

    def scalar(self, entity: str, value: float, **times: float) -> None:
        if self._rec is None:
            return
        self._set_times(times)
        self._rec.log(entity, self._rr.Scalars(float(value)))

    def image(self, entity: str, image: np.ndarray, **times: float) -> None:
        if self._rec is None:
            return
        self._set_times(times)
        self._rec.log(entity, self._rr.Image(np.asarray(image)))

    def text(self, entity: str, text: str, **times: float) -> None:
        if self._rec is None:
            return
        self._set_times(times)
        self._rec.log(entity, self._rr.TextLog(text))

    def _set_times(self, times: dict[str, float]) -> None:
        for name, value in times.items():
            if name == "wall":
                self._rec.set_time(name, timestamp=float(value))
            else:
                self._rec.set_time(name, sequence=int(value))

    def close(self) -> None:
        if self._rec is not None:
            self._rec.flush()
            self._rec.disconnect()
            self._rec = None


def blueprint(actors: list[str] = ()):
    """The layout: the cart's signals, the sim actors' episodes, the learner's figures and maps."""
    import rerun.blueprint as rrb

    cart = [rrb.TimeSeriesView(origin="/actor", contents=[f"/actor/cart-*/{name}"], name=name)
            for name in ("position", "velocity", "voltage", "reply_ms", "step_period_ms")]
    return rrb.Blueprint(rrb.Horizontal(
        rrb.Vertical(*cart, name="hardware actor"),
        rrb.Vertical(rrb.TimeSeriesView(origin="/actor", contents=["/actor/sim-*/success", "/actor/*/episode_cost"],
                                        name="episodes"),
                     rrb.TimeSeriesView(origin="/learner", contents=["/learner/loss"], name="loss"),
                     rrb.TimeSeriesView(origin="/learner/rows", name="rows per actor"),
                     rrb.TimeSeriesView(origin="/learner", contents=["/learner/snapshot_version", "/learner/iteration_s"],
                                        name="snapshots"),
                     name="learning"),
        rrb.Vertical(rrb.Spatial2DView(origin="/learner/q_function", name="Q(pos, vel)"),
                     rrb.Spatial2DView(origin="/learner/greedy_policy", name="greedy action"),
                     name="policy"),
    ), collapse_panels=True)


def merge_recordings(parts: list[Path], out: Path) -> Path:
    """Join per-process .rrd files of one recording into one file (``rerun rrd merge``)."""
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        raise FileNotFoundError("no recording parts to merge")
    rerun = Path(sys.executable).with_name("rerun")
    command = [str(rerun) if rerun.exists() else "rerun", "rrd", "merge", "--continue-on-error", *map(str, parts), "-o", str(out)]
    completed = subprocess.run(command, capture_output=True, text=True, timeout=300)
    if completed.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed: {completed.stderr.strip()[-500:]}")
    return out
