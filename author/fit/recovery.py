"""Seeded recovery problems: a library profile with some parameters changed, its simulated trace as the target.

The acceptance battery (tests/test_fit.py) and the fit benchmark (tests/benchmarks/fit.py) draw their cases
here, so that both count the same problems. A case changes 2-5 parameters of `RECOVERY_PARAMS` (the ones a
knob force shows: friction, stiffness, play, efficiency, ratio, masses, drag, where the blocker and the dog
teeth stand) by 10-40 % each, up or down, simulates the changed profile under the robot or the force
manoeuvre (alternately), adds force noise if asked, and fits the unchanged library profile to the trace.

Left out of one case together: `sync.cone_mu` and `gearbox.drag_torque`. In a shift whose knob follows the
recorded motion both act only through the time the ring takes to synchronize (cone torque plus drag against
the inertia), so one trace pins down one combination of them: a fit of both reports them correlated
(measured: |r| > 0.99) rather than recovering each.
"""

from __future__ import annotations

import math
import time
import zlib
from dataclasses import dataclass, field

import numpy as np

LIBRARY_PHYSICAL = ("fwd-midsize", "rwd-sports", "truck-heavy", "worn-synchro", "cable-shifter")
RECOVERY_PARAMS = (
    "sync.cone_mu",
    "linkage.stiffness",
    "linkage.backlash",
    "linkage.efficiency",
    "linkage.ratio",
    "linkage.outer_mass",
    "gearbox.drag_torque",
    "sync.blocker_travel",
)
EXCLUSIVE = (frozenset({"sync.cone_mu", "gearbox.drag_torque"}),)
NOISY_CASES = 2  # per profile, the battery's noisy cases: drawn with NOISY_SEED, NOISY_REL force noise
NOISY_SEED = 1
NOISY_REL = 0.01
TOLERANCE = 0.02  # a case is recovered when every free value is within this share of the truth
DURATION_S = 0.6
PHASES = 8
# The population fit's loss: the force over time alone, the loss the recovery battery measures (why not its
# running integral as well: docs/decisions.md, "Fitting and studies").
POPULATION_TERMS = {"time": 1.0}


@dataclass(frozen=True)
class Case:
    """One recovery problem: `factors` (name -> true value over the library value)."""

    profile: str
    index: int
    maneuver: str
    factors: tuple[tuple[str, float], ...]
    noise_rel: float = 0.0  # force noise (standard deviation) as a share of the trace's largest force
    seed: int = 0

    @property
    def names(self) -> list[str]:
        return [n for n, _ in self.factors]

    @property
    def label(self) -> str:
        return f"{self.profile}#{self.index}"


@dataclass
class CaseResult:
    case: Case
    truth: dict[str, float]
    fitted: dict[str, float]
    stderr: dict[str, float]
    errors: dict[str, float] = field(default_factory=dict)  # relative error per free value
    recovered: bool = False
    covered: dict[str, bool] = field(default_factory=dict)  # a shown, finite 95 % interval contains the truth
    withheld: dict[str, str] = field(default_factory=dict)  # free value -> why the report shows no interval
    stop_reason: str = ""
    simulations: int = 0
    seconds: float = 0.0
    loss: float = math.nan
    warnings: list[str] = field(default_factory=list)
    # `search` "multistart" or "basins": each run's loss on its own objective and errors, the library start's run first
    runs: list[dict] = field(default_factory=list)
    rms_N: float = math.nan  # the fit's weighted RMS force error (N), as `analysis.analyse` compares it
    floor_N: float | None = None  # the trace's own noise as the report estimates it (N)
    noise_N: float = math.nan  # the noise the covariance assumes (N, from the residuals)


def noisy_cases(profile: str) -> list[Case]:
    """The battery's noisy cases of `profile`: `NOISY_CASES` drawn with `NOISY_SEED` and `NOISY_REL` noise."""
    return draw_cases(profile, NOISY_CASES, seed=NOISY_SEED, noise_rel=NOISY_REL)


def _valid_geometry(values: dict[str, float]) -> bool:
    return values["sync.blocker_travel"] < values["sync.dog_travel"] < values["sync.engaged_travel"]


