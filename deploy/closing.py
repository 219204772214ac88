"""The end of ``dcmotor up``: the final policy's greedy tests (the plant; the device itself with
``--port``), ``summary.json`` and the closing lines that say in plain words what was learned.

| key of summary.json         | meaning                                                           |
|-----------------------------|-------------------------------------------------------------------|
| ``greedy_success``          | the final policy's success from the 100 fixed starts on the physics plant |
| ``greedy_steps_to_goal``, ``greedy_failures`` | the same test's steps to goal and failures      |
| ``device_greedy_success``, ``device_greedy_starts`` | the test on the device (``--port``); null where none ran |
| ``cart_episodes``, ``cart_successes``, ``cart_minutes`` | the cart's episodes, successes, minutes of steps |
| ``iterations``, ``stored_rows`` | the learner's NFQ iterations and stored transitions           |
| ``sims_model``, ``sims_model_note`` | what the sim actors ran                                     |
| ``minutes``                 | the run's length as asked                                         |
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from deploy.supervise import Child, Watch
from protocol import wire
from protocol.policy import QNetwork
from protocol.telemetry import merge_recordings

PAPER = "the paper's hardware run: 24 successful episodes of 150 in 10 min 35 s"


def closing_lines(args, run: str, out: Path, watch: Watch, sim: str, why: str, children: list[Child]) -> str:
    """The closing lines: what was learned, in plain words, and what to do next; the same figures go
    to ``summary.json`` in the run folder (``run_summary``)."""
    summary = run_summary(args, out, watch, sim, why)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    lines = [""]
    device = "real" if args.port else "virtual"
    lines.append(f"The {device} cart ran {summary['cart_episodes']} episodes ({summary['cart_minutes']:.1f} min of "
                 f"steps, more with the repositioning between episodes), {summary['cart_successes']} of them ending on "
                 f"target; the sim actors ran {summary['sim_episodes']} episodes in {sim}.")
    lines.append(f"The learner ran {summary['iterations']} NFQ iterations on {summary['stored_rows']:,} stored "
                 f"transitions and published a snapshot after each, the best network its validation had found; the "
                 f"cart acted on {summary['cart_snapshots_taken']} of them.")
    if summary["greedy_success"] is not None:
        model = "the virtual cart's model" if not args.port else "the project's model of the golf cart, not this device"
        lines.append(f"Greedy test: the final policy, run without exploration from the 100 fixed starts on the physics "
                     f"plant ({model}), succeeded from {round(summary['greedy_success'] * 100)} of them "
                     f"(success: at step 250 the wheel is within 0.05 rev = 18 degrees of the target and moving slower "
                     f"than 0.01 rev per step); mean steps to goal {summary['greedy_steps_to_goal']:.0f}, "
                     f"{summary['greedy_failures']} left the allowed range.")
        if summary["device_greedy_success"] is not None:
            lines.append(f"On the device itself ({args.port}): {round(summary['device_greedy_success'] * 100)} % of "
                         f"{summary['device_greedy_starts']} starts, the wheel driven to each first, no exploration; "
                         f"mean steps to goal {summary['device_steps_to_goal']:.0f}.")
        lines.append(f"For comparison, {PAPER}; this run's cart had {summary['cart_successes']} successes in "
                     f"{summary['cart_episodes']} episodes.")
        lines.append(f"Policy saved to {out / 'policy.json'}.")
    else:
        lines.append("No snapshot came from the learner, so there is no policy to test (see logs/learner.log).")
    lines.append(f"Simulator: {why}.")
    if summary.get("model_version"):
        lines.append(f"The sims ran the learner's model of the cart up to version {summary['model_version']} (fitted on "
                     f"the cart's latest {summary['model_rows']:,} transitions); predicting those 10 steps ahead it was "
                     f"off by {summary['model_rollout_10']:.4f} rev (RMSE; the shipped plant "
                     f"{summary['model_prior_rollout_10']:.4f}), 50 steps ahead {summary['model_rollout_50']:.4f} rev.")
    elif sim == "model":
        lines.append("The learner made no model of the cart in this run, so the sims ran the shipped plant"
                     f"{': ' + summary['model_waiting'] if summary.get('model_waiting') else ''}.")
    recording = _merge(out)
    lines.append("Next:")
    if summary["greedy_success"] is not None:
        lines.append(f"  dcmotor evaluate {out / 'policy.json'} --sim physics     # the greedy test again, or --sim knn")
        if args.port:
            lines.append(f"  dcmotor evaluate {out / 'policy.json'} --port {args.port}     # on the device again")
    if recording is not None:
        lines.append(f"  rerun {recording}                        # open the recording (where there is a display)")
        lines.append(f"  rerun --serve-web {recording}            # headless: serve it, then open the printed URL in a browser")
    lines.append(f"  logs of every process: {out / 'logs'}; figures: {out / 'summary.json'}")
    return "\n".join(lines)


def run_summary(args, out: Path, watch: Watch, sim: str, why: str) -> dict:
    """What the run did and what its final policy does, in the simulator and on the device (--port)."""
    cart = watch.actors.get("cart-0", {})
    sims = [v for k, v in watch.actors.items() if k.startswith("sim-")]
    summary = {"minutes": args.minutes, "cart_episodes": int(cart.get("episodes", 0)),
               "cart_successes": int(cart.get("successes", 0)), "cart_minutes": float(cart.get("rows", 0)) * 0.02 / 60,
               "sim_episodes": int(sum(s.get("episodes", 0) for s in sims)), "sims": args.sims, "sims_model": sim,
               "sims_model_note": why, "iterations": int(watch.learner.get("iteration", 0)),
               "stored_rows": int(watch.learner.get("stored_rows", 0)), "greedy_success": None,
               "greedy_steps_to_goal": None, "greedy_failures": None, "device": args.port,
               "device_greedy_success": None, "device_greedy_starts": None, "device_steps_to_goal": None,
               "snapshots_published": int(watch.learner.get("snapshots_published", 0)),
               "cart_snapshots_taken": int(cart.get("snapshots_taken", 0)),
               **{k: int(watch.learner[k]) for k in ("model_version", "model_rows") if k in watch.learner},
               **{k: watch.learner[k] for k in ("model_rollout_10", "model_rollout_50", "model_prior_rollout_10",
                                                "model_prior_rollout_50") if k in watch.learner},
               "model_waiting": watch.learner_text or None}
    if watch.snapshot is None:
        return summary
    evaluation = _evaluate(watch.snapshot, out)
    summary.update(greedy_success=evaluation.success_rate, greedy_steps_to_goal=evaluation.mean_steps_to_goal,
                   greedy_failures=evaluation.failures)
    if args.port and args.device_starts:
        from actor.device_test import greedy_on_device
        from simulator.evaluation import fixed_starts

        print(f"dcmotor up: greedy test on {args.port} from {args.device_starts} starts ...", flush=True)
        snapshot = watch.snapshot
        network = QNetwork(snapshot.layers, tuple(snapshot.input_scale), snapshot.features)
        device = greedy_on_device(args.port, network, fixed_starts(args.device_starts), priority=50)
        summary.update(device_greedy_success=device.success_rate, device_greedy_starts=device.starts,
                       device_steps_to_goal=device.mean_steps_to_goal, device_test=device.as_dict())
    return summary


def _evaluate(snapshot: wire.Snapshot, out: Path):
    from protocol.policy_file import save_policy
    from simulator.evaluation import evaluate
    from simulator.plant import PlantDynamics, load_params

    evaluation = evaluate([snapshot.layers], PlantDynamics(load_params()), scales=[snapshot.input_scale],
                          features=snapshot.features)[0]
    save_policy(out / "policy.json", snapshot.layers, snapshot.input_scale,
                meta={"snapshot_version": snapshot.version, "learner": snapshot.learner, "trained_on": "dcmotor up",
                      "greedy_physics": evaluation.as_dict()}, features=snapshot.features)
    return evaluation


def _merge(out: Path) -> Path | None:
    parts = sorted((out / "rerun").glob("*.rrd"))
    if not parts:
        return None
    try:
        return merge_recordings(parts, out / "recording.rrd")
    except (OSError, RuntimeError) as error:
        print(f"dcmotor up: could not merge the recording parts in {out / 'rerun'}: {error}", file=sys.stderr)
        return None
