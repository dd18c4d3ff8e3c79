"""Benchmark: the fit's populations lane-last against the vmapped path, in the same process.

`author.fit.population.population_residuals` runs a population of B points x P tooth phases either as lane-last
programs (`LANE_LAST`, the default for the physical kind: 8 points x 8 phases a 64-lane program) or as `jax.vmap`
calls of `LANES` points. Printed as JSON:

- `populations`: for B in `--points` (the sizes a fit makes: 2n difference points, the 5 candidate steps, ...)
  on the first battery case of fwd-midsize (P = 8, the battery's), per path the median wall time of `--repeats`
  warm calls and their CPU time (`cpu_s`, both threads), `ratio` and `cpu_ratio` (vmapped over lane-last),
  shifts/s, and how far the two paths' residuals differ (`max_rel`: the largest difference over the largest
  residual) on the library profile as it is (chaotic: the two programs round differently and the ring's chatter
  grows that) and with the ring damped (`--damped`, not chaotic);
- `fits` (with `--fits N`): the first N cases of the recovery battery in its own order (each physical library
  profile's `BATTERY_CASES` in turn) fitted by `recovery.fit_case` with each path: recovered, seconds, CPU
  seconds (the fit's process time; a path's first fit includes its compiles), simulations, each fitted value's
  error against the truth, and `change` (lane-last fitted value over the vmapped one, minus 1).

Wall times depend on the machine's load (printed: `load` at the start and the end); the ratios are within one
process on the same load.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

BATTERY_CASES = 8  # cases per profile in the acceptance battery (tests/test_fit.py)


def _problem(damping: float | None):
    from author.fit.recovery import PHASES, case_problem, case_trace, draw_cases
    from physics.phases import phase_grid
    from profiles import resolve_profile

    case = draw_cases("fwd-midsize", 1)[0]
    start = resolve_profile(case.profile)
    if damping is not None:
        start = start.with_values({"sync.ring_damping": damping})
    cols, _ = case_trace(case)
    problem = case_problem(case, cols, start, phase_grid(PHASES), True)
    return problem, problem.transform.to_z(start.all_values())


def populations(points: list[int], repeats: int, damping: float) -> list[dict]:
    """Warm wall time of both paths per population size, and their residuals' difference."""
    from author.fit.population import population_residuals

    rows = []
    for label, damp in (("library", None), ("damped", damping)):
        problem, z0 = _problem(damp)
        rng = np.random.default_rng(0)
        for b in points:
            zs = z0[None, :] + 0.05 * rng.standard_normal((b, z0.size))
            row: dict[str, object] = {"profile": label, "points": b, "shifts": b * problem.shifts_per_evaluation}
            res = {}
            for name, lane_last in (("vmap", False), ("lane_last", True)):
                res[name] = population_residuals(problem, zs, lane_last=lane_last)  # compiles on first use
                ts, cpu = [], []
                for _ in range(repeats):
                    t0, c0 = time.perf_counter(), time.process_time()
                    population_residuals(problem, zs, lane_last=lane_last)
                    ts.append(time.perf_counter() - t0)
                    cpu.append(time.process_time() - c0)
                row[f"{name}_s"] = round(statistics.median(ts), 4)
                row[f"{name}_cpu_s"] = round(statistics.median(cpu), 4)
                row[f"{name}_shifts_per_s"] = round(b * problem.shifts_per_evaluation / statistics.median(ts), 1)
            row["ratio"] = round(row["vmap_s"] / row["lane_last_s"], 3)
            row["cpu_ratio"] = round(row["vmap_cpu_s"] / row["lane_last_cpu_s"], 3)
            d = np.abs(res["lane_last"] - res["vmap"])
            row["max_rel"] = float(d.max() / np.abs(res["vmap"]).max())
            losses = [np.einsum("ij,ij->i", r, r) for r in (res["vmap"], res["lane_last"])]
            row["loss_max_rel"] = float(np.max(np.abs(losses[1] / losses[0] - 1.0)))
            print(json.dumps(row), file=sys.stderr, flush=True)
            rows.append(row)
    return rows


def fits(count: int) -> list[dict]:
    """The first `count` battery cases fitted with each path."""
    from author.fit import population
    from author.fit.recovery import LIBRARY_PHYSICAL, draw_cases, fit_case

    cases = [c for p in LIBRARY_PHYSICAL for c in draw_cases(p, BATTERY_CASES)][:count]
    rows = []
    for case in cases:
        row: dict[str, object] = {"case": case.label, "maneuver": case.maneuver}
        fitted = {}
        for name, lane_last in (("vmap", False), ("lane_last", True)):
            population.LANE_LAST = lane_last
            c0 = time.process_time()
            try:
                r = fit_case(case)
            finally:
                population.LANE_LAST = True
            cpu = time.process_time() - c0
            fitted[name] = r.fitted
            row[name] = {
                "recovered": r.recovered,
                "seconds": round(r.seconds, 2),
                "cpu_s": round(cpu, 2),
                "simulations": r.simulations,
                "loss": r.loss,
                "errors": {n: round(e, 6) for n, e in r.errors.items()},
            }
        row["change"] = {n: fitted["lane_last"][n] / fitted["vmap"][n] - 1.0 for n in case.names}
        row["load"] = round(os.getloadavg()[0], 2)
        print(json.dumps(row), file=sys.stderr, flush=True)
        rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", default="8,10", help="population sizes B (points, each x 8 tooth phases)")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--damped", type=float, default=0.05, help="sync.ring_damping of the non-chaotic profile")
    ap.add_argument("--fits", type=int, default=0, help="battery cases fitted with both paths (0: none)")
    args = ap.parse_args(argv)
    out: dict[str, object] = {"load_start": round(os.getloadavg()[0], 2), "cpus": len(os.sched_getaffinity(0))}
    out["populations"] = populations([int(b) for b in args.points.split(",")], args.repeats, args.damped)
    if args.fits:
        rows = fits(args.fits)
        out["fits"] = rows
        for name in ("vmap", "lane_last"):
            out[f"{name}_recovered"] = sum(r[name]["recovered"] for r in rows)
            out[f"{name}_seconds"] = round(sum(r[name]["seconds"] for r in rows), 1)
            out[f"{name}_cpu_s"] = round(sum(r[name]["cpu_s"] for r in rows), 1)
            out[f"{name}_simulations"] = sum(r[name]["simulations"] for r in rows)
        out["fit_ratio"] = round(out["vmap_seconds"] / out["lane_last_seconds"], 3)
        out["fit_cpu_ratio"] = round(out["vmap_cpu_s"] / out["lane_last_cpu_s"], 3)
        out["max_abs_change"] = max(abs(v) for r in rows for v in r["change"].values())
    out["load_end"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
