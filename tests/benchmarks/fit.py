"""Benchmark: the fit as a battery of recovery problems, ours beside scipy.optimize.least_squares.

The problems are those of the acceptance battery (author/fit/recovery.py): a physical library profile as it is
(its own light ring damping), 2-5 parameters changed by 10-40 %, the simulated trace (robot or force manoeuvre)
as the target, the unchanged profile as the start; `--cases N` of them (default 10), drawn in turn from the
five profiles with seed `--seed`.

Both optimisers minimise the same residuals (the force over time of the tooth-phase mean of the fitted force, its
windows weighted by the phase spread at the start: author/fit/population.py) from the same start over the same
unbounded variables (every value stays inside its range through the transform, so both have the same bounds):

- `ours`: `run_fit(method="population")`, as `shiftfeel fit TRACE.csv --start P --free ...` runs it (its
  default global stage, the screened basins, unless `--search single|multistart`: each run the seeded search,
  then the smoothed Levenberg-Marquardt in two stages, the second weighted again where the first ended);
- `scipy`: `least_squares(method="trf", jac="2-point")` (its default finite-difference step, its default
  tolerances, at most `--max-nfev` evaluations), each evaluation one simulation of every phase.

A case succeeds when every free value is within 2 % of the truth. Printed: per optimiser `success_rate`,
`median_s` and `median_sims` over its successes (wall time with compilation excluded: both functions are warm
before the first case), plus `ratio` (scipy's median time over ours, over the cases both solved, or over all
cases when none), the CPU model and each case's row.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import numpy as np


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def run(cases: int, seed: int, max_nfev: int, search: str | None = None) -> dict[str, object]:
    """Every case's row (printed as it is done) and the summary of both optimisers over them."""
    from author.fit.recovery import LIBRARY_PHYSICAL, draw_cases

    per_profile = -(-cases // len(LIBRARY_PHYSICAL))
    drawn = [draw_cases(p, per_profile, seed) for p in LIBRARY_PHYSICAL]
    chosen = [drawn[i % len(drawn)][i // len(drawn)] for i in range(cases)]
    rows = []
    for case in chosen:
        rows.append(_case_row(case, max_nfev, search))
        print(json.dumps(rows[-1]), flush=True)

    def side(name: str) -> dict[str, object]:
        wins = [r[name] for r in rows if r[name]["success"]]
        return {
            "success_rate": len(wins) / len(rows),
            "median_s": statistics.median(w["seconds"] for w in wins) if wins else None,
            "median_sims": statistics.median(w["sims"] for w in wins) if wins else None,
        }

    both = [r for r in rows if r["ours"]["success"] and r["scipy"]["success"]] or rows
    ratio = statistics.median(r["scipy"]["seconds"] for r in both) / statistics.median(
        r["ours"]["seconds"] for r in both
    )
    return {
        "cases": len(rows),
        "seed": seed,
        "cpu_model": _cpu_model(),
        "search": rows[0]["ours"]["search"] if rows else search,
        "ours": side("ours"),
        "scipy": side("scipy"),
        "ratio": ratio,
        "ratio_over": "cases both solved" if both is not rows else "all cases",
        "rows": rows,
    }


def _case_row(case, max_nfev: int, search: str | None = None) -> dict[str, object]:
    """One recovery case fitted by both optimisers from the same start: their success, time, simulations, errors."""
    from scipy.optimize import least_squares

    from author.fit import build_problem
    from author.fit.fitting import run_fit
    from author.fit.population import spread_reference, spread_weighted
    from author.fit.recovery import PHASES, POPULATION_TERMS, TOLERANCE, case_trace
    from author.fit.targets import Target
    from author.fit.transforms import resolve_free
    from physics.phases import phase_grid
    from profiles import resolve_profile

    cols, truth = case_trace(case)
    start = resolve_profile(case.profile)
    problem = build_problem(
        start,
        [Target(case.label, trace=cols)],
        resolve_free("physical", case.names),
        phases=phase_grid(PHASES),
        phase_mean=True,
        terms=POPULATION_TERMS,
    )
    z0 = problem.transform.to_z(start.all_values())
    weighted = spread_weighted(problem, z0, spread_reference(problem))
    weighted.residuals(z0)  # compile scipy's single evaluation before timing
    t0 = time.perf_counter()
    ours = run_fit(problem, stages=[problem], max_iterations=20, progress=False, method="population", search=search)
    ours_s = time.perf_counter() - t0
    ours_err = {n: float(ours.fitted_values[n]) / truth[n] - 1.0 for n in case.names}

    evaluations = 0

    def fun(z):
        nonlocal evaluations
        evaluations += 1
        return weighted.residuals(z)

    t0 = time.perf_counter()
    sp = least_squares(fun, z0, method="trf", jac="2-point", max_nfev=max_nfev)
    sp_s = time.perf_counter() - t0
    sp_values = problem.values(sp.x)
    sp_err = {n: float(sp_values[n]) / truth[n] - 1.0 for n in case.names}
    return {
        "case": case.label,
        "maneuver": case.maneuver,
        "free": case.names,
        "ours": {
            "success": all(abs(e) <= TOLERANCE for e in ours_err.values()),
            "seconds": ours_s,
            "sims": ours.simulations,
            "search": ours.search,
            "runs": ours.runs,
            "errors": ours_err,
            "loss": ours.lm.loss,
        },
        "scipy": {
            "success": all(abs(e) <= TOLERANCE for e in sp_err.values()),
            "seconds": sp_s,
            "sims": evaluations * problem.shifts_per_evaluation,
            "errors": sp_err,
            "loss": 2.0 * float(sp.cost),
            "status": sp.message,
        },
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--cases", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--max-nfev", type=int, default=200)
    ap.add_argument(
        "--search", choices=("basins", "single", "multistart"), help="our global stage (default: the fit's)"
    )
    args = ap.parse_args()
    import physics.jaxconfig  # noqa: F401  (float64 before any JAX computation)

    np.set_printoptions(precision=4)
    print(json.dumps(run(args.cases, args.seed, args.max_nfev, args.search)))


if __name__ == "__main__":
    main()