def draw_cases(profile: str, count: int, seed: int = 0, noise_rel: float = 0.0) -> list[Case]:
    """`count` cases of `profile`, seeded by (seed, profile): 2-5 free parameters, factors 1 +- U(0.1, 0.4),
    inside each range and the synchronizer's order of travels (a draw outside is drawn again)."""
    from physics import MODEL_PARAMS
    from profiles import resolve_profile

    specs = MODEL_PARAMS["physical"]
    base = resolve_profile(profile).all_values()
    rng = np.random.default_rng([seed, zlib.crc32(profile.encode())])
    out = []
    for i in range(count):
        while True:
            k = int(rng.integers(2, 6))
            names = [str(n) for n in rng.permutation(RECOVERY_PARAMS)[:k]]
            if any(pair <= set(names) for pair in EXCLUSIVE):
                continue
            factors = [(n, float(1.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.1, 0.4))) for n in names]
            values = {n: float(np.asarray(base[n])) for n in ("sync.blocker_travel", "sync.dog_travel")}
            values["sync.engaged_travel"] = float(np.asarray(base["sync.engaged_travel"]))
            inside = True
            for n, f in factors:
                v = float(np.asarray(base[n])) * f
                inside &= specs[n].lower < v < specs[n].upper
                if n in values:
                    values[n] = v
            if inside and _valid_geometry(values):
                break
        maneuver = "robot" if i % 2 == 0 else "force"
        out.append(Case(profile, i, maneuver, tuple(factors), noise_rel, seed))
    return out


def case_trace(case: Case, duration_s: float = DURATION_S) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """(trace columns `time_s, knob_position_m, knob_force_N`, true values) of a case: the changed profile
    simulated under its manoeuvre, with `noise_rel` force noise (seeded by the case)."""
    from physics.simulate import default_maneuver, sim_input, simulate
    from profiles import resolve_profile

    start = resolve_profile(case.profile)
    truth = {n: float(np.asarray(start.all_values()[n])) * f for n, f in case.factors}
    profile = start.with_values(truth)
    sim = sim_input(profile)
    trace = simulate(sim, default_maneuver(sim, case.maneuver), duration_s)
    c = trace.columns
    force = np.array(c["knob_force_N"], np.float64)
    if case.noise_rel > 0:
        rng = np.random.default_rng([case.seed, case.index, zlib.crc32(case.profile.encode()), 1])
        force = force + case.noise_rel * float(np.max(np.abs(force))) * rng.standard_normal(force.size)
    cols = {
        "time_s": np.asarray(c["time_s"]),
        "knob_position_m": np.asarray(c["knob_position_m"]),
        "knob_force_N": force,
    }
    return cols, truth


def case_problem(case: Case, cols: dict[str, np.ndarray], start, phases: np.ndarray | None, phase_mean: bool):
    """The fit problem of a case: the start profile against the case's trace, over `phases` (None: the
    profile's own tooth phase), the phases' mean force against the trace or each phase against it."""
    from .problem import build_problem
    from .targets import Target
    from .transforms import resolve_free

    free = resolve_free("physical", case.names)
    return build_problem(
        start, [Target(case.label, trace=cols)], free, phases=phases, phase_mean=phase_mean, terms=POPULATION_TERMS
    )


def _run_case(
    case: Case,
    duration_s: float,
    phases: int,
    max_iterations: int,
    z_jitter: float,
    trace,
    search: str | None = None,
    search_seed: int = 0,
):
    """`(fit result, true values, trace columns, seconds)` of a case fitted as `fit_case` says."""
    from physics.phases import phase_grid
    from profiles import resolve_profile

    from .fitting import run_fit

    cols, truth = case_trace(case, duration_s)
    if trace is not None:
        cols = trace
    start = resolve_profile(case.profile)
    if z_jitter:
        start = start.with_values({n: float(np.asarray(start.all_values()[n])) * (1.0 + z_jitter) for n in case.names})
    problem = case_problem(case, cols, start, phase_grid(phases), True)
    t0 = time.perf_counter()
    result = run_fit(
        problem,
        stages=[problem],
        max_iterations=max_iterations,
        progress=False,
        method="population",
        search=search,
        search_seed=search_seed,
    )
    return result, truth, cols, time.perf_counter() - t0


def fit_case(
    case: Case,
    *,
    duration_s: float = DURATION_S,
    phases: int = PHASES,
    max_iterations: int = 20,
    z_jitter: float = 0.0,
    trace: dict[str, np.ndarray] | None = None,
    search: str | None = None,
) -> CaseResult:
    """Fit the unchanged library profile to the case's trace with the population fit (`population`), as
    `shiftfeel fit TRACE.csv --start PROFILE --free ...` does (its global stage the default, the basins, unless
    `search`, `run_fit`'s, says otherwise). `z_jitter`: relative change of the start values (a robustness check:
    the result must not depend on the last bits)."""
    result, truth, _, seconds = _run_case(case, duration_s, phases, max_iterations, z_jitter, trace, search)
    return _case_result(case, result, truth, seconds)


