"""`shiftfeel fit`: fit a profile's parameters to target shifts (traces or profiles) with JAX gradients.

The fitted profile is the start profile with the free parameters changed; everything else stays. The fit
minimises the knob force error over time and over travel (and optional metric terms), averaged over tooth
phases with `--phases`, by Levenberg-Marquardt with forward-mode Jacobians of the whole shift; a physical start
fitted to traces takes the population fit (smoothed Jacobians over batched simulations) from the start and from
the distinct basins of a screened box, keeping the run that ends lowest (`--search`). Ctrl-C stops it and
writes the best parameters of its runs so far.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from physics.errors import UsageError, UserError

# `author.fit.defaults.SEARCHES`, spelt out here: the fit package imports JAX, which `fit --help` does not need
SEARCHES = ("basins", "single", "multistart")
FIT_MANEUVER_HELP = (
    "robot (default for profile targets), force, position:FILE.csv, or replay (the trace's own knob "
    "motion; default for trace targets)"
)


# One function: the options in the order `fit --help` lists them (a declaration, read top to bottom).
def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="fit a profile's parameters to target shifts", description=__doc__)
    p.add_argument(
        "targets",
        nargs="+",
        metavar="TARGET",
        help="a CSV or MF4 trace, or a profile (file or library name); SOURCE@operating.NAME=VALUE sets "
        "an operating value for that target's shift",
    )
    p.add_argument("--start", required=True, metavar="PROFILE", help="the profile whose parameters are fitted")
    p.add_argument(
        "--free",
        metavar="NAME,NAME...",
        help="parameters to fit, comma-separated (default: the ones one shift's knob force identifies, e.g. "
        "linkage.stiffness, sync.cone_mu, sync.chamfer_angle; the report lists those it fitted)",
    )
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value of the start profile first")
    p.add_argument("--shift", help="shift A-B simulated for every target (default: the start profile's)")
    p.add_argument("--maneuver", help=FIT_MANEUVER_HELP)
    p.add_argument("--push-force", type=float, metavar="N", help="knob force of --maneuver force, N (default 80)")
    p.add_argument("--phases", type=int, metavar="N", help="average the loss over N initial tooth phases (vmapped)")
    p.add_argument("--weights", metavar="W,W...", help="weight of each target in the joint loss (default 1 each)")
    p.add_argument(
        "--terms",
        metavar="TERM=W,...",
        help="loss terms and weights: time, travel, impulse, work, and smooth metrics such as "
        "peak_sync_force_N, sync_time_s, second_load_N (default time=1,travel=1)",
    )
    p.add_argument(
        "--refine",
        metavar="TERM=W,...",
        help="a last stage with other weights of the --terms (e.g. time=1 after time=1,travel=1: the "
        "force over travel widens the basin of a far-off start, time alone is smooth at the optimum "
        "and gives the best-founded standard errors)",
    )
    p.add_argument("--huber", type=float, metavar="N", help="Huber loss with this threshold (N) for measured outliers")
    p.add_argument(
        "--channels",
        metavar="ROLE=NAME,...",
        help="MF4 channel names: position=..., force=... [input_speed=..., vehicle_speed=...] "
        "(default position=x_m,force=load_x_N, the rig recorder's)",
    )
    p.add_argument(
        "--duration", type=float, metavar="S", help="simulated time per shift, s (default 0.7, or a trace's length)"
    )
    p.add_argument(
        "--max-iterations",
        type=int,
        default=50,
        metavar="N",
        help="optimiser steps per stage (default 50); a fit runs one to three stages, and with --method "
        "population up to two more from a better point found around its end",
    )
    p.add_argument(
        "--max-step",
        type=float,
        default=2.0,
        metavar="Z",
        help="trust region of one step in the optimiser's variables (logits of the position in each "
        "range; default 2); smaller keeps a far-off start (feel to design) near its basin",
    )
    p.add_argument(
        "--no-align",
        action="store_true",
        help="skip the first stage that matches the smooth metrics of profile targets",
    )
    p.add_argument(
        "--method",
        choices=("population", "exact"),
        help="population: smoothed Jacobians, batched steps, the force averaged over tooth phases and weighted "
        "by their spread (holds on a chattering ring; default for a physical start fitted to traces); exact: "
        "forward-mode Jacobians of the whole shift (smooth trajectories; default otherwise)",
    )
    p.add_argument(
        "--search",
        choices=SEARCHES,
        help="the global stage of --method population (default basins for a physical start fitted to traces, "
        "single otherwise; exact has one run): basins screens 32 seeded points per free value over +-45 %% of each "
        "and runs the whole fit from the start and from up to 4 distinct basins among the best, keeping the run "
        "that ends lowest (4-8x the simulations of one run); single runs it once from the start (seeded "
        "populations first); multistart from the start and the 2 best of 14 seeded points",
    )
    p.add_argument("--out", required=True, metavar="FITTED.json", help="write the fitted profile")
    p.add_argument("--report", metavar="DIR", help="write report.txt, report.json, loss_history.csv, overlay.png")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _check(args: argparse.Namespace) -> None:
    if args.phases is not None and not 1 <= args.phases <= 256:
        raise UserError(f"--phases {args.phases}: must be between 1 and 256")
    if args.duration is not None and not 0 < args.duration <= 10:
        raise UserError(f"--duration {args.duration}: must be in (0, 10] s")
    if not 1 <= args.max_iterations <= 10000:
        raise UserError(f"--max-iterations {args.max_iterations}: must be between 1 and 10000")
    if args.huber is not None and not args.huber > 0:
        raise UserError(f"--huber {args.huber}: the threshold must be a positive force in N")
    if not args.max_step > 0:
        raise UserError(f"--max-step {args.max_step}: must be a positive number")
    from author.maneuver_spec import push_force_arg

    args.push_force = push_force_arg(args.maneuver, args.push_force)


def run(args: argparse.Namespace) -> int:
    _check(args)
    from author.fit.targets import parse_targets
    from author.fit.transforms import resolve_free
    from author.setargs import load_with_sets

    start = load_with_sets(args.start, args.set)
    names = None if args.free is None else [n.strip() for n in args.free.split(",") if n.strip()]
    free = resolve_free(start.kind, names)  # bad names fail before anything is simulated
    from author.fit import parse_terms

    terms = parse_terms(args.terms)
    refine = None if args.refine is None else parse_terms(args.refine)
    extra = [k for k, w in (refine or {}).items() if w > 0 and terms.get(k, 0.0) <= 0]
    if extra:
        raise UserError(f"--refine {extra[0]}: only terms of --terms can be reweighted ({', '.join(terms)})")
    targets = parse_targets(args.targets, args.weights, args.channels)
    _check_pairs(args, start, targets)

    import numpy as np

    from author.fit import alignment_problem, build_problem
    from author.fit.analysis import analyse
    from author.fit.fitting import run_fit
    from author.fit.report import write_report

    method, phases, terms = _method(args, start, targets, terms)
    problem = build_problem(
        start,
        targets,
        free,
        shift=args.shift,
        maneuver=args.maneuver,
        push_force=args.push_force,
        phases=phases,
        duration_s=args.duration,
        terms=terms,
        huber_N=args.huber,
        phase_mean=method == "population",
    )
    align = None if args.no_align or method == "population" else alignment_problem(problem)
    stages = [align] if align is not None else []
    if refine is not None:
        stages.append(problem)
        problem = problem.with_terms(refine)
    elif method == "population":
        stages.append(problem)  # the final problem weighted again where the first stage ended
    result = run_fit(
        problem,
        max_iterations=args.max_iterations,
        progress=not args.no_progress,
        stages=stages,
        max_step=args.max_step,
        method=method,
        search=args.search,
    )
    with open(args.out, "w") as f:
        f.write(result.profile.to_json())
    fit_sims = start_sims = None
    if args.report or any(t.is_profile for t in targets):
        fit_sims = problem.simulate(result.lm.z)
        start_sims = problem.simulate(np.asarray(result.z0))
    analysis = analyse(result, fit_sims, start_sims)
    if args.report:
        write_report(args.report, result, analysis, fit_sims, start_sims)
    _print(args, result, analysis)
    if result.lm.interrupted:
        print("interrupted: wrote the best parameters so far", file=sys.stderr)
        return 130
    return 0


def _chosen_method(args: argparse.Namespace, start, targets) -> str:
    """`--method`, or its default (`defaults.default_method`: the population fit for a physical start fitted
    to traces only, else exact)."""
    from author.fit.defaults import default_method

    return args.method if args.method is not None else default_method(start.kind, targets)


def _check_pairs(args: argparse.Namespace, start, targets) -> None:
    """Options that only apply with other options or targets, refused when they would be ignored."""
    from author.fit.targets import MDF_SUFFIXES

    if args.channels is not None and not any(
        Path(t.label.split("@")[0]).suffix.lower() in MDF_SUFFIXES for t in targets
    ):
        raise UsageError("--channels names MF4 channels: it applies to MF4 trace targets only (none given)")
    method = _chosen_method(args, start, targets)
    population = method == "population"
    from author.fit.defaults import resolve_search

    resolve_search(method, args.search, start.kind, targets)  # a stage the method has not: refused before a run
    if args.no_align and (population or not any(t.is_profile for t in targets)):
        why = "--method population" if population else "no target is a profile"
        raise UsageError(f"--no-align skips the metric stage of profile targets with --method exact ({why} here)")
    if population and args.terms is not None:
        from author.fit import parse_terms

        kept = ("time", "travel", "impulse")
        other = [k for k, w in parse_terms(args.terms).items() if w > 0 and k not in kept]
        if other:
            raise UsageError(
                f"--terms {other[0]}: --method population fits the force terms {', '.join(kept)} only "
                "(metric terms need --method exact)"
            )


def _method(args: argparse.Namespace, start, targets, terms: dict[str, float]):
    """`(method, phases, terms)`: `--method` or its default for the start and the targets (the population fit for
    a physical start fitted to traces only), the tooth phases (P,) or None, and the terms that method takes."""
    from physics.phases import phase_grid

    method = _chosen_method(args, start, targets)
    if method == "population":
        from author.fit.recovery import PHASES, POPULATION_TERMS

        phases = phase_grid(args.phases or PHASES)
        kept = {k: w for k, w in terms.items() if k in ("time", "impulse", "travel")}  # metric terms left here weigh 0
        terms = dict(POPULATION_TERMS) if args.terms is None else kept or {"time": 1.0}
    else:
        phases = phase_grid(args.phases) if args.phases else None
    return method, phases, terms


def _print(args: argparse.Namespace, result, analysis) -> None:
    """The fit's summary on stdout: JSON with `--json`, else the text report and where the files went."""
    from author.fit.report import format_text, summary

    if args.json:
        out = summary(result, analysis)
        out["out"] = args.out
        json.dump(out, sys.stdout, allow_nan=False)
        print()
    else:
        print(format_text(result, analysis))
        print(f"\nwrote {args.out}" + (f" and the report in {args.report}" if args.report else ""))
