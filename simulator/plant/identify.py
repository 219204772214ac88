"""``dcmotor identify``: which of the plant's effects the recorded sessions support, and their values.

Procedure (all on the files given; nothing else is read):

1. ``quantization`` is on when every recorded position is a whole number of encoder counts;
   ``sensor_noise`` is on when a wheel at rest with no command shows reading jitter (its
   standard deviation in counts is the jitter's).
2. The recorded episodes are split into fitting and validation episodes: with three or more
   sessions the last session validates (sessions differ more than episodes within one),
   otherwise every ``validation_every``-th episode; a candidate is judged on validation only.
3. Every candidate effect is switched on and fitted; then backward elimination: each in turn
   is switched off and everything refitted; it stays only when the validation error without it
   is at least ``min_gain`` (relative) worse. (Effects interact - friction and load trade off -
   so judging each against the others all present finds what forward selection misses.)
4. An extra whole step (or two) of ``latency`` is tried last, kept on the same rule.
5. The chosen effects are fitted once more on every episode (from two starting points, the
   lower training cost wins), and the result is written as a parameter file whose ``notes``
   record the selection.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from protocol.commandline import InputError, Parser, number, output_file, whole
from protocol.golfcart import DataError, Recording, load_transitions
from simulator.plant.effects import EFFECTS, ParamsError, PlantParams
from simulator.plant.fidelity import DEFAULT_OBSERVER_GAIN, Episodes, build_episodes
from simulator.plant.fitting import PRIOR_FIXED, FitResult, Objective, fit

CANDIDATES = ("coulomb_friction", "spring_load", "tyre_windup", "backlash", "saturation", "dead_zone",
              "current_limit", "end_stop", "thermal_drift")
"""Effects tried by default, in this order. The others can be asked for with --effects but are
left out by default, each for a reason found on the shared sessions:

* viscous_friction: with a first-order motor it only adds to the back-EMF damping
  (1/time_constant), so it cannot be told apart from the time constant (fits put it at 0);
* cogging: a scan of one-step residuals against position over 0.5..80 cycles/rev shows no
  periodic line, only the smooth load shape spring_load takes up;
