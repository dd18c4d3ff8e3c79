"""What a fit found: standard errors, correlations, identifiability, features out of reach (`analyse`).

**Standard errors** come from the objective that was optimised, `sum r_i^2`, at its minimum
(`estimator_covariance`): with `J` the Jacobian of the residuals with respect to the values (chain rule through
the transform) and `c_i` each residual's weight (`FitProblem.residual_weights`, the phase-spread weights of a
population fit included), the residuals are `r_i = c_i e_i` for force errors `e_i`, and the fitted values move
by `P r`, `P = (J^T J)^-1 J^T`. Two sources of `e` are counted: white force noise of one variance `s^2` (the
sandwich `s^2 P diag(c^2) P^T`, exact for weighted least squares with mixed weights; `s^2` from the weighted
residuals), and, for a fit of the tooth phases' mean force to one trace, the misfit of the trace's own phase
against that mean: the trace is one draw of the phase, so its misfit's covariance is that of the simulated
phases about their mean at the fitted point, `P D^T D P^T / P_count`. It assumes independent noise; a measured
trace compared against each tooth phase in turn reuses its noise once per phase, which makes the errors
optimistic by up to the square root of the phase count.

**Identifiability** does not depend on the noise the fit happened to see: a parameter is flagged when, with
`IDENT_NOISE_N` of force noise (or the estimated noise if larger), its standard error would exceed `IDENT_REL`
of its value (of 1 % of its range for a value near 0), or when it lies in a direction of the Jacobian the
target does not see at all (singular value below `RANK_RCOND` of the largest, columns scaled). Pairs whose
correlation exceeds `CORRELATION_WARN` in magnitude are flagged: the target constrains their combination.

**Out of reach** (for profile targets): smooth metrics whose fitted value misses the target's by more than
`REACH_REL` (and two units of `terms.METRIC_UNITS`), shift phases (of the target's phase signal) whose RMS
force error stays above `REACH_PHASE_N` and `REACH_REL` of the target's RMS force there, and effects of a
behavioural target that the physical model has no counterpart for.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from physics import REGISTRY
from physics.smooth_metrics import SMOOTH_METRIC_KEYS

from .fitting import FitResult
from .terms import METRIC_UNITS
from .transforms import Transform

IDENT_NOISE_N = 0.1
IDENT_REL = 0.1
CORRELATION_WARN = 0.95
CHAOTIC_DERIVATIVE = 1.0e8  # |d residual / d z| beyond this: the trajectory's derivatives explode
RANK_RCOND = 1.0e-9
REACH_REL = 0.1
REACH_NOISE = 2.0  # a fit whose residual noise (beyond the phases' expected misfit) exceeds this many times the
# trace's own noise is no optimum
MIN_NOISE_N = 0.05  # N: the noise floor below which a noiseless trace counts as this noisy
MEANINGLESS_REL = 1.0  # a standard error above this share of its value is not an interval
REACH_PHASE_N = 2.0
PHASE_NAMES = {
    1: "leaving the old gear",
    2: "neutral and free travel",
    3: "pre-synchronization",
    4: "blocking",
    5: "ring turn-back",
    6: "free fly",
    7: "engagement",
    8: "final travel and in gear",
}
# Effects of the behavioural model with no counterpart in the physical one: (amplitude parameter, what it is,
# whether the shift shows it).
BEHAVIOURAL_ONLY = (
    ("engine.vibration_force", "engine-order vibration at the knob", lambda p: True),
    ("click.force", "the end-of-slot click (a decaying buzz at the end stop)", lambda p: True),
    ("latch.force", "the gate-entry latch notch", lambda p: True),
    ("grind.force", "the grind of a clashing shift", lambda p: float(p["sync.release_fraction"]) < 1.0),
)


@dataclass
class ParamReport:
    """One free parameter (a scalar, or a table with one entry per knot)."""

    name: str
    unit: str
    start: float | list[float]
    fitted: float | list[float]
    lower: float
    upper: float
    stderr: float | list[float]


@dataclass
class Analysis:
    """Everything `write_report` and `summary` print. Element arrays follow `labels` (tables one per knot)."""

    labels: list[str]
    params: list[ParamReport]
    stderr: np.ndarray
    correlation: np.ndarray
    noise_N: float
    warnings: list[str] = field(default_factory=list)
    unidentified: list[str] = field(default_factory=list)
    out_of_reach: list[str] = field(default_factory=list)
    metrics: list[dict[str, dict[str, float]]] = field(default_factory=list)  # per target: metric -> target/start/fit
    rms_N: float = math.nan  # the fit's weighted RMS force error (N)
    floor_N: float | None = None  # the trace targets' own noise (`target_noise_N`, N); None without a trace
    withheld: dict[str, str] = field(default_factory=dict)  # element label -> why its interval is not shown


def _nanmean(v) -> float:
    v = np.asarray(v, np.float64)
    return float(np.mean(v[np.isfinite(v)])) if np.any(np.isfinite(v)) else math.nan


def target_noise_N(problem) -> float | None:
    """The force noise of the trace targets' 1 ms window means (N), from their second differences (a robust
    spread: the median absolute value over 0.6745 sqrt(6)), the largest over the targets; None when no target
    is a trace (a simulated profile has no noise)."""
    out = None
    for k, setup in enumerate(problem.setups):
        if setup.target.is_profile or "time_target" not in problem.data["targets"][k]:
            continue
        f = np.asarray(problem.data["targets"][k]["time_target"])[0]
        if f.size < 5:
            continue
        d2 = f[2:] - 2.0 * f[1:-1] + f[:-2]
        sigma = float(np.median(np.abs(d2))) / (0.6745 * math.sqrt(6.0))
        out = sigma if out is None else max(out, sigma)
    return out


def covariance(result: FitResult) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """`(cov_unit (n, n), noise_N, weak (n,) bool, cov_phase (n, n))` at the fit's end (`estimator_covariance` on
    the final objective's Jacobian in the values' units and its weights, with `phase_draws`): the covariance is
    `noise_N^2 cov_unit + cov_phase`."""
    tr = result.problem.transform
    jac = result.jacobian / tr.dtheta_dz(result.lm.z)[None, :]
    c = result.problem.residual_weights()
    return estimator_covariance(jac, c, result.residuals, phase_draws(result))


def estimator_covariance(
    jac: np.ndarray, c: np.ndarray, r: np.ndarray, draws: np.ndarray | None = None
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray]:
    """The covariance of the minimiser of `sum r^2`, residuals `r_i = c_i (model_i - y_i)` (m,), Jacobian `jac`
    (m, n) with respect to the values, weights `c` (m,), when the target `y` is the model at the truth plus
    white force noise of one variance `s^2` plus, for a phases' mean fitted to one trace, the misfit of the
    target's own tooth phase against the mean: `draws` (P, m), each phase's `c_i (mean_i - phase_i)` at the
    fit (their spread is that misfit's, the target's phase being one draw of it; None: no such term).

    With `P = (J^T J)^+ J^T` (scaled columns, directions below `RANK_RCOND` left out), the error of the fitted
    values is `P (c e)`: `Cov = s^2 P diag(c^2) P^T + P D^T D P^T / P_count`. The noise comes from the
    weighted residuals, less the misfit they are expected to hold: `s^2 = (r.r - |D|^2 / P_count) / (sum c^2
    (m - n) / m)`, m counting nonzero weights (a misfit left in windows of low weight would otherwise count as
    noise on all of them). Returns `(cov_unit, s, weak, cov_phase)`, `cov_unit` the first term for 1 N."""
    n = jac.shape[1]
    proj, weak = projection(jac)
    cov = (proj * (c**2)[None, :]) @ proj.T
    misfit = 0.0
    cov_phase = np.zeros((n, n))
    if draws is not None and draws.shape[0] > 0:
        pd = proj @ draws.T  # (n, P)
        cov_phase = pd @ pd.T / draws.shape[0]
        misfit = float(np.sum(draws**2)) / draws.shape[0]
    used = np.count_nonzero(c)
    dof = max(used - n, 1) / max(used, 1)
    noise = math.sqrt(max(float(r @ r) - misfit, 0.0) / max(float(c @ c) * dof, 1e-300))
    return cov, noise, weak, cov_phase


def projection(jac: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`(P (n, m), weak (n,) bool)`: `(J^T J)^+ J^T` of a Jacobian `jac` (m, n) with its columns scaled, the
    directions below `RANK_RCOND` of the largest singular value left out, and the values in those directions."""
    norms = np.linalg.norm(jac, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    js = jac / scale
    _, sv, vt = np.linalg.svd(js, full_matrices=False)
    keep = sv > RANK_RCOND * (sv[0] if sv.size else 1.0)
    weak = (norms == 0) | np.any((np.abs(vt[~keep]) > 0.3), axis=0)
    inv_s = np.where(keep, 1.0 / np.where(keep, sv, 1.0), 0.0)
    return ((vt.T * inv_s**2) @ vt) @ js.T / scale[:, None], weak


def gauss_newton_step(result: FitResult) -> np.ndarray:
    """`(n,)`: the Gauss-Newton step from the fit's end in the values' units, `-P r` with the final objective's
    (smoothed) Jacobian: how far the minimum of the objective's local linear model lies from where the fit
    stopped (about 0 where the fit ended at a minimum of a smooth loss)."""
    tr = result.problem.transform
    proj, _ = projection(result.jacobian / tr.dtheta_dz(result.lm.z)[None, :])
    return -(proj @ result.residuals)


def phase_draws(result: FitResult) -> np.ndarray | None:
    """`(P, m)`: for a fit of the phases' mean force (every target `phase_mean`), each simulated tooth phase's
    misfit against the mean at the fitted point in residual units (`c_i (mean_i - phase_i)`, in the order of
    `FitProblem.residuals`); None for a fit of each phase against the target."""
    problem = result.problem
    layouts = problem.layout.targets
    if not layouts or not all(tl.phase_mean for tl in layouts):
        return None
    datas = problem.data["targets"]
    from physics.smooth_metrics import force_at_travel

    from .sampling import window_mean

    parts = []
    for tl, td, (cols, _) in zip(layouts, datas, problem.simulate(result.lm.z), strict=True):
        force = np.asarray(cols["force"], np.float64)
        wv = np.asarray(td["time_wv"])
        t = wv.size
        means = window_mean(force, tl.stride)[:, :t]
        parts.append((means.mean(axis=0) - means) * float(td["time_w"]) * wv)
        if tl.impulse:
            cum = np.cumsum(force, axis=-1)[:, :: tl.stride][:, : tl.n_steps // tl.stride] * float(td["dt"])
            parts.append((cum.mean(axis=0) - cum) * float(td["impulse_w"]) * wv)
        if tl.travel:
            x = np.asarray(cols["x"], np.float64)
            at = np.stack([np.asarray(force_at_travel(x[k], force[k], td["grid"])) for k in range(x.shape[0])])
            parts.append((at.mean(axis=0) - at) * float(td["travel_w"]))
    return np.concatenate(parts, axis=1)


def analyse(result: FitResult, fit_sims=None, start_sims=None) -> Analysis:
    """Standard errors, correlations, warnings and (with the simulations) what stays out of reach."""
    problem = result.problem
    tr = problem.transform
    labels = tr.labels()
    cov_unit, noise, weak, cov_phase = covariance(result)
    floor = target_noise_N(result.problem)
    # The residuals less the phases' expected misfit estimate the noise as a difference of two random sums, which
    # can fall to 0 where the misfit dominates; the trace's own noise is measured apart from the fit, so the
    # intervals take the larger of the two (the trace's reads high where the force curves: wider, never narrower).
    noise_cov = max(noise, floor or 0.0)
    diag = np.clip(np.diag(cov_unit), 0.0, None)
    total = noise_cov**2 * cov_unit + cov_phase
    total_diag = np.clip(np.diag(total), 0.0, None)
    stderr = np.sqrt(total_diag)
    stderr = np.where(weak, np.inf, stderr)
    corr = _correlation(total, total_diag)
    theta = tr.flatten(result.fitted_values)
    warnings: list[str] = []
    unidentified: list[str] = []
    largest = float(np.max(np.abs(result.jacobian))) if result.jacobian.size else 0.0
    if not largest < CHAOTIC_DERIVATIVE:
        warnings.append(
            f"the shift's derivatives explode (largest {largest:.2g} N per unit of a free value): contacts such "
            "as the blocker ring's chatter make this trajectory chaotic for gradients, so the fit cannot move; "
            "fit with more damping of the ring (e.g. --set sync.ring_damping=0.05) or over a shorter --duration"
        )
    c = result.problem.residual_weights()
    fit_rms = math.sqrt(float(result.residuals @ result.residuals) / max(float(c @ c), 1e-300))
    withheld = floor is not None and noise > REACH_NOISE * max(floor, MIN_NOISE_N)
    if withheld:
        warnings.append(
            f"the fit ended far above the target's noise (residual noise {noise:.3g} N beyond the tooth phases' "
            f"expected misfit, weighted RMS force error {fit_rms:.3g} N, the trace's own noise about "
            f"{floor:.2g} N): a local minimum, or the model cannot reach the target; the standard errors are not "
            f"shown, as they would not hold"
        )
        stderr = np.full_like(stderr, np.nan)
    withheld_why = {label: "far above the noise" for label in labels} if withheld else {}
    noise_id = max(noise_cov, IDENT_NOISE_N)
    ref = np.maximum(np.abs(theta), 0.01 * (tr.upper - tr.lower))
    for i, label in enumerate(labels):
        rel = noise_id * math.sqrt(diag[i]) / ref[i]
        if np.isfinite(stderr[i]) and stderr[i] > MEANINGLESS_REL * ref[i]:
            warnings.append(
                f"{label}: its interval is meaningless (standard error {stderr[i]:.3g}, "
                f"{stderr[i] / ref[i]:.0%} of its value): not shown"
            )
            stderr[i] = np.nan
            withheld_why[label] = "meaningless"
        if weak[i]:
            unidentified.append(label)
            warnings.append(f"{label}: the target cannot identify it (the fit does not change in its direction)")
        elif rel > IDENT_REL:
            unidentified.append(label)
            warnings.append(
                f"{label}: the target cannot identify it (with {noise_id:.2g} N of force noise its "
                f"standard error would be {rel:.0%} of its value)"
            )
        span = tr.upper[i] - tr.lower[i]
        if theta[i] - tr.lower[i] < 1e-3 * span or tr.upper[i] - theta[i] < 1e-3 * span:
            side = "lower" if theta[i] - tr.lower[i] < 1e-3 * span else "upper"
            warnings.append(f"{label}: ended at its {side} bound; the target wants it beyond its range")
    warnings.extend(_correlation_warnings(labels, corr))
    params = _param_reports(tr, tr.flatten(result.start_values), theta, stderr)
    analysis = Analysis(labels, params, stderr, corr, noise, warnings, unidentified)
    analysis.rms_N, analysis.floor_N, analysis.withheld = fit_rms, floor, withheld_why
    if fit_sims is not None:
        _reach(result, analysis, fit_sims, start_sims)
    return analysis


def _correlation(cov: np.ndarray, diag: np.ndarray) -> np.ndarray:
    """The correlation matrix (n, n) of the covariance `cov` with variances `diag` (n,); NaN where one is 0."""
    d = np.sqrt(np.where(diag > 0, diag, 1.0))
    corr = cov / d[:, None] / d[None, :]
    corr = np.where(np.outer(diag > 0, diag > 0), np.clip(corr, -1.0, 1.0), np.nan)
    np.fill_diagonal(corr, 1.0)
    return corr


def _correlation_warnings(labels: list[str], corr: np.ndarray) -> list[str]:
    """One warning per pair of free values correlated beyond `CORRELATION_WARN`."""
    warnings = []
    n = len(labels)
    for i in range(n):
        for j in range(i + 1, n):
            if np.isfinite(corr[i, j]) and abs(corr[i, j]) > CORRELATION_WARN:
                warnings.append(
                    f"{labels[i]} and {labels[j]} are correlated (r = {corr[i, j]:+.3f}): the target "
                    f"constrains a combination of them, not each"
                )
    return warnings


def _param_reports(tr: Transform, start_flat: np.ndarray, theta: np.ndarray, stderr: np.ndarray) -> list[ParamReport]:
    """One report per free parameter (a table's elements as lists) from flat start, fitted and error values (n,)."""
    params = []
    i = 0
    for p in tr.free:
        sl = slice(i, i + p.size)

        def pick(v, sl=sl, scalar=not p.shape):
            return float(v[sl][0]) if scalar else [float(x) for x in v[sl]]

        params.append(
            ParamReport(p.name, p.spec.unit, pick(start_flat), pick(theta), p.spec.lower, p.spec.upper, pick(stderr))
        )
        i += p.size
    return params


def _reach(result: FitResult, analysis: Analysis, fit_sims, start_sims) -> None:
    problem = result.problem
    for k, setup in enumerate(problem.setups):
        cols, metrics = fit_sims[k]
        entry: dict[str, dict[str, float]] = {}
        if setup.metrics is not None:
            for key in SMOOTH_METRIC_KEYS:
                target = _nanmean(setup.metrics[key])
                fit = _nanmean(metrics[key])
                start = _nanmean(start_sims[k][1][key]) if start_sims is not None else math.nan
                entry[key] = {"target": target, "start": start, "fit": fit}
                if not math.isfinite(target):
                    continue
                unit = METRIC_UNITS[key]
                if not math.isfinite(fit):
                    analysis.out_of_reach.append(
                        f"{setup.target.label}: {key}: target {target:.4g}, the fit has no such event"
                    )
                elif abs(fit - target) > max(REACH_REL * abs(target), 2.0 * unit):
                    analysis.out_of_reach.append(f"{setup.target.label}: {key}: target {target:.4g}, fit {fit:.4g}")
            phase = setup.columns.get("phase")
            if phase is not None:
                t_fit = setup.sim.dt * np.arange(setup.n_steps)
                f_target = setup.columns["force"][0]
                f_fit = np.interp(setup.columns["time_s"], t_fit, cols["force"][0])
                for code, name in PHASE_NAMES.items():
                    sel = phase[0] == code
                    if np.count_nonzero(sel) < 20:
                        continue
                    err = float(np.sqrt(np.mean((f_fit[sel] - f_target[sel]) ** 2)))
                    ref = float(np.sqrt(np.mean(f_target[sel] ** 2)))
                    if err > max(REACH_PHASE_N, REACH_REL * ref):
                        analysis.out_of_reach.append(
                            f"{setup.target.label}: {name} (phase {code}): RMS force error "
                            f"{err:.3g} N against a target of {ref:.3g} N RMS"
                        )
        analysis.metrics.append(entry)
        target_profile = setup.target.profile
        if (
            target_profile is not None
            and not REGISTRY[target_profile.kind].physical_design
            and REGISTRY[problem.start.kind].physical_design
        ):
            for name, what, shown in BEHAVIOURAL_ONLY:
                amplitude = float(target_profile.parameters[name])
                if amplitude > 0 and shown(target_profile.parameters):
                    analysis.out_of_reach.append(
                        f"{setup.target.label}: {what} ({name} = {amplitude:g} N): the "
                        f"physical model has no such effect"
                    )
