"""The diagnosis written out: ``report.json``, ``report.md`` with PNG figures, and a Rerun recording.

The figures: the share of the 50-step gap over position x velocity before and after the chosen
effects (heat maps), the gap by phase of motion, and the held-out improvement of each effect.
The Rerun recording (``report.rrd``) holds the same maps as tensors, the bars as bar charts
and the Markdown report as a text document.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from simulator.gap.where import PHASES


def write(out: Path, report: dict, before_grid: dict, after_grid: dict) -> list[Path]:
    """Every output file into ``out``; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / "report.json"]
    paths[0].write_text(json.dumps(report, indent=1, default=_plain) + "\n")
    figures = write_figures(out, report, before_grid, after_grid)
    markdown = markdown_report(report, [p.name for p in figures])
    (out / "report.md").write_text(markdown)
    paths += [out / "report.md", *figures, write_rerun(out / "report.rrd", report, before_grid, after_grid, markdown)]
    return paths


def _plain(value):
    if isinstance(value, (np.floating, np.integer)):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def write_figures(out: Path, report: dict, before_grid: dict, after_grid: dict) -> list[Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.2), constrained_layout=True)
    peak = max(np.nanmax(np.array(before_grid["mse"], float)), 1e-12)
    for axis, grid, title in ((axes[0], before_grid, "before"), (axes[1], after_grid, "after")):
        mse = np.sqrt(np.array(grid["mse"], float))
        image = axis.imshow(mse, origin="lower", aspect="auto", cmap="magma", vmin=0, vmax=np.sqrt(peak))
        axis.set_xticks(range(mse.shape[1]), _labels(grid["pos_edges"]), rotation=45, fontsize=7)
        axis.set_yticks(range(mse.shape[0]), _labels(grid["vel_edges"]), fontsize=7)
        axis.set_xlabel("position at start (rev)")
        axis.set_ylabel("velocity at start (rev/step)")
        axis.set_title(f"50-step RMSE {title} ({', '.join(report['verdict']['effects']) or 'no effect'} added)"
                       if title == "after" else "50-step RMSE of the simulator under test", fontsize=9)
        share = np.array(grid["share"], float)
        for (i, j), value in np.ndenumerate(share):
            if grid["starts"][i][j]:
                axis.text(j, i, f"{100 * value:.0f}%", ha="center", va="center", fontsize=6, color="cyan")
    figure.colorbar(image, ax=axes, label="RMSE (rev); text: share of the summed squared error")
    paths.append(out / "where_heatmap.png")
    figure.savefig(paths[-1], dpi=110)
    plt.close(figure)

    figure, axes = plt.subplots(1, 2, figsize=(11, 3.8), constrained_layout=True)
    phases = [e for e in report["where"] if e["map"] == "phase" and e["metric"] == "rollout_50"]
    phases.sort(key=lambda e: PHASES.index(e["region"]))
    axes[0].bar([e["region"] for e in phases], [e["share"] for e in phases],
                yerr=np.abs(np.array([[e["share"] - e["ci"][0], e["ci"][1] - e["share"]] for e in phases]).T),
                color="tab:red", alpha=0.8, label="share of the 50-step gap")
    axes[0].plot([e["region"] for e in phases], [e["starts_share"] for e in phases], "ko", label="share of starts")
    axes[0].tick_params(axis="x", rotation=30, labelsize=7)
    axes[0].legend(fontsize=7)
    axes[0].set_title("where: phase of motion", fontsize=9)
    ranking = report["ranking"]
    axes[1].barh([r["effect"] for r in ranking][::-1], [100 * r["improvement"] for r in ranking][::-1],
                 xerr=np.abs(np.array([[r["improvement"] - r["ci"][0], r["ci"][1] - r["improvement"]]
                                       for r in ranking][::-1]).T * 100) if ranking else None, color="tab:blue")
    axes[1].set_xlabel("held-out improvement (%), 90 % interval")
    axes[1].set_title("which effect (first round)", fontsize=9)
    axes[1].tick_params(axis="y", labelsize=7)
    paths.append(out / "which_effect.png")
    figure.savefig(paths[-1], dpi=110)
    plt.close(figure)
    return paths


def _labels(edges: list[float]) -> list[str]:
    return [f"{a:g}..{b:g}".replace("-inf..", "<").replace("..inf", "+") for a, b in zip(edges[:-1], edges[1:])]


