"""What a fit found: standard errors, correlations, identifiability, features out of reach (`analyse`).

**Standard errors** come from the Gauss-Newton covariance at the optimum, in the parameters' own units:
with `J` the Jacobian of the residuals with respect to the values (chain rule through the transform) and
`c_i` each residual's weight (`FitProblem.residual_weights`), the residuals are `r_i = c_i e_i` for force errors
`e_i` of a common variance `s^2 = sum (r_i / c_i)^2 / (m - n)`, so
`Cov = s^2 A^-1 (J^T diag(c^2) J) A^-1` with `A = J^T J` (the sandwich form: exact for weighted least
squares with mixed weights). It assumes independent errors; a measured trace compared against several tooth
phases reuses its noise once per phase, which makes the errors optimistic by up to the square root of the
phase count.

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
REACH_NOISE = 3.0  # a fit whose weighted RMS force error exceeds this many times the trace's noise is no optimum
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


def covariance(result: FitResult) -> tuple[np.ndarray, float, np.ndarray]:
    """`(cov_unit (n, n), noise_N, weak (n,) bool)`: the covariance for 1 N of force noise, the estimated noise,
    and the elements in directions the target does not see. Multiply `cov_unit` by noise^2."""
    tr = result.problem.transform
    dtheta = tr.dtheta_dz(result.lm.z)
    jac = result.jacobian / dtheta[None, :]
    c = result.problem.residual_weights()
    m, n = jac.shape
    norms = np.linalg.norm(jac, axis=0)
    scale = np.where(norms > 0, norms, 1.0)
    js = jac / scale
    u, s, vt = np.linalg.svd(js, full_matrices=False)
    keep = s > RANK_RCOND * (s[0] if s.size else 1.0)
    weak = (norms == 0) | np.any((np.abs(vt[~keep]) > 0.3), axis=0)
    inv_s = np.where(keep, 1.0 / np.where(keep, s, 1.0), 0.0)
    a_inv_s = (vt.T * inv_s**2) @ vt  # (Js^T Js)^+
    b = (js * (c**2)[:, None]).T @ js
    cov_s = a_inv_s @ b @ a_inv_s
    cov = cov_s / scale[:, None] / scale[None, :]
    e = result.residuals / np.where(c > 0, c, 1.0)
    dof = max(int(np.count_nonzero(c)) - n, 1)
    noise = math.sqrt(float(np.sum(e[c > 0] ** 2)) / dof)
    return cov, noise, weak


def analyse(result: FitResult, fit_sims=None, start_sims=None) -> Analysis:
    """Standard errors, correlations, warnings and (with the simulations) what stays out of reach."""
    problem = result.problem
    tr = problem.transform
    labels = tr.labels()
    cov, noise, weak = covariance(result)
    diag = np.clip(np.diag(cov), 0.0, None)
    stderr = noise * np.sqrt(diag)
    stderr = np.where(weak, np.inf, stderr)
    corr = _correlation(cov, diag)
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
    floor = target_noise_N(result.problem)
    c = result.problem.residual_weights()
    fit_rms = math.sqrt(float(result.residuals @ result.residuals) / max(float(c @ c), 1e-300))
    withheld = floor is not None and fit_rms > REACH_NOISE * max(floor, MIN_NOISE_N)
    if withheld:
        warnings.append(
            f"the fit ended far above the target's noise (weighted RMS force error {fit_rms:.3g} N, the trace's "
            f"own noise about {floor:.2g} N): a local minimum, or the model cannot reach the target; the "
            f"standard errors are not shown, as they would not hold"
        )
        stderr = np.full_like(stderr, np.nan)
    noise_id = max(noise, IDENT_NOISE_N)
    ref = np.maximum(np.abs(theta), 0.01 * (tr.upper - tr.lower))
    for i, label in enumerate(labels):
        rel = noise_id * math.sqrt(diag[i]) / ref[i]
        if np.isfinite(stderr[i]) and stderr[i] > MEANINGLESS_REL * ref[i]:
            warnings.append(
                f"{label}: its interval is meaningless (standard error {stderr[i]:.3g}, "
                f"{stderr[i] / ref[i]:.0%} of its value): not shown"
            )
            stderr[i] = np.nan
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
