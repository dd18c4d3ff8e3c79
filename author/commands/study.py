"""`shiftfeel study`: parameter studies of one shift of a profile.

- `--sensitivity`: the derivative of every smooth metric with respect to every fittable parameter, by JAX
  (forward mode through the whole shift), as elasticities (% change of the metric per % change of the
  parameter; a table counts as one parameter, all knots scaled together), sorted per metric. Each is checked
  against central differences at two steps: where the tangent disagrees with stable differences the
  difference is printed and marked, where the differences disagree the entry is "chaotic: not a number".
- `--monte-carlo N`: N shifts with the tooth phase uniform over a pitch and each `--tolerance NAME=REL`
  parameter uniform within +-REL of its value: the distribution of every metric and the probability of a clash.
- `--sweep NAME=START:STOP:N` (repeatable, a full grid): batched runs over parameter or operating values,
  one CSV row per point.
- `--ray ADDRESS`: the same chunks as Ray tasks on a cluster (`HOST:PORT` of
  its head, or `local`), the same result.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys

from author.maneuver_spec import MANEUVER_HELP, build_maneuver, push_force_arg
from physics.errors import UserError

SHOW_TOP = 8


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(
        name,
        help="sensitivities, Monte Carlo and sweeps of one shift",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("profile", help="profile file or library name")
    mode = p.add_mutually_exclusive_group(required=True)
    mode.add_argument("--sensitivity", action="store_true", help="elasticity of every metric to every parameter")
    mode.add_argument("--monte-carlo", type=int, metavar="N", help="N shifts over tooth phase and tolerances")
    mode.add_argument("--sweep", action="append", metavar="NAME=START:STOP:N", help="batched runs over a grid")
    p.add_argument(
        "--tolerance",
        action="append",
        metavar="NAME=REL",
        help="with --monte-carlo: the parameter varies uniformly within +-REL (a fraction) of its value",
    )
    p.add_argument(
        "--params",
        metavar="NAME,NAME...",
        help="with --sensitivity: only these parameters (default: every fittable one)",
    )
    p.add_argument("--seed", type=int, help="random seed of --monte-carlo (default 0)")
    p.add_argument("--shift", help="shift A-B (default: the profile's)")
    p.add_argument("--maneuver", default="robot", help=MANEUVER_HELP)
    p.add_argument("--push-force", type=float, metavar="N", help="knob force of --maneuver force, N (default 80)")
    p.add_argument("--duration", type=float, default=0.7, metavar="S", help="simulated time per shift (default 0.7)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value first (repeatable)")
    p.add_argument("--out", metavar="FILE.csv", help="write every row (sensitivity) or run (Monte Carlo, sweep)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument(
        "--ray",
        metavar="ADDRESS",
        help="run the study's chunks on the Ray cluster at HOST:PORT (local: a cluster of this machine's CPUs)",
    )


def _write_csv(path: str, header: list[str], rows: list[list[object]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def _clean(v):
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_clean(x) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def run(args: argparse.Namespace) -> int:
    args.push_force = push_force_arg(args.maneuver, args.push_force)
    if not 0 < args.duration <= 10:
        raise UserError(f"--duration {args.duration}: must be in (0, 10] s")
    if args.tolerance and args.monte_carlo is None:
        raise UserError("--tolerance needs --monte-carlo N")
    if args.seed is not None and args.monte_carlo is None:
        raise UserError("--seed applies to --monte-carlo N only")
    if args.params and not args.sensitivity:
        raise UserError("--params needs --sensitivity")
    if args.ray is not None:
        from author.fit.cluster import check_address

        check_address(args.ray)
    from author.setargs import load_with_sets

    profile = load_with_sets(args.profile, args.set)
    from physics.simulate import sim_input

    sim = sim_input(profile, args.shift)
    progress = not args.no_progress
    if args.sensitivity:
        return _sensitivity(args, profile, sim, progress)
    if args.monte_carlo is not None:
        return _monte_carlo(args, profile, sim, progress)
    return _sweep(args, profile, sim, progress)


def _monte_carlo(args: argparse.Namespace, profile, sim, progress: bool) -> int:
    """`--monte-carlo N`: the distribution of every metric over tooth phase and tolerances."""
    from author.fit import studies
    from physics.maneuvers import PositionManeuver

    tolerances = studies.parse_tolerances(args.tolerance, profile)
    maneuver = build_maneuver(sim, args.maneuver, args.push_force)
    if isinstance(maneuver, PositionManeuver):
        raise UserError("--monte-carlo needs a robot or force manoeuvre (a recorded position trace has one phase)")
    n_steps = int(round(args.duration / sim.dt))
    samples, study = studies.monte_carlo_study(
        profile, args.shift, maneuver, n_steps, args.monte_carlo, tolerances, seed=args.seed or 0
    )
    metrics = _run_batch_study(study, args.ray, progress)
    result = {
        "profile": profile.id,
        "shift": sim.setup.name,
        "runs": args.monte_carlo,
        "tolerances": tolerances,
        "clash_probability": float(metrics["clash"].mean()),
        "distribution": {k: studies.distribution(v) for k, v in metrics.items()},
    }
    if args.out:
        names = list(samples)
        cols = [n for n in names if samples[n].ndim == 1]
        header = cols + list(metrics)
        rows = [
            [float(samples[n][i]) for n in cols] + [float(metrics[k][i]) for k in metrics]
            for i in range(args.monte_carlo)
        ]
        _write_csv(args.out, header, rows)
    if args.json:
        json.dump(_clean(result), sys.stdout)
        print()
    else:
        print(
            f"{profile.name}, shift {sim.setup.name}: {args.monte_carlo} runs over tooth phase"
            + (f" and tolerances on {', '.join(tolerances)}" if tolerances else "")
        )
        print(f"  probability of a clash {result['clash_probability']:.1%}")
        print(f"  {'metric':<22} {'mean':>10} {'std':>10} {'p5':>10} {'p50':>10} {'p95':>10} {'max':>10}")
        for k, d in result["distribution"].items():
            print(f"  {k:<22} " + " ".join(f"{d[c]:>10.4g}" for c in ("mean", "std", "p5", "p50", "p95", "max")))
    return 0


def _sweep(args: argparse.Namespace, profile, sim, progress: bool) -> int:
    """`--sweep`: every metric on a grid of parameter values."""
    from author.fit import studies
    from physics.maneuvers import PositionManeuver

    axes = studies.parse_sweep(args.sweep, profile)
    n_steps = int(round(args.duration / sim.dt))

    def maneuver_for(s):
        man = build_maneuver(s, args.maneuver, args.push_force)
        if isinstance(man, PositionManeuver):
            raise UserError("--sweep needs a robot or force manoeuvre")
        return man

    points, study = studies.sweep_study(profile, args.shift, axes, maneuver_for, n_steps)
    metrics = _run_batch_study(study, args.ray, progress)
    total = next(iter(points.values())).size
    header = list(points) + list(metrics)
    rows = [[float(points[n][i]) for n in points] + [float(metrics[k][i]) for k in metrics] for i in range(total)]
    if args.out:
        _write_csv(args.out, header, rows)
    if args.json:
        json.dump(_clean({"profile": profile.id, "shift": sim.setup.name, "columns": header, "rows": rows}), sys.stdout)
        print()
    elif not args.out:
        print(",".join(header))
        for row in rows:
            print(",".join(f"{v:.6g}" for v in row))
    else:
        print(f"wrote {total} runs to {args.out}")
    return 0


def _run_batch_study(study, ray_address: str | None, progress: bool):
    """The metrics of a batched study: on this machine (the batch engine) or, with `--ray`, on a Ray cluster."""
    if ray_address is None:
        from author.fit import studies

        return studies.run_study(study, progress=progress)
    from author.fit import cluster

    return cluster.run_study_on_ray(study, ray_address, progress=progress)


def _sensitivity(args, profile, sim, progress: bool) -> int:
    from author.fit import sensitivities
    from physics.maneuvers import PositionManeuver
    from physics.simulate import position_arrays

    maneuver = build_maneuver(sim, args.maneuver, args.push_force)
    position = isinstance(maneuver, PositionManeuver)
    n_steps = int(round(args.duration / sim.dt))
    if position:
        maneuver = position_arrays(maneuver, sim.dt, 0)
        n_steps = min(n_steps, int(maneuver[0].shape[0]))
    names = None
    if args.params:
        names = [n.strip() for n in args.params.split(",") if n.strip()]
        allowed = set(sensitivities.sensitivity_names(profile))
        for n in names:
            if n not in allowed:
                why = "unknown" if n not in profile.param_set else "not differentiable (fixed structure)"
                raise UserError(
                    f"--params {n}: {why} parameter of a {profile.kind} profile"
                    f"{profile.param_set.suggest(n) if n not in profile.param_set else ''}"
                )
    if args.ray is not None:  # the same parameter chunks as Ray tasks (author/fit/cluster.py)
        from author.fit.cluster import sensitivity_on_ray

        sens = sensitivity_on_ray(profile, sim, maneuver, n_steps, position, args.ray, names=names, progress=progress)
        sens = sensitivities.difference_check(sens, sim, maneuver, n_steps, position)
    else:
        sens = sensitivities.sensitivity(profile, sim, maneuver, n_steps, position, names=names, progress=progress)
    rows = sens.rows(profile)
    if args.out:
        keys = ["metric", "metric_value", "parameter", "value", "derivative", "elasticity", "difference", "status"]
        keys += ["shown", "trusted"]
        _write_csv(args.out, keys, [[r[k] for k in keys] for r in rows])
    if args.json:
        json.dump(_clean({"profile": profile.id, "shift": sim.setup.name, "rows": rows}), sys.stdout)
        print()
        return 0
    steps = " and ".join(f"{h:.1%}" for h in sensitivities.FD_STEPS)
    print(f"{profile.name}, shift {sim.setup.name}: elasticities (% change of the metric per % of the parameter)")
    print(
        f"  each checked against central differences at {steps} steps; shown where they agree within "
        f"{sensitivities.AGREE_REL:.0%}"
    )
    for metric in sens.metrics:
        mine = [r for r in rows if r["metric"] == metric]
        value = mine[0]["metric_value"] if mine else math.nan
        if not math.isfinite(value) or value == 0:
            print(f"\n  {metric}: no such event in this shift (no elasticity)")
            continue
        print(f"\n  {metric} = {value:.4g}")
        for r in [r for r in mine if math.isfinite(r["shown"])][:SHOW_TOP]:
            note = "" if r["status"] == "tangent" else "  (central difference: the tangent is not stable)"
            print(f"    {r['parameter']:<34} {r['shown']:+9.3f}{note}")
        flagged = [r["parameter"] for r in mine if not math.isfinite(r["shown"])]
        if flagged:
            print(
                f"    chaotic: not a number ({len(flagged)}: the central differences at the two steps disagree): "
                f"{', '.join(flagged[:SHOW_TOP])}{', ...' if len(flagged) > SHOW_TOP else ''}"
            )
    return 0