def markdown_report(report: dict, figures: list[str]) -> str:
    verdict, shrink = report["verdict"], report["shrink"]
    lines = [f"# Sim-to-real gap: {report['simulator']['name']}", ""]
    run = report.get("run")
    if run:
        sims = ", ".join(f"{n:,} rows of {s}" for s, n in run["sim_rows"].items()) or "none"
        lines += [f"The cart's rows of a run: {run['dataset']}: {run['cart_rows']:,} rows of "
                  f"{', '.join(run['cart_actors'])} in {run['episodes']} episodes ({run['dropped_rows']} left out after "
                  f"a break in their episode); simulated rows: {sims}. Simulator under test: "
                  f"{run['simulator_under_test']}.", ""]
    if report["simulator"]["reference"]:
        lines += [f"Effects are ranked on the reference {report['simulator']['reference']} (the 1-NN model has no "
                  f"effects to add).", ""]
    lines += [f"Split: {report['split']['description']}; {report['split']['held_starts']} held-out starts.", "",
              "## Where", ""] + [f"- {line}" for line in report["where_top"]] + ["", f"![where]({figures[0]})", ""]
    lines += ["## Which effect", "", f"Decision: **{verdict['decision']}**: {', '.join(verdict['effects']) or 'none'}"
              + (f"; tied with {', '.join(verdict['tied_with'])} ({verdict['tie_reason']})" if verdict["tied_with"] else ""),
              ""]
    for member in verdict.get("order", []):
        lines.append(f"- `{member['effect']}`: {100 * member['share_of_whole']:.1f} % of the whole gap "
                     f"[{100 * member['ci_of_whole'][0]:.1f}, {100 * member['ci_of_whole'][1]:.1f}], "
                     f"{100 * member['of_remaining']:.1f} % [{100 * member['ci_of_remaining'][0]:.1f}, "
                     f"{100 * member['ci_of_remaining'][1]:.1f}] of what remained when it was added"
                     + "".join(f"; {note}" for note in member["decided_by"])
                     + (f"; **tied with {', '.join(member['tied_with'])}** beside the final partners: "
                        f"{member['tie_reason']}" if member.get("tied_with") else ""))
    if verdict.get("order"):
        lines.append("")
    if "undecided" in verdict:
        u = verdict["undecided"]
        lines += [f"Cannot decide on {u['effect']}: improvement {100 * u['improvement']:.1f} % "
                  f"[{100 * u['ci'][0]:.1f}, {100 * u['ci'][1]:.1f}] on {u['held_out_episodes']} held-out episodes; "
                  f"about {u['need_more_episodes']} more held-out episodes would settle it.", ""]
    lines += ["| effect | held-out before | after | improvement (90 % interval) | parameters | status |",
              "|---|---|---|---|---|---|"]
    for r in report["ranking"]:
        lines.append(f"| `{r['effect']}` | {r['heldout_rmse_before']:.4g} | {r['heldout_rmse_after']:.4g} | "
                     f"{100 * r['improvement']:+.1f} % [{100 * r['ci'][0]:+.1f}, {100 * r['ci'][1]:+.1f}] | "
                     f"{r['parameters']} | {r['status']} |")
    if report["excluded"]:
        lines += ["", "Not tried: " + "; ".join(f"`{k}` ({v})" for k, v in report["excluded"].items())]
    lines += ["", f"![which]({figures[1]})", "",
              "Fitted parameters of the chosen effects, and of the motor refitted with them (its coil lag as "
              "electrical_time_constant_s):", ""]
    for effect, params in verdict["params"].items():
        lines.append(f"- `{effect}`: " + ", ".join(f"{k} {v:.4g}" for k, v in params.items() if not isinstance(v, dict)))
    lines.append("- the motor: " + ", ".join(f"{k} {v:.4g}" for k, v in verdict["motor"].items()))
    lines += ["", "## How far it shrinks (held out)", "", "| metric | before | after | shrink (90 % interval) |",
              "|---|---|---|---|"]
    for metric in ("one_step", "rollout_10", "rollout_25", "rollout_50"):
        b, a = shrink[metric]
        low, high = report["shrink_ci"][metric]
        lines.append(f"| {metric} | {b:.5f} | {a:.5f} | {100 * (1 - a / b):.0f} % [{100 * low:.0f}, {100 * high:.0f}] |")
    policy = shrink.get("policy")
    if policy:
        lines += ["", f"Policy gap (NFQ trained {policy['training_episodes']} episodes in {policy['trained_in']}):", ""]
        for system in ("simulator_before", "simulator_after", "real"):
            result = policy.get(system)
            steps = result and result["mean_steps_to_goal"]
            lines.append(f"- {system}: " + (f"success {100 * result['success_rate']:.0f} %, steps to goal "
                                             f"{'-' if steps is None else f'{steps:.1f}'}" if result
                                             else policy.get("real_note", "")))
    drifting = [d for d in report["drift"] if d["drifts"]]
    if report["drift"]:
        lines += ["", "## Drift between sessions", "",
                  ("Drifting: " + ", ".join(f"{d['parameter']} (spread {d['spread']:.3g} around {d['pooled']:.3g})"
                                           for d in drifting)) if drifting else "No parameter drifts beyond its intervals."]
    return "\n".join(lines) + "\n"


def write_rerun(path: Path, report: dict, before_grid: dict, after_grid: dict, markdown: str) -> Path:
    import rerun as rr

    recording = rr.RecordingStream("dcmotor_gap")
    recording.save(str(path))
    for name, grid in (("before", before_grid), ("after", after_grid)):
        recording.log(f"where/rmse_50_{name}", rr.Tensor(np.sqrt(np.nan_to_num(np.array(grid["mse"], float))),
                                                         dim_names=("velocity bin", "position bin")))
        recording.log(f"where/share_50_{name}", rr.Tensor(np.array(grid["share"], float),
                                                          dim_names=("velocity bin", "position bin")))
    phases = [e for e in report["where"] if e["map"] == "phase" and e["metric"] == "rollout_50"]
    recording.log("where/phase_share_50", rr.BarChart([e["share"] for e in phases]))
    recording.log("which/improvement", rr.BarChart([r["improvement"] for r in report["ranking"]]))
    recording.log("report", rr.TextDocument(markdown, media_type=rr.MediaType.MARKDOWN))
    recording.flush()
    recording.disconnect()
    return path


def rerun_entities(path: Path) -> set[str]:
    """The entity paths a recording holds (read back with rerun's RRD reader)."""
    from rerun.chunk import RrdReader

    return {str(chunk.entity_path) for chunk in RrdReader(path).stream()}
