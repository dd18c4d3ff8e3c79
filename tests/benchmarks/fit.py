"""Benchmark: the fit with JAX forward-mode Jacobians against scipy.optimize.least_squares with finite differences.

Both minimise the same residual vector (author.fit.loss, the same jitted simulation, the same unbounded
variables) from the same start, in the same process, compilation excluded (both functions are warmed up first).
The problem: recover `fwd-midsize` (blocker ring damped, see tests/test_fit.py) from a start with every free
value moved by +-15 %, over the first 0.46 s of the 1-2 shift (before the dog teeth engage).

- `default_set`: the default free set of a physical profile (author/fit/transforms.py DEFAULT_FREE);
- `curve_set`: the default set plus the knots of the inner and outer detent curves (26 more values).

Each prints `{jax_s, scipy_s, jax_sims, scipy_sims, ratio, final_loss}`: wall time and simulated shifts until
the loss first reaches `final_loss` = the larger of the JAX fit's final loss and 1e-8 of the initial loss (so
both are timed to the same loss), and `ratio` = scipy_s / jax_s. A JAX simulation carries the Jacobian's
tangents along (one forward pass per Jacobian); scipy simulates once per finite-difference column.
`scipy_reached` is false when scipy stopped before that loss (its time is then its whole run).
Timing ratios, not absolute numbers, are the point on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np


class _Reached(Exception):
    pass


class _Clock:
    """Counts evaluations and notes the time and count when the loss first reaches a target."""

    def __init__(self, target: float | None = None):
        self.target = target
        self.t0 = time.perf_counter()
        self.sims = 0
        self.hit: tuple[float, int] | None = None

    def note(self, r: np.ndarray, sims: int) -> None:
        """One evaluation of `sims` simulated shifts with residuals r."""
        self.sims += sims
        loss = float(r @ r)
        if self.hit is None and self.target is not None and loss <= self.target:
            self.hit = (time.perf_counter() - self.t0, self.sims)


def run_case(free_names: list[str], max_iterations: int) -> dict[str, object]:
    from scipy.optimize import least_squares

    from author.fit.loss import build_problem
    from author.fit.optimizer import levenberg_marquardt
    from author.fit.targets import Target
    from author.fit.transforms import resolve_free
    from profiles import resolve_profile

    truth = resolve_profile("fwd-midsize").with_values({"sync.ring_damping": 0.05})
    free = resolve_free("physical", free_names)
    updates = {}
    for k, p in enumerate(free):
        v = np.asarray(truth.all_values()[p.name], np.float64)
        signs = np.where((np.arange(v.size) + k) % 2 == 0, 1.15, 0.85).reshape(v.shape)
        moved = np.clip(v * signs, p.spec.lower, p.spec.upper)
        updates[p.name] = moved.tolist() if p.shape else float(moved)
    start = truth.with_values(updates)
    problem = build_problem(start, [Target("truth", profile=truth)], free, duration_s=0.46, terms={"time": 1.0})
    z0 = problem.transform.to_z(start.all_values())
    shifts = problem.shifts_per_evaluation
    problem.residuals(z0)
    problem.residuals_and_jacobian(z0)  # compile both before timing
    initial = float((lambda r: r @ r)(problem.residuals(z0)))

    records: list[tuple[float, int, float]] = []  # (time, simulations so far, loss) per evaluation
    count = [0]

    def note(r):
        count[0] += shifts
        records.append((time.perf_counter() - t0, count[0], float(r @ r)))

    def res(z):
        r = problem.residuals(z)
        note(r)
        return r

    def both(z):
        r, jac = problem.residuals_and_jacobian(z)
        note(r)
        return r, jac

    t0 = time.perf_counter()
    lm = levenberg_marquardt(res, both, z0, max_iterations=max_iterations)
    target = max(lm.loss, 1e-8 * initial)
    jax_s, jax_sims = next((t, n) for t, n, loss in records if loss <= target)

    sp_clock = _Clock(target)

    def fun(z):
        r = problem.residuals(z)
        sp_clock.note(r, shifts)
        if sp_clock.hit is not None:
            raise _Reached
        return r

    sp_clock.t0 = time.perf_counter()
    reached = True
    try:
        least_squares(fun, z0, method="trf", jac="2-point", max_nfev=200 * (z0.size + 1))
        reached = False
    except _Reached:
        pass
    if sp_clock.hit is not None:
        scipy_s, scipy_sims = sp_clock.hit
    else:
        scipy_s, scipy_sims = time.perf_counter() - sp_clock.t0, sp_clock.sims
    return {
        "free_values": int(z0.size),
        "jax_s": jax_s,
        "scipy_s": scipy_s,
        "jax_sims": int(jax_sims),
        "scipy_sims": int(scipy_sims),
        "ratio": scipy_s / jax_s,
        "sims_ratio": scipy_sims / jax_sims,
        "final_loss": target,
        "initial_loss": initial,
        "jax_final_loss": lm.loss,
        "jax_iterations": lm.iterations,
        "jax_stop": lm.stop_reason,
        "scipy_reached": reached,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--max-iterations", type=int, default=60)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from author.fit.transforms import DEFAULT_FREE

    default = list(DEFAULT_FREE["physical"])
    curve = default + ["inner.detent_force", "linkage.outer_detent_force"]
    print(json.dumps({
        "default_set": run_case(default, args.max_iterations),
        "curve_set": run_case(curve, args.max_iterations),
    }))


if __name__ == "__main__":
    main()