def _case_result(case: Case, result, truth: dict[str, float], seconds: float) -> CaseResult:
    from .analysis import analyse

    analysis = analyse(result)
    fitted = {n: float(result.fitted_values[n]) for n in case.names}
    stderr = {p.name: float(p.stderr) for p in analysis.params}
    errors = {n: fitted[n] / truth[n] - 1.0 for n in case.names}
    # A withheld interval (NaN: far above the noise, or meaningless) or an unidentified value's infinite one does
    # not contain the truth as a reported interval: it counts as not covered.
    covered = {n: bool(math.isfinite(stderr[n]) and abs(fitted[n] - truth[n]) <= 1.96 * stderr[n]) for n in case.names}
    withheld = {n: analysis.withheld.get(n, "unidentified") for n in case.names if not math.isfinite(stderr[n])}
    return CaseResult(
        case,
        truth,
        fitted,
        stderr,
        errors,
        recovered=all(abs(e) <= TOLERANCE for e in errors.values()),
        covered=covered,
        withheld=withheld,
        stop_reason=result.lm.stop_reason,
        simulations=result.simulations,
        seconds=seconds,
        loss=result.lm.loss,
        warnings=list(analysis.warnings),
        runs=[
            {"loss": loss, "errors": {n: float(result.problem.values(z)[n]) / truth[n] - 1.0 for n in case.names}}
            for z, loss in result.lm.run_ends
        ],
        rms_N=analysis.rms_N,
        floor_N=analysis.floor_N,
        noise_N=analysis.noise_N,
    )


def diagnose_case(
    case: Case,
    *,
    duration_s: float = DURATION_S,
    phases: int = PHASES,
    max_iterations: int = 20,
    search: str | None = None,
    search_seed: int = 0,
    segment_points: int = 0,
):
    """Why a case is or is not recovered: `(CaseResult, losses)`, `losses` the loss (N^2) at the start, at the
    truth and at the fitted point on three objectives: `objective` (the one the fit ended on: the phases' mean
    force, its windows weighted by the phase spread), `phase_mean` (the same unweighted) and `single` (the
    force of the profile's own tooth phase, as the target was simulated, against the trace). With
    `segment_points` K > 1, `losses["segment"]` is the objective's loss (K,) on the straight segment in z from
    the fitted point (first) to the truth (last), one population: smooth, rough or a barrier on the way down."""
    from profiles import resolve_profile

    from .population import population_residuals

    result, truth, cols, seconds = _run_case(case, duration_s, phases, max_iterations, 0.0, None, search, search_seed)
    start = resolve_profile(case.profile)
    tr = result.problem.transform
    z_truth = tr.to_z(start.with_values(truth).all_values())
    points = np.stack([result.z0, z_truth, result.lm.z])
    single = case_problem(case, cols, start, None, False)
    losses = {}
    for name, p in (("objective", result.problem), ("phase_mean", _unweighted(result.problem)), ("single", single)):
        rs = population_residuals(p, points)
        losses[name] = dict(zip(("start", "truth", "fitted"), np.einsum("ij,ij->i", rs, rs).tolist(), strict=True))
    if case.noise_rel > 0:
        losses["intervals"] = interval_diagnosis(case, result, truth, cols)
    if segment_points > 1:
        t = np.linspace(0.0, 1.0, segment_points)[:, None]
        rs = population_residuals(result.problem, result.lm.z[None, :] + t * (z_truth - result.lm.z)[None, :])
        losses["segment"] = np.einsum("ij,ij->i", rs, rs).tolist()
        from .population import difference_steps

        h = difference_steps(result.problem, result.lm.z)
        losses["truth_in_steps"] = ((z_truth - result.lm.z) / h).tolist()  # per free value, in difference steps
    return _case_result(case, result, truth, seconds), losses


