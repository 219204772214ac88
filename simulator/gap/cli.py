"""``dcmotor gap``: where the sim-to-real gap lies, which unmodelled effect causes it, how far it shrinks.

    dcmotor gap --real FILES... [--sim knn:FILES... | --sim physics[:PARAMS]] [--base EFFECTS] --out DIR [--seed S]
    dcmotor gap --real runs/<stamp>      # the cart's rows a learner stored in a dcmotor up run (or its state
                                         # folder, or the dataset.log): judged against the sims' model of that run
    dcmotor gap --selftest [--out DIR]

Bad input (missing arrays, mixed formats, one episode only, a --sim naming no usable model, an
unknown effect name, an --out folder that cannot be written; a run folder without stored rows or
with too few to decide, a dataset of another schema version, a torn dataset tail) gets one line
naming the file or option, and exit status 2, before any fit runs and before anything is written.
"""

from __future__ import annotations

import dataclasses
import sys
import time
from pathlib import Path

from protocol.commandline import InputError, Parser, output_dir, whole
from simulator.evaluation import PolicyLearner
from simulator.gap.data import GapError, is_run, load_real, load_run, sims_model
from simulator.gap.diagnose import DiagnosisSettings, check_effect_names, diagnose
from simulator.gap.models import BASE_EFFECTS, FitSettings


def build_parser() -> Parser:
    parser = Parser(prog="dcmotor gap", description=__doc__.split("\n")[0])
    parser.add_argument("--real", nargs="+", help="golf-cart .npz recordings (or directories of them), or one run "
                                                  "folder (runs/<stamp>, a learner's state folder, a dataset.log)")
    parser.add_argument("--sim", nargs="+", default=None,
                        help="the simulator under test: knn:FILES (files after the first may follow as separate "
                             "words), physics (base effects identified on the fitting part) or physics:PARAMS "
                             "(default: physics; for a run folder, the model its sim actors used)")
    parser.add_argument("--base", default=",".join(BASE_EFFECTS),
                        help=f"comma-separated effects of --sim physics (default {','.join(BASE_EFFECTS)})")
    parser.add_argument("--out", default="runs/gap", help="folder for report.json, report.md, figures, report.rrd (checked before any fit)")
    parser.add_argument("--seed", type=whole(0), default=0, help="seeds the fits' starts, bootstraps and the policy")
    parser.add_argument("--real-system", default=None, metavar="PARAMS",
                        help="a plant parameter file the policy is also run on, standing in for the real system "
                             "(e.g. the shipped identified plant when the simulator under test is 1-NN)")
    parser.add_argument("--no-policy", action="store_true", help="skip the policy gap (NFQ training)")
    parser.add_argument("--policy-episodes", type=whole(1), default=150, help="NFQ episodes for the policy gap")
    parser.add_argument("--fit-starts", type=whole(50), default=FitSettings.short_starts,
                        help=f"recorded starts each fit scores at 1-10 steps (half as many at 15-50; default "
                             f"{FitSettings.short_starts})")
    parser.add_argument("--fit-evaluations", type=whole(1), default=FitSettings.max_evaluations,
                        help=f"least-squares evaluations per fit (default {FitSettings.max_evaluations})")
    parser.add_argument("--selftest", action="store_true",
                        help="diagnose plants whose effect is withheld (tests/bench/gap_selftest.py runs the full one)")
    parser.add_argument("--cases", type=whole(1), default=None, help="--selftest: run only the first N cases")
    return parser


def sim_spec(words: list[str]) -> str:
    """``--sim knn:a.npz b.npz`` and ``--sim knn:a.npz,b.npz`` alike."""
    first, rest = words[0], words[1:]
    if rest and not first.startswith("knn:"):
        raise GapError(f"--sim: one simulator expected, got {' '.join(words)}")
    return ",".join([first, *rest]) if rest else first


def main(argv: list[str] | None = None, learn_policy: PolicyLearner | None = None) -> int:
    """``dcmotor gap``; ``learn_policy`` learns the policy gap's policy and the self-test's nfq
    collection policy (``deploy.gap`` hands it the learner's), without it those parts are refused."""
    args = build_parser().parse_args(list(sys.argv[1:] if argv is None else argv))
    began = time.time()
    try:
        if args.selftest:
            from simulator.gap.selftest import SelftestSettings, run_selftest
            output_dir(args.out)
            summary = run_selftest(SelftestSettings(seed=args.seed, max_cases=args.cases), out=Path(args.out),
                                   learn_policy=learn_policy)
            print(f"dcmotor gap --selftest: top-1 {summary['top1_accuracy_visible']} (cases whose data show the "
                  f"effect), pairs {summary['pair_accuracy']}, nulls {summary['null_accuracy']}, median 50-step shrink "
                  f"{summary['median_shrink_rollout_50']:.2f} over {summary['cases']} cases; wrote {args.out}")
            return 0
        if not args.real:
            raise GapError("--real: give the recordings to diagnose against (or --selftest)")
        base = check_effect_names([n.strip() for n in args.base.split(",") if n.strip()], "--base")
        run_info = None
        if is_run(args.real):
            real, run_info = load_run(args.real[0])
            spec, run_info["simulator_under_test"] = (sim_spec(args.sim), "as --sim names it") if args.sim \
                else sims_model(run_info)
            print(f"dcmotor gap: {args.real[0]}: {run_info['cart_rows']:,} rows of {', '.join(run_info['cart_actors'])} "
                  f"in {run_info['episodes']} episodes; {run_info['simulator_under_test']}")
        else:
            spec = sim_spec(args.sim or ["physics"])
            real = load_real(args.real)
        settings = DiagnosisSettings(base=base)
        settings = dataclasses.replace(
            settings, fit=FitSettings(args.fit_starts, args.fit_starts // 2, args.fit_evaluations, args.seed),
            select=dataclasses.replace(settings.select, seed=args.seed),
            policy=None if args.no_policy else dataclasses.replace(settings.policy, seed=args.seed,
                                                                   episodes=args.policy_episodes))
        real_system = None
        if args.real_system:
            from simulator.plant import ParamsError, load_params
            try:
                real_system = load_params(args.real_system)
            except ParamsError as error:
                raise GapError(f"--real-system: {error}") from error
        output_dir(args.out)  # the report is written after minutes of fitting: refuse a bad folder now
        diagnosis = diagnose(real, spec, list(args.real), settings, real_system=real_system, learn_policy=learn_policy)
        if run_info is not None:
            diagnosis.report["run"] = run_info
    except (GapError, InputError) as error:
        print(f"dcmotor gap: {error}", file=sys.stderr)
        return 2
    from simulator.gap.report import write
    paths = write(Path(args.out), diagnosis.report, diagnosis.before_grid, diagnosis.after_grid)
    verdict = diagnosis.report["verdict"]
    print(f"dcmotor gap: {verdict['decision']}: {', '.join(verdict['effects']) or 'no effect'}"
          f"{' (tied with ' + ', '.join(verdict['tied_with']) + ')' if verdict['tied_with'] else ''}; "
          f"50-step RMSE {diagnosis.report['shrink']['rollout_50'][0]:.4f} -> "
          f"{diagnosis.report['shrink']['rollout_50'][1]:.4f} rev held out; wrote {len(paths)} files to {args.out} "
          f"({time.time() - began:.0f} s)")
    return 0
