"""Benchmark: the fit with JAX forward-mode Jacobians against scipy.optimize.least_squares with finite differences.

Both minimise the same residual vector (author.fit.loss, the same jitted simulation, the same unbounded
variables) from the same start, in the same process, compilation excluded (both functions are warmed up first).
The problem: recover `fwd-midsize` (blocker ring damped, see tests/test_fit.py) from a start with every free
value moved by +-5 % (`PERTURBATION`), over the first 0.46 s of the 1-2 shift (before the dog teeth engage),
force over time only. The synchronizer releases at 0.461 s, so `sync.cone_mu` (sync time) and `sync.dog_travel`
act on this loss barely and, where they move the release into the horizon, with kinks: both optimisers slow
down on a plateau of about 1e-3 N^2 (from about 10; the truth is at 0, and LM with isotropic damping goes on
to 3e-6 in 60 steps). Longer horizons (0.5 s, 0.7 s: release and dog engagement) make the loss rugged along
every parameter. From +-15 % the loss has local minima and which optimiser ends where is a matter of path, not
of speed (measured: either side can end several times lower), so the comparison would not time the same thing.

- `default_set`: the default free set of a physical profile (author/fit/transforms.py DEFAULT_FREE);
- `curve_set`: the default set plus the knots of the inner and outer detent curves (26 more values).

Each prints `{jax_s, scipy_s, jax_sims, scipy_sims, ratio, final_loss}`: both optimisers run until their own
stopping rule (LM: author/fit/optimizer.py; scipy: its default `ftol`, `xtol`, `gtol` of 1e-8) or
`--max-iterations` tried steps (scipy's `max_nfev` counts one evaluation per tried step, its finite differences
not included; uncapped, scipy crawled 1497 Jacobians at the curve set's floor), then
`final_loss` = the larger of their two final losses (the loss both reached), and each one's wall time and
simulated shifts until its loss first fell to `final_loss`; `ratio` = scipy_s / jax_s. A JAX simulation carries
tangents of the Jacobian along: one forward pass per tangent group, the groups run at the same time, one per
CPU (author/fit/jacobian.py; `tangent_groups` in the output); scipy simulates once per finite-difference
column. Added keys: each side's own final loss, stop reason and iteration count, and the warm time of one
residual and of one Jacobian (`residual_ms`, `jacobian_ms`, best of 5). Timing ratios, not absolute numbers,
are the point on a shared machine: both optimisers run `--repeats` times (3), alternately, and each side's
times are its fastest repeat's (every repeat takes the same path, so only the machine's load differs).

`final_loss` is the side with the higher final loss's own last improvement, so that side is timed to the end
of its run, its slow last steps on the plateau (or its cap) included, and the other side only to where it
passed that loss: the ratio swings with which side ends higher. `ratio_within_1pct` and `ratio_within_10pct`
time both sides to 1.01 and 1.1 times `final_loss` instead (loss both reach before their tails).
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np

PERTURBATION = 0.05


class _Log:
    """The wall time, simulated shifts so far and loss of every evaluation since `start`."""

    def __init__(self, shifts: int):
        self.shifts = shifts
        self.t0 = time.perf_counter()
        self.records: list[tuple[float, int, float]] = []

    def note(self, r: np.ndarray, passes: int = 1) -> None:
        sims = (self.records[-1][1] if self.records else 0) + self.shifts * passes
        self.records.append((time.perf_counter() - self.t0, sims, float(r @ r)))

    def reached(self, loss: float) -> tuple[float, int]:
        """(seconds, simulations) at the first evaluation whose loss is at most `loss`."""
        return next((t, n) for t, n, value in self.records if value <= loss)


def _best_ms(f, repeats: int = 5) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def run_case(free_names: list[str], max_iterations: int, repeats: int = 3) -> dict[str, object]:
    from scipy.optimize import least_squares

    from author.fit.jacobian import tangent_groups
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
        signs = np.where((np.arange(v.size) + k) % 2 == 0, 1.0 + PERTURBATION, 1.0 - PERTURBATION).reshape(v.shape)
        moved = np.clip(v * signs, p.spec.lower, p.spec.upper)
        updates[p.name] = moved.tolist() if p.shape else float(moved)
    start = truth.with_values(updates)
    problem = build_problem(start, [Target("truth", profile=truth)], free, duration_s=0.46, terms={"time": 1.0})
    z0 = problem.transform.to_z(start.all_values())
    shifts = problem.shifts_per_evaluation
    groups = tangent_groups(z0.size)
    problem.residuals(z0)
    problem.residuals_and_jacobian(z0)  # compile both before timing
    initial = float((lambda r: r @ r)(problem.residuals(z0)))

    residual_ms = _best_ms(lambda: problem.residuals(z0))
    jacobian_ms = _best_ms(lambda: problem.residuals_and_jacobian(z0))

    jax_logs: list[_Log] = []
    sp_logs: list[_Log] = []

    def logged_residuals(log: _Log):
        def res(z):
            r = problem.residuals(z)
            log.note(r)
            return r

        return res

    for _ in range(repeats):  # alternately, so that both sides see the same spells of load on a shared machine
        jax_log = _Log(shifts)
        jax_logs.append(jax_log)

        def both(z, log=jax_log):
            r, jac = problem.residuals_and_jacobian(z)
            log.note(r, passes=groups)
            return r, jac

        jax_log.t0 = time.perf_counter()
        lm = levenberg_marquardt(logged_residuals(jax_log), both, z0, max_iterations=max_iterations)

        sp_log = _Log(shifts)
        sp_logs.append(sp_log)
        sp_log.t0 = time.perf_counter()
        sp = least_squares(logged_residuals(sp_log), z0, method="trf", jac="2-point", max_nfev=max_iterations)
    final = max(lm.loss, 2.0 * sp.cost)

    def best(logs: list[_Log], loss: float) -> tuple[float, int]:
        """The fastest repeat's (seconds, simulations) to `loss` (every repeat takes the same path)."""
        return min(log.reached(loss) for log in logs)

    jax_s, jax_sims = best(jax_logs, final)
    scipy_s, scipy_sims = best(sp_logs, final)

    def ratio_within(share: float) -> float:
        return best(sp_logs, final * (1.0 + share))[0] / best(jax_logs, final * (1.0 + share))[0]

    return {
        "free_values": int(z0.size),
        "tangent_groups": groups,
        "jax_s": jax_s,
        "scipy_s": scipy_s,
        "jax_sims": int(jax_sims),
        "scipy_sims": int(scipy_sims),
        "ratio": scipy_s / jax_s,
        "ratio_within_1pct": ratio_within(0.01),
        "ratio_within_10pct": ratio_within(0.1),
        "sims_ratio": scipy_sims / jax_sims,
        "final_loss": final,
        "initial_loss": initial,
        "jax_final_loss": lm.loss,
        "jax_iterations": lm.iterations,
        "jax_stop": lm.stop_reason,
        "scipy_final_loss": 2.0 * sp.cost,
        "scipy_iterations": int(sp.njev),
        "scipy_stop": sp.message,
        "residual_ms": residual_ms,
        "jacobian_ms": jacobian_ms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--max-iterations", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    import jax

    jax.config.update("jax_enable_x64", True)
    from author.fit.transforms import DEFAULT_FREE

    default = list(DEFAULT_FREE["physical"])
    curve = default + ["inner.detent_force", "linkage.outer_detent_force"]
    print(
        json.dumps(
            {
                "default_set": run_case(default, args.max_iterations, args.repeats),
                "curve_set": run_case(curve, args.max_iterations, args.repeats),
            }
        )
    )


if __name__ == "__main__":
    main()