def interval_diagnosis(case: Case, result, truth: dict[str, float], cols: dict[str, np.ndarray]) -> dict:
    """Where a noisy case's interval errors come from, linearised at the fitted point (`P`, the fitted values'
    change per residual of `analysis.estimator_covariance`): the final objective's residuals at the truth `r*`
    split into the added noise's part (the trace's noise, windowed as the target is) and the rest (the phases'
    mean against the one tooth phase the target was simulated at: the misfit), and per free value the error
    each part predicts (`-P r`, relative to the truth) beside the fit's own, with the standard errors
    (relative): `se` as reported (`analysis.covariance`: its noise term `se_noise` and phase term `se_phase`),
    `se_added` (the noise term at the added noise's own level) and `se_unweighted` (the noise term alone with the
    noise taken from the unweighted force errors, `sum (r / c)^2 / (m - n)`, as before the phase term)."""
    from profiles import resolve_profile

    from .analysis import covariance, gauss_newton_step, phase_draws
    from .population import population_residuals
    from .sampling import window_mean

    problem = result.problem
    tr = problem.transform
    setup, tl = problem.setups[0], problem.layout.targets[0]
    clean, _ = case_trace(Case(case.profile, case.index, case.maneuver, case.factors, 0.0, case.seed))
    t_model = setup.sim.dt * np.arange(setup.n_steps)
    added = window_mean(np.interp(t_model, cols["time_s"], cols["knob_force_N"] - clean["knob_force_N"]), tl.stride)
    c = problem.residual_weights()
    t = int(np.asarray(problem.data["targets"][0]["time_wv"]).size)
    r_noise = np.zeros_like(c)
    r_noise[:t] = -c[:t] * added[:t]
    z_truth = tr.to_z(resolve_profile(case.profile).with_values(truth).all_values())
    r_truth = population_residuals(problem, z_truth[None, :])[0]
    r_misfit = r_truth - r_noise
    jac = result.jacobian / tr.dtheta_dz(result.lm.z)[None, :]
    proj = np.linalg.pinv(jac)
    theta = tr.flatten(result.fitted_values)
    labels = tr.labels()
    cov, noise, _, cov_phase = covariance(result)
    sigma = float(np.std(added[:t]))
    used = c > 0
    unweighted = math.sqrt(
        float(np.sum((result.residuals[used] / c[used]) ** 2)) / max(int(used.sum()) - theta.size, 1)
    )
    draws = phase_draws(result)
    step = gauss_newton_step(result)
    out = {
        "added_noise_N": sigma,
        "residual_noise_N": noise,
        "unweighted_noise_N": unweighted,
        "misfit_rms_N": float(np.sqrt(np.sum(r_misfit**2) / np.sum(c**2))),
        "phase_misfit_expected": float(np.sum(draws**2) / draws.shape[0]) if draws is not None else 0.0,
        "loss_truth": float(r_truth @ r_truth),
        "loss_truth_noise": float(r_noise @ r_noise),
        "loss_truth_misfit": float(r_misfit @ r_misfit),
        "params": {},
    }
    for n in case.names:
        i, true = labels.index(n), truth[n]
        unit = math.sqrt(max(float(cov[i, i]), 0.0))
        out["params"][n] = {
            "error": float(theta[i] / true - 1.0),
            "predicted": float(-(proj[i] @ r_truth) / true),
            "from_noise": float(-(proj[i] @ r_noise) / true),
            "from_misfit": float(-(proj[i] @ r_misfit) / true),
            "se": float(math.sqrt(noise**2 * unit**2 + max(float(cov_phase[i, i]), 0.0)) / true),
            "se_noise": float(noise * unit / true),
            "se_phase": float(math.sqrt(max(float(cov_phase[i, i]), 0.0)) / true),
            "se_added": float(sigma * unit / true),
            "gn_step": float(step[i] / true),
            "se_unweighted": float(unweighted * unit / true),
        }
    return out


def _unweighted(problem):
    """The problem with every time window's phase-spread weight back at 1."""
    import dataclasses

    import jax.numpy as jnp

    targets = tuple({**td, "time_wv": jnp.ones_like(td["time_wv"])} for td in problem.data["targets"])
    return dataclasses.replace(problem, data={**problem.data, "targets": targets})


def table(results: list[CaseResult]) -> str:
    """The battery's table: case, manoeuvre, parameters with their error, recovered, simulations, seconds."""
    lines = [f"{'case':<16} {'manoeuvre':<6} {'recovered':<9} {'sims':>5} {'s':>6}  errors (fitted/true - 1)"]
    for r in results:
        errs = ", ".join(
            f"{n} {100 * e:+.2f} %" + ("" if not r.case.noise_rel else (" in" if r.covered[n] else " OUT"))
            for n, e in r.errors.items()
        )
        lines.append(
            f"{r.case.label:<16} {r.case.maneuver:<6} {'yes' if r.recovered else 'NO':<9} {r.simulations:>5} "
            f"{r.seconds:>6.2f}  {errs}"
        )
    return "\n".join(lines)
