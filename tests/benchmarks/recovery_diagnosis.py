"""Diagnosis of the recovery battery: why each case is or is not recovered (author/fit/recovery.py).

For the first `--cases` cases of each `--profiles` profile (every one counted), one JSON line each: the
per-parameter error, the stop reason, simulations, seconds, and the loss at the start, the truth and the fitted
point on the fit's own objective (the phases' mean force, spread-weighted), the same unweighted, and the single
tooth phase the target was simulated at (`recovery.diagnose_case`); `--phases N` puts N tooth phases in the fit's
mean instead of `recovery.PHASES`. A case whose loss at the truth is above its
fitted loss on the fit's objective fails by the objective (its minimum is not the truth); one whose fitted loss
is above the truth's fails by the search. `--noisy`: the battery's noisy cases instead (`recovery.noisy_cases`,
1 % force noise), each line with the reported standard errors, which free values' intervals cover the truth or
are withheld (and why), the residual RMS against the trace's estimated noise and the noise added, and where the
interval errors come from (`recovery.interval_diagnosis`). `--out FILE` appends the lines to FILE as well.
"""

from __future__ import annotations

import argparse
import json
import os
import sys


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--profiles", default="fwd-midsize,rwd-sports")
    ap.add_argument("--cases", type=int, default=8)
    ap.add_argument("--first", type=int, default=0, help="skip this many cases of each profile")
    ap.add_argument(
        "--only", default=None, help="comma-separated case labels (profile#index) to run alone, in this order"
    )
    ap.add_argument(
        "--search",
        default="basins",
        choices=("basins", "single", "multistart", "cma"),
        help="the global stage (default basins, the population fit's; single: one run, seeded populations first)",
    )
    ap.add_argument("--seed", type=int, default=0, help="the global stage's own seed (basins: the screen's)")
    ap.add_argument("--noisy", action="store_true", help="the battery's noisy cases (1 %% force noise)")
    ap.add_argument(
        "--segment", type=int, default=0, help="points of the objective's profile from the fitted point to the truth"
    )
    ap.add_argument(
        "--phases", type=int, default=None, help="tooth phases in the fit's mean (default recovery.PHASES, 8)"
    )
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)

    from author.fit.recovery import NOISY_SEED, PHASES, diagnose_case, draw_cases, noisy_cases

    phases = PHASES if args.phases is None else args.phases
    if phases < 1:
        print(f"error: --phases must be at least 1 (got {phases})", file=sys.stderr)
        return 2

    def drawn(profile: str, count: int):
        if args.noisy:
            return noisy_cases(profile)[:count]
        return draw_cases(profile, count)

    if args.only:  # the named cases, in the order named
        labels = [(p, int(i)) for p, i in (label.split("#") for label in args.only.split(","))]
        cases = [drawn(p, i + 1)[i] for p, i in labels]
    else:
        cases = [c for p in args.profiles.split(",") for c in drawn(p, args.cases)[args.first :]]
    for case in cases:
        r, losses = diagnose_case(
            case, phases=phases, search=args.search, search_seed=args.seed, segment_points=args.segment
        )
        row = {
            "case": case.label,
            "maneuver": case.maneuver,
            "recovered": r.recovered,
            "errors": r.errors,
            "stop_reason": r.stop_reason,
            "simulations": r.simulations,
            "seconds": round(r.seconds, 1),
            "losses": losses,
            "search": args.search,
            "seed": args.seed,
            "phases": phases,
            "runs": r.runs,
            "noisy": args.noisy,
            "case_seed": NOISY_SEED if args.noisy else 0,
            "stderr": r.stderr,
            "covered": r.covered,
            "withheld": r.withheld,
            "rms_N": r.rms_N,
            "floor_N": r.floor_N,
            "noise_N": r.noise_N,
            "loss": r.loss,
            "warnings": r.warnings,
            "load": os.getloadavg()[0],
        }
        line = json.dumps(row)
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as f:
                f.write(line + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