(latency, quantization and sensor_noise are always identified, see the module docstring.)"""

STARTING_VALUES = {
    # Where earlier fits to the shared training sessions settled: a start in the right basin
    # saves iterations (the fit still moves every value; see the notes of the shipped file).
    "motor": {"speed_per_volt": 4.0, "time_constant_s": 0.1},
    "dead_zone": {"width": 0.1}, "coulomb_friction": {"kinetic": 5.0, "breakaway": 15.0, "stribeck_speed": 0.5},
    "spring_load": {"stiffness": 3.0, "centre": 0.0, "cubic": 40.0},
    "tyre_windup": {"stiffness": 300.0, "limit": 6.0}, "end_stop": {"position": 0.55, "stiffness": 100.0},
    "current_limit": {"coefficient": 1.0, "time_constant_s": 0.3},
    "backlash": {"width": 0.01},
    "saturation": {"limit": 0.75}, "viscous_friction": {"coefficient": 1.0},
    "cogging": {"amplitude": 1.0, "phase": 0.0}, "thermal_drift": {"coefficient": 0.2, "time_constant_s": 60.0},
}


SECOND_FRICTION_START = {"kinetic": 5.0, "breakaway": 10.0, "stribeck_speed": 0.05}
"""A narrow-Stribeck start for the final fit: friction falling to kinetic soon after breakaway."""


def encoder_effects(transitions: Recording, params: PlantParams) -> tuple[PlantParams, dict]:
    """Switch quantization/sensor_noise on or off from what the recorded readings show."""
    counts_per_rev = int(params.value("quantization", "counts_per_rev"))
    counts = transitions.pos * counts_per_rev
    whole = bool(np.all(np.abs(counts - np.round(counts)) < 1e-6))
    # At rest: zero command for this and the previous step and no recorded motion before.
    rest = (transitions.voltage == 0) & (transitions.vel == 0)
    jumps = np.round(transitions.next_vel[rest] * counts_per_rev)
    jitter = jumps[np.abs(jumps) <= 1]
    # Reading noise makes +-1 count flips at rest; real creep is one-sided and larger.
    noise_std = float(np.sqrt(np.mean(jitter ** 2) / 2.0)) if len(jitter) else 0.0
    params = params.with_effects(on=["quantization"] if whole else [], off=[] if whole else ["quantization"])
    noisy = noise_std >= 0.05
    params = params.with_values(sensor_noise={"std_counts": round(noise_std, 4), "enabled": noisy})
    return params, {"positions_whole_counts": whole, "rest_jitter_std_counts": noise_std}


def identify(transitions: Recording, candidates: tuple[str, ...] = CANDIDATES, min_gain: float = 0.01,
             validation_every: int = 4, max_evaluations: int = 40, starts: int = 2000,
             latencies: tuple[int, ...] = (0, 1, 2), log=print) -> tuple[PlantParams, float]:
    """Identified parameters and the observer gain for warm-up (see the module docstring)."""
    episodes = build_episodes(transitions)
    count = len(episodes.length)
    session = transitions.session[transitions.episode_starts()]
    if len(np.unique(session)) >= 3:
        # Judge effects on a session the fit never saw: sessions differ more than episodes do.
        validation = session == session.max()
        validation_on = f"session {Path(transitions.sources[session.max()]).name}"
    else:
        validation = np.arange(count) % validation_every == validation_every - 1
        validation_on = f"every {validation_every}th episode"
    if validation.all() or not validation.any():
        raise ValueError(f"need at least {validation_every} episodes to fit and validate, got {count}")
    fit_part, check_part = _split(episodes, ~validation), _split(episodes, validation)
    fit_objective = Objective(fit_part, short_starts=starts, long_starts=starts // 2, seed=1)
    check_objective = Objective(check_part, short_starts=starts, long_starts=starts // 2, seed=2)

    params, encoder_notes = encoder_effects(transitions, PlantParams())
    params = params.with_values(**STARTING_VALUES)

    def score(result: FitResult) -> float:
        return float(np.mean(check_objective.residuals(result.params, result.observer_gain) ** 2))

    full = params.with_values(latency={"enabled": False, "steps": 0}).with_effects(on=candidates)
    best = fit(full, fit_objective, DEFAULT_OBSERVER_GAIN, max_evaluations)
    best_score = score(best)
    log(f"identify: all candidates on ({', '.join(candidates) or 'none'}): validation error {best_score:.4g}")
    selection = [{"trial": "all", "validation_error": best_score}]
    def drop_if_unneeded(trial_params, label: str, trial: str) -> None:
        """Refit without something; it goes when the refit is not min_gain worse on validation."""
        nonlocal best, best_score
        result = fit(trial_params, fit_objective, best.observer_gain, max_evaluations)
        value = score(result)
        loss = value / best_score - 1.0
        kept = loss >= min_gain
        log(f"identify: - {label:<17} validation error {value:.4g} ({100 * loss:+.1f}% without it): "
            f"{'kept' if kept else 'dropped'}")
        selection.append({"trial": trial, "validation_error": value, "relative_loss": loss, "kept": kept})
        if not kept:
            best, best_score = result, value

    # Backward elimination, one effect at a time.
    for effect in candidates:
        drop_if_unneeded(best.params.with_effects(off=[effect]), effect, f"-{effect}")
    # Whole-step latency last: whether an extra step of delay fits better once the effects are in.
    for steps in latencies:
        if steps == 0:
            continue
        trial = best.params.with_values(latency={"enabled": True, "steps": steps, "fraction": 0.0})
        result = fit(trial, fit_objective, best.observer_gain, max_evaluations)
        value = score(result)
        gain = 1.0 - value / best_score
        kept = gain >= min_gain
        log(f"identify: latency {steps} step(s)   validation error {value:.4g} ({100 * gain:+.1f}%): "
            f"{'kept' if kept else 'dropped'}")
        selection.append({"trial": f"latency.steps={steps}", "validation_error": value, "relative_gain": gain,
                          "kept": kept})
        if kept:
            best, best_score = result, value
    chosen_latency = best.params.value("latency", "steps") if best.params.enabled("latency") else 0
    # The values: one last fit of the chosen effects on every episode, validation ones included,
    # from two starts (friction's Stribeck width has two basins); the lower cost wins.
    all_objective = Objective(episodes, short_starts=starts, long_starts=starts // 2, seed=3)
    starts_from = [best.params]
    if best.params.enabled("coulomb_friction"):
        starts_from.append(best.params.with_values(coulomb_friction=SECOND_FRICTION_START))
    finals = [fit(start, all_objective, best.observer_gain, max_evaluations) for start in starts_from]
    best = min(finals, key=lambda result: result.cost)
    log(f"identify: final fit of {', '.join(best.params.enabled_effects)} on all {count} episodes "
        f"(costs from {len(finals)} starts: {', '.join(f'{r.cost:.4g}' for r in finals)})")
    notes = {
        "identified_from": [Path(s).name for s in transitions.sources],
        "transitions": len(transitions),
        "observer_gain": best.observer_gain,
        "latency_steps_chosen": chosen_latency,
        "selection": selection,
        "encoder": encoder_notes,
        "validation_error": best_score,
        "validated_on": validation_on,
        "fixed_by_prior": {f"{group}.{key}": value for group, key in PRIOR_FIXED
                           for value in [best.params.value(group, key)]},
    }
    final = PlantParams(dict(best.params.motor), best.params.effects, notes)
    return final, best.observer_gain


def _split(episodes: Episodes, mask: np.ndarray) -> Episodes:
    return Episodes(episodes.pos[mask], episodes.voltage[mask], episodes.action[mask], episodes.length[mask],
                    episodes.approach[mask], episodes.pad)


def build_parser() -> Parser:
    parser = Parser(prog="dcmotor identify", description=__doc__.split("\n")[0])
    parser.add_argument("files", nargs="+", help="golf-cart session .npz files or directories of them")
    parser.add_argument("--out", default="params.json",
                        help="parameter file to write (default params.json; its folder is checked before the fit)")
    parser.add_argument("--effects", default=",".join(CANDIDATES),
                        help=f"comma-separated candidate effects to try, in order (default {','.join(CANDIDATES)})")
    parser.add_argument("--latencies", default="0,1,2", help="whole-step latencies to try (default 0,1,2)")
    parser.add_argument("--min-gain", type=number(0.0), default=0.01,
                        help="relative validation loss without an effect for it to be kept (default 0.01)")
    parser.add_argument("--max-evaluations", type=whole(1), default=40,
                        help="least-squares evaluations per fit, not counting the finite-difference Jacobian "
                             "(default 40)")
    parser.add_argument("--starts", type=whole(50), default=2000, help="recorded starts per objective (default 2000, at least 50)")
    return parser


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = build_parser()
    args = parser.parse_args(argv)
    names = [name.strip() for name in args.effects.split(",") if name.strip()]
    fittable = set(EFFECTS) - {"latency", "quantization", "sensor_noise"}
    for name in names:
        if name not in fittable:
            parser.error(f"--effects: '{name}' is not a fittable effect; choose from {', '.join(sorted(fittable))} "
                         f"(latency, quantization and sensor_noise are always identified)")
    args.effects = tuple(names)
    try:
        args.latencies = tuple(int(x) for x in args.latencies.split(","))
    except ValueError:
        parser.error(f"--latencies: expected comma-separated whole numbers, got {args.latencies!r}")
    if not args.latencies or min(args.latencies) < 0 or max(args.latencies) > 3:
        parser.error("--latencies: give one or more whole numbers in 0..3")
    return args


def main(argv: list[str] | None = None) -> int:
    args = _parse(list(sys.argv[1:] if argv is None else argv))
    try:
        transitions = load_transitions(args.files)
        episodes = len(transitions.episode_starts())
        if episodes < 4:
            raise InputError(f"{', '.join(transitions.sources)}: {episodes} episode(s); identification needs at least 4 "
                             f"(some to fit on, some to validate on)")
        output_file(args.out)  # before the fit: minutes of work must not end in a folder that cannot be written
    except (DataError, InputError) as error:
        print(f"dcmotor identify: {error}", file=sys.stderr)
        return 2
    began = time.time()
    try:
        params, _ = identify(transitions, args.effects, args.min_gain, max_evaluations=args.max_evaluations,
                             starts=args.starts, latencies=args.latencies)
        params.save(args.out)
    except (ValueError, ParamsError, OSError) as error:
        print(f"dcmotor identify: {error}", file=sys.stderr)
        return 1
    print(f"dcmotor identify: effects {', '.join(params.enabled_effects)}; wrote {args.out} "
          f"({time.time() - began:.0f} s)")
    return 0
