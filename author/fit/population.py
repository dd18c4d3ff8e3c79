"""Fits that hold on chaotic shifts: batched populations of simulations and a smoothed Levenberg-Marquardt.

With a library profile's light blocker-ring damping the ring rattles between the sleeve teeth on leaving a
gear and after turn-back, and the dog teeth pick a flank at engagement: a relative change of 1e-8 in one
parameter moves the knob force by 0.1 N in neutral and by several N after release (measured on fwd-midsize,
20 ms windows), and the exact forward-mode tangents of a whole shift reach 1e20-1e24. The loss is smooth only
above that scale: along `sync.cone_mu` it jumps by 0.2 N^2 at 1e-8 and by 10-40 N^2 at 1e-3 in the fit's
variables, on a basin 150 N^2 deep. A Jacobian of exact tangents is then noise, and so is one of finite
differences at float steps (scipy's default).

So the Jacobian here is a central difference over `REL_STEP` of each value (a secant over the scale at
which the loss is smooth: the gradient of the loss smoothed over that width, as randomized smoothing takes it),
and every simulation a fit needs is batched: the 2n difference points of a Jacobian are one population, the
candidate steps of an iteration (Levenberg-Marquardt steps at `len(STEP_DAMPINGS)` dampings around the
current one) another. A population of a lane-last kind (the physical one: `physics.lanes`) runs its B points
times P tooth phases as shifts of one lane-last program (`_lane_chunk`: the lane the trailing axis of every
array, no `jax.vmap`; `lane_points` points a program of at least `physics.batch.program_lanes` lanes, so a
point's residuals do not depend on the population it is in), which reduces its recorded columns to the
residuals inside; other kinds run as `jax.vmap` lanes (`LANES` points a call). Either way the calls spread over
the CPUs, and one compiled function per target structure serves a fit whatever its free parameters and
whichever profile of the kind it starts from. A candidate is taken only when it lowers the user's loss (the
residuals as they are, not a smoothed stand-in); the fit ends where no candidate does, or where the decrease
falls below `ftol`. `chaos_floor` measures, at the end, how far a relative change of `CHAOS_PROBE` moves the
residuals: the part of the loss no parameter can explain, which the report compares with the residuals.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from physics import REGISTRY, model_kind
from physics.batch import BATCH_COMPILER_OPTIONS, CPU_CHUNK, program_lanes

from .jacobian import thread_pool
from .optimizer import LMResult
from .problem import FitProblem
from .residuals import TargetLayout, columns_residuals, residual_columns, target_residuals
from .simulation import JACOBIAN_COMPILER_OPTIONS, lane_columns

LANES = 5  # points per compiled call of the vmapped path; the calls of a population run on the CPUs at once
LANE_LAST = True  # populations of a lane-last kind run as lane-last programs (`population_residuals`)
REL_STEP = 0.01  # central-difference step: this share of each value (of 1 % of its range near 0)
STEP_DAMPINGS = (1.0e-3, 1.0e-2, 1.0e-1, 1.0, 10.0)  # dampings tried each iteration, times the current one
CHAOS_PROBE = 1.0e-9  # relative change of every free value for the chaos floor
MAX_FAILED = 2  # iterations in a row without a lower loss (damping raised 100x each time) before stopping


@partial(jax.jit, static_argnames=("tl",), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def _lanes(tl: TargetLayout, td, params, gate):
    """Residuals (B, m_t) of one target for B model value sets (every leaf of `params`, `gate` has B first)."""
    return jax.vmap(lambda p, g: target_residuals(tl, td, p, g))(params, gate)


def lane_points(phases: int) -> int:
    """Points of a population a lane-last program holds: as many as fill `CPU_CHUNK` lanes with their `phases`
    tooth phases each (at least 1)."""
    return max(1, CPU_CHUNK // max(1, phases))


@partial(jax.jit, static_argnames=("tl", "lanes"), compiler_options=BATCH_COMPILER_OPTIONS)
def _lane_chunk(tl: TargetLayout, td, params, gate, lanes: int):
    """Residuals (q, m_t) of one target for q model value sets (every leaf of `params` has q first, `gate` is
    shared): the q x P shifts (P the tooth phases of `td`) run as one lane-last program of `lanes` lanes (the
    last shift repeated to fill it), and each point's recorded columns (only those its residuals read) become its
    residuals in the program."""
    phases = td["phases"]
    q, p = jax.tree.leaves(params)[0].shape[0], phases.shape[0]
    idx = jnp.minimum(jnp.arange(lanes), q * p - 1)  # lane -> shift; shift s is point s // P at phase s % P

    def last(x):  # a leaf per point (q, ...) -> per lane, lane-last (..., lanes)
        return jnp.moveaxis(jnp.repeat(x, p, axis=0, total_repeat_length=q * p)[idx], 0, -1)

    op = {k: jnp.broadcast_to(jnp.asarray(v, jnp.float64), (lanes,)) for k, v in td["operating"].items()}
    op["operating.tooth_phase"] = jnp.tile(phases, q)[idx]
    setup = jnp.broadcast_to(jnp.asarray(td["setup"], jnp.float64)[:, None], (jnp.shape(td["setup"])[0], lanes))
    p_lanes = jax.tree.map(last, params)
    man = td["maneuver"]
    cols = lane_columns(tl.kind, p_lanes, gate, op, setup, man, tl.n_steps, td["dt"], tl.position, residual_columns(tl))
    per_point = {k: v[: q * p].reshape(q, p, -1) for k, v in cols.items()}
    return jax.vmap(lambda c, pr: columns_residuals(tl, td, c, pr, gate))(per_point, params)


def lane_last_path(problem: FitProblem) -> bool:
    """Whether `population_residuals` runs the problem's populations lane-last: every target of a lane-last
    kind, and no free value in the gate (a lane-last program shares its gate)."""
    return all(model_kind(tl.kind).lane_last for tl in problem.layout.targets) and all(
        p.section != "gate" for p in problem.transform.free
    )


@cache
def _cpus() -> int:
    return max(1, len(os.sched_getaffinity(0)))


_compiled: set = set()


def _target_data(td: dict) -> dict:
    return {k: v for k, v in td.items() if k not in ("params", "gate")}


def population_residuals(problem: FitProblem, zs: np.ndarray, *, lane_last: bool | None = None) -> np.ndarray:
    """Residuals (B, m) of the problem at B points `zs` (B, n): lane-last programs of `lane_points` points
    (`lane_last`, default `LANE_LAST`, where `lane_last_path` allows it) or vmapped calls of `LANES` points."""
    zs = np.atleast_2d(np.asarray(zs, np.float64))
    b = zs.shape[0]
    lane_last = (LANE_LAST if lane_last is None else lane_last) and lane_last_path(problem)
    per_call = LANES
    if lane_last:
        per_call = lane_points(max(len(s.phases) for s in problem.setups))
    calls = -(-b // per_call)
    padded = np.concatenate([zs, np.repeat(zs[-1:], calls * per_call - b, axis=0)])
    values = [problem.transform.values(z) for z in padded]
    out = []
    sections = {p.name: p.section for p in problem.transform.free}
    for tl, td in zip(problem.layout.targets, problem.data["targets"], strict=True):
        base_p = {k: np.asarray(v) for k, v in td["params"].items()}
        base_g = {k: np.asarray(v) for k, v in td["gate"].items()}

        def stacked(lanes: range, base: dict, section: str) -> dict:
            return {
                k: np.stack(
                    [
                        np.asarray(values[i][k], np.float64).reshape(np.shape(v)) if sections.get(k) == section else v
                        for i in lanes
                    ]
                )
                for k, v in base.items()
            }

        data = _target_data(td)

        def call(c: int, tl=tl, data=data, base_p=base_p, base_g=base_g) -> np.ndarray:
            points = range(c * per_call, (c + 1) * per_call)
            params = stacked(points, base_p, "parameters")
            if lane_last:
                size = program_lanes(per_call * len(data["phases"]))
                return np.asarray(_lane_chunk(tl, data, params, base_g, size))
            return np.asarray(_lanes(tl, data, params, stacked(points, base_g, "gate")))

        first = (tl, lane_last) not in _compiled
        head = [call(0)] if first or calls == 1 else []
        rest = list(range(len(head), calls))
        if len(rest) > 1 and _cpus() > 1:
            tail = list(thread_pool(min(_cpus(), len(rest))).map(call, rest))
        else:
            tail = [call(c) for c in rest]
        _compiled.add((tl, lane_last))
        out.append(np.concatenate(head + tail, axis=0)[:b])
    return np.concatenate(out, axis=1)


def feasible(problem: FitProblem, zs: np.ndarray) -> np.ndarray:
    """Whether each point of `zs` (B, n) gives a synchronizer that can shift (`profiles.model.
    sync_geometry_problems`): (B,) bool. A fit takes no step outside, so it never returns an impossible design."""
    from profiles.model import sync_geometry_problems

    if not REGISTRY[problem.start.kind].physical_design:
        return np.ones(len(zs), bool)
    base = {k: np.asarray(v) for k, v in problem.data["targets"][0]["params"].items()}
    return np.array([not sync_geometry_problems({**base, **problem.transform.values(z)}) for z in zs])


def difference_steps(problem: FitProblem, z: np.ndarray, rel_step: float = REL_STEP) -> np.ndarray:
    """Central-difference step (n,) in z: `rel_step` of each value (of 1 % of its range where the value is
    near 0), mapped through the transform; at most 0.5 in z."""
    tr = problem.transform
    theta = tr.theta(z)
    span = tr.upper - tr.lower
    h_theta = rel_step * np.maximum(np.abs(theta), 0.01 * span)
    with np.errstate(divide="ignore"):  # a value at its bound (the logistic's slope 0 in float) takes the largest
        return np.minimum(h_theta / tr.dtheta_dz(z), 0.5)


def smoothed_jacobian(
    problem: FitProblem, z: np.ndarray, r_center: np.ndarray | None = None, rel_step: float = REL_STEP
):
    """`(r (m,), J (m, n))`: residuals at z and their central differences over `difference_steps` (`rel_step`
    of each value)."""
    n = z.size
    h = difference_steps(problem, z, rel_step)
    pts = [z] if r_center is None else []
    for i in range(n):
        for s in (1.0, -1.0):
            zi = z.copy()
            zi[i] += s * h[i]
            pts.append(zi)
    rs = population_residuals(problem, np.asarray(pts))
    r = rs[0] if r_center is None else r_center
    d = rs[1:] if r_center is None else rs
    jac = ((d[0::2] - d[1::2]) / (2.0 * h[:, None])).T
    return r, jac


def chaos_floor(problem: FitProblem, z: np.ndarray, r: np.ndarray) -> float:
    """RMS change (in residual units) of the residuals when every free value moves by `CHAOS_PROBE` of itself,
    both ways: the scale below which the loss is the trajectory's chaos, not the parameters'."""
    theta = problem.transform.theta(z)
    dz = CHAOS_PROBE * np.abs(theta) / problem.transform.dtheta_dz(z)
    rs = population_residuals(problem, np.stack([z + dz, z - dz]))
    return float(np.sqrt(np.mean((rs - r[None, :]) ** 2)))


def _steps(jac: np.ndarray, r: np.ndarray, lams: np.ndarray, max_step: float) -> np.ndarray:
    """Levenberg-Marquardt steps (K, n) at dampings `lams` (K,), Marquardt's scaling, clipped to `max_step`."""
    jtj = jac.T @ jac
    g = jac.T @ r
    d = np.maximum(np.diag(jtj), 1e-12 * max(float(np.max(np.diag(jtj))), 1e-300))
    out = []
    for lam in lams:
        try:
            step = -np.linalg.solve(jtj + lam * np.diag(d), g)
        except np.linalg.LinAlgError:
            step = -g / (lam * d)
        out.append(np.clip(step, -max_step, max_step))
    return np.asarray(out)


def population_lm(
    problem: FitProblem,
    z0: np.ndarray,
    *,
    max_iterations: int = 30,
    max_step: float = 2.0,
    damping: float = 1.0e-2,
    ftol: float = 1.0e-4,
    on_iteration: Callable[[int, float, float], None] | None = None,
    rel_step: float = REL_STEP,
) -> LMResult:
    """Levenberg-Marquardt with smoothed Jacobians (`smoothed_jacobian`) and a population of candidate steps.

    Each iteration (counted in `iterations`, at most `max_iterations`) computes the Jacobian at the current
    point (central differences over `rel_step` of each value) and tries the steps of every damping of
    `STEP_DAMPINGS` times the current one at once; the best candidate that lowers the loss is taken and its
    damping kept. `ftol`: stop when a taken step lowers the loss by less than this share of it. `max_step`: box
    trust region in z. The Jacobian returned (the report's covariance) is always over `REL_STEP`. Ctrl-C
    returns the best point so far.
    """
    z = np.asarray(z0, np.float64).copy()
    r = population_residuals(problem, z[None, :])[0]
    loss = float(r @ r)
    initial = loss
    history: list[tuple[int, float, float]] = []
    n_res, n_jac, it, failed, sets = 1, 0, 0, 0, 1
    lam = damping
    jac = None
    reason = f"{max_iterations} iterations"
    interrupted = False
    try:
        while it < max_iterations:
            if loss == 0.0:
                reason = "zero loss"
                break
            _, jac = smoothed_jacobian(problem, z, r, rel_step)
            n_jac += 1
            sets += 2 * z.size
            it += 1
            lams = lam * np.asarray(STEP_DAMPINGS)
            cand = z[None, :] + _steps(jac, r, lams, max_step)
            rs = population_residuals(problem, cand)
            n_res += len(cand)
            sets += len(cand)
            losses = np.einsum("ij,ij->i", rs, rs)
            losses = np.where(np.isfinite(losses) & feasible(problem, cand), losses, np.inf)
            k = int(np.argmin(losses))
            if losses[k] < loss:
                decrease = loss - float(losses[k])
                z, r, loss = cand[k], rs[k], float(losses[k])
                lam, failed = float(lams[k]), 0
                history.append((it, loss, lam))
                if on_iteration is not None:
                    on_iteration(it, loss, lam)
                if decrease <= ftol * (loss + decrease):
                    reason = "loss decrease below ftol"
                    break
            else:
                failed += 1
                lam *= 100.0
                history.append((it, loss, lam))
                if on_iteration is not None:
                    on_iteration(it, loss, lam)
                if failed >= MAX_FAILED:
                    reason = "no step lowers the loss"
                    break
        _, jac = smoothed_jacobian(problem, z, r)  # the report's covariance at the point returned
        n_jac += 1
        sets += 2 * z.size
    except KeyboardInterrupt:
        interrupted = True
        reason = "interrupted"
        jac = None  # the last one was taken before the step to z, if any: the caller's at z is the report's
    return LMResult(z, loss, initial, it, n_res, n_jac, reason, interrupted, r, jac, history, parameter_sets=sets)


# After the LM at REL_STEP stops, the LM again with central differences over these shares of each value, each
# from the last one's end, then at REL_STEP from there (`coarse_to_fine`): where the way down to a lower point is
# long and the chaos the phases' mean keeps moves the loss within one 1 % difference as much as the slope does,
# a 1 % difference measures the roughness and a 4-16 % one the way down (docs/performance.md, "The local stage's
# last percent").
COARSE_STEPS = (0.16, 0.04)


def coarse_to_fine(
    problem: FitProblem, z0: np.ndarray, *, steps: tuple[float, ...] = COARSE_STEPS, **options
) -> list[LMResult]:
    """`population_lm` from z0 with difference steps of each share of `steps` in turn, each run from the last
    one's end, then with `REL_STEP` from there where any of them lowered the loss: the runs, in order (the
    last the one at `REL_STEP` when it ran). Every run takes only steps that lower the user's loss, so the
    last run's end is never above z0's; `options` go to each `population_lm`."""
    runs: list[LMResult] = []
    z = np.asarray(z0, np.float64)
    moved = False
    for rel_step in steps:
        lm = population_lm(problem, z, rel_step=rel_step, **options)
        runs.append(lm)
        moved |= not np.array_equal(lm.z, z)
        z = lm.z
        if lm.interrupted:
            return runs
    if moved:
        runs.append(population_lm(problem, z, **options))
    return runs


SPREAD_WIDEN_S = 0.01  # a window's phase spread is the largest within this time of it (features move in a fit)


def spread_weighted(problem: FitProblem, z: np.ndarray, reference_N: float) -> FitProblem:
    """The problem with each time window weighted `1 / sqrt(1 + (s / reference_N)^2)`, `s` the spread (standard
    deviation, N) of the fitted force's window means over the tooth phases at z, widened by `SPREAD_WIDEN_S`.

    Where the phases disagree (the dog teeth pick a flank, the ring rattles) the force is the trajectory's
    chance as much as the parameters', and a single target trace is one draw of it: those windows count as
    that much noisier (weighted least squares), the rest as they are. Only targets with `phase_mean`.
    """
    from scipy.ndimage import maximum_filter1d

    from .sampling import window_mean

    sims = problem.simulate(z)
    targets = []
    for tl, td, (cols, _) in zip(problem.layout.targets, problem.data["targets"], sims, strict=True):
        d = dict(td)
        if tl.phase_mean:
            means = window_mean(np.asarray(cols["force"]), tl.stride)
            spread = np.std(means, axis=0) if means.shape[0] > 1 else np.zeros(means.shape[-1])
            width = max(1, int(round(SPREAD_WIDEN_S / (float(td["dt"]) * tl.stride))))
            spread = maximum_filter1d(spread, 2 * width + 1)[: np.asarray(td["time_wv"]).size]
            d["time_wv"] = jnp.asarray(1.0 / np.sqrt(1.0 + (spread / reference_N) ** 2))
        targets.append(d)
    import dataclasses

    return dataclasses.replace(problem, data={**problem.data, "targets": tuple(targets)})


def spread_reference(problem: FitProblem) -> float:
    """The force (N) below which a phase spread does not lower a window's weight: `SPREAD_REFERENCE` of the
    largest target force of the problem."""
    top = max(float(np.max(np.abs(np.asarray(td["time_target"])))) for td in problem.data["targets"])
    return max(SPREAD_REFERENCE * top, 1.0e-3)


SPREAD_REFERENCE = 0.01


SEARCH_ROUNDS = ((20, 0.35), (10, 0.12))  # (candidates, spread): a derivative-free stage before the LM
# After the LM: populations at 8 % and 3 % around its end, then the LM again from a better point, up to
# POLISH_ROUNDS times. Measured on a fwd-midsize trace (cone mu x1.25, stiffness x0.7): the loss along cone mu
# has local minima 2-8 % from the truth at the 1 % scale of the differences (0.16, 0.15 N^2, the truth 0.015).
POLISH_SEARCH = ((12, 0.08), (12, 0.03))
POLISH_ROUNDS = 2
POLISH_RUNS = len(COARSE_STEPS) + 1 + POLISH_ROUNDS  # the most optimiser runs a polish makes (`fitting._polish`)


def global_search(problem: FitProblem, z0: np.ndarray, rounds=SEARCH_ROUNDS, seed: int = 0) -> tuple[np.ndarray, int]:
    """`(z, parameter sets)`: the best of seeded populations around the best point so far, each candidate's
    values the best's times `exp(spread * N(0, 1))` (inside the ranges by the transform), round by round.

    A far-off start (10-40 % on several values) sits in a loss with local minima (a blocking wall that stands
    elsewhere, a stiffness traded against a ratio); the populations look over that scale before the smoothed
    Levenberg-Marquardt refines. The draws are seeded, so a fit is repeatable.
    """
    rng = np.random.default_rng(seed)
    tr = problem.transform
    best = np.asarray(z0, np.float64)
    r = population_residuals(problem, best[None, :])[0]
    best_loss, sets = float(r @ r), 1
    lo, hi = tr.lower, tr.upper
    for count, spread in rounds:
        theta = tr.theta(best)
        draws = theta[None, :] * np.exp(spread * rng.standard_normal((count, best.size)))
        near_zero = np.abs(theta) < 1e-12
        draws = np.where(
            near_zero[None, :], theta + spread * (hi - lo) * 0.05 * rng.standard_normal(draws.shape), draws
        )
        draws = np.clip(draws, lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
        zs = np.stack([tr.to_z(tr.values(np.zeros(best.size)) | _named(tr, d)) for d in draws])
        rs = population_residuals(problem, zs)
        sets += count
        losses = np.einsum("ij,ij->i", rs, rs)
        losses = np.where(np.isfinite(losses) & feasible(problem, zs), losses, np.inf)
        k = int(np.argmin(losses))
        if losses[k] < best_loss:
            best, best_loss = zs[k], float(losses[k])
    return best, sets


def _named(tr, flat: np.ndarray) -> dict[str, np.ndarray]:
    out, i = {}, 0
    for p in tr.free:
        out[p.name] = flat[i] if not p.shape else flat[i : i + p.size].reshape(p.shape)
        i += p.size
    return out


CMA_SIGMA = 0.3  # the evolution strategy's first step: this share of each value (the battery's changes: 10-40 %)
CMA_LAMBDA = 2 * LANES  # candidates a generation (two calls of `LANES` lanes)
CMA_GENERATIONS = 30  # at most this many generations
CMA_TOL = 3.0e-3  # stop when the search's largest step falls below this share of the values


def cma_search(
    problem: FitProblem,
    z0: np.ndarray,
    *,
    sigma: float = CMA_SIGMA,
    generations: int = CMA_GENERATIONS,
    seed: int = 0,
) -> tuple[np.ndarray, int, int]:
    """`(z, parameter sets, generations)`: the best point of `cma_minimise` on the user's loss, from z0.

    Its coordinates are relative changes of the values (a unit is a change of e, of 1 % of the range where a
    value is near 0), so `sigma` 0.3 looks about 30 % around the start. Each generation's `CMA_LAMBDA`
    candidates are one vmapped population; candidates that give no shift (`feasible`) or a non-finite loss rank
    last. The covariance learns the valleys in which the parameters trade against each other (a stiffness
    against a ratio), which isotropic draws miss, and the ranking does not care about the roughness of the loss
    below the step's scale. The draws are seeded, so a fit is repeatable.
    """
    tr = problem.transform
    z0 = np.asarray(z0, np.float64)
    theta = tr.theta(z0)
    scale = np.maximum(np.abs(theta), 0.01 * (tr.upper - tr.lower)) / tr.dtheta_dz(z0)  # z per relative change

    def losses(ys: np.ndarray) -> np.ndarray:
        zs = z0[None, :] + ys * scale[None, :]
        rs = population_residuals(problem, zs)
        out = np.einsum("ij,ij->i", rs, rs)
        return np.where(np.isfinite(out) & feasible(problem, zs), out, np.inf)

    y, evaluations, gens = cma_minimise(losses, z0.size, sigma=sigma, generations=generations, seed=seed)
    return z0 + y * scale, evaluations, gens


def cma_minimise(
    losses: Callable[[np.ndarray], np.ndarray],
    n: int,
    *,
    sigma: float = CMA_SIGMA,
    generations: int = CMA_GENERATIONS,
    population: int = CMA_LAMBDA,
    seed: int = 0,
) -> tuple[np.ndarray, int, int]:
    """`(y (n,), evaluations, generations)`: a covariance-matrix-adaptation evolution strategy (CMA-ES, Hansen's
    (mu/mu_w, lambda) rules with cumulative step-size adaptation) minimising `losses(ys (K, n)) -> (K,)` from 0.

    `losses` takes a whole generation at once (a batched population); an infinite loss ranks last. Returns the
    best point evaluated (0 when none beats it). Stops after `generations` or when the largest step (`sigma`
    times the covariance's largest axis) falls below `CMA_TOL`.
    """
    lam = population
    mu = lam // 2
    w = np.log(mu + 0.5) - np.log(np.arange(1, mu + 1))
    w /= w.sum()
    mueff = 1.0 / float(w @ w)
    cc = (4 + mueff / n) / (n + 4 + 2 * mueff / n)
    cs = (mueff + 2) / (n + mueff + 5)
    c1 = 2 / ((n + 1.3) ** 2 + mueff)
    cmu = min(1 - c1, 2 * (mueff - 2 + 1 / mueff) / ((n + 2) ** 2 + mueff))
    damps = 1 + 2 * max(0.0, np.sqrt((mueff - 1) / (n + 1)) - 1) + cs
    chi_n = np.sqrt(n) * (1 - 1 / (4 * n) + 1 / (21 * n * n))
    rng = np.random.default_rng(seed)
    m, c = np.zeros(n), np.eye(n)
    pc, ps = np.zeros(n), np.zeros(n)
    best = np.zeros(n)
    best_loss = float(losses(best[None, :])[0])
    evaluations, gen = 1, 0
    while gen < generations:
        eigval, basis = np.linalg.eigh(c)
        d = np.sqrt(np.maximum(eigval, 1e-20))
        ys = m[None, :] + sigma * (rng.standard_normal((lam, n)) * d[None, :]) @ basis.T
        f = np.asarray(losses(ys), np.float64)
        evaluations += lam
        gen += 1
        order = np.argsort(f, kind="stable")
        if not np.isfinite(f[order[mu - 1]]):  # fewer than mu candidates with a loss: look closer
            sigma *= 0.5
            continue
        if f[order[0]] < best_loss:
            best, best_loss = ys[order[0]].copy(), float(f[order[0]])
        m_old = m
        m = w @ ys[order[:mu]]
        step = (m - m_old) / sigma
        ps = (1 - cs) * ps + np.sqrt(cs * (2 - cs) * mueff) * basis @ ((basis.T @ step) / d)
        hsig = float(np.linalg.norm(ps) / np.sqrt(1 - (1 - cs) ** (2 * gen)) / chi_n < 1.4 + 2 / (n + 1))
        pc = (1 - cc) * pc + hsig * np.sqrt(cc * (2 - cc) * mueff) * step
        art = (ys[order[:mu]] - m_old[None, :]) / sigma
        c = (1 - c1 - cmu) * c + c1 * (np.outer(pc, pc) + (1 - hsig) * cc * (2 - cc) * c) + cmu * (art.T * w) @ art
        c = 0.5 * (c + c.T)
        sigma *= float(np.exp((cs / damps) * (np.linalg.norm(ps) / chi_n - 1)))
        if sigma * float(np.sqrt(np.max(np.linalg.eigvalsh(c)))) < CMA_TOL:
            break
    return best, evaluations, gen


MULTISTART_COUNT = 15  # starting points of the multi-start stage, the library start among them (3 calls of LANES)
MULTISTART_BOX = 0.45  # their box: each free value within this share of the start's (the battery's 10-40 %)
MULTISTART_RUNS = 3  # the fit's stages run from the start and from the best of the others, this many in all


def multistart_points(
    problem: FitProblem, z0: np.ndarray, *, count: int = MULTISTART_COUNT, box: float = MULTISTART_BOX, seed: int = 0
) -> np.ndarray:
    """Starting points (count, n) in z: z0 first, then `count - 1` of a seeded Latin hypercube over the box of
    each free value times `1 +- box` (of `box` times 5 % of its range where the value is near 0), inside the
    ranges. A hypercube puts one point in each of `count - 1` slices of every value, so the box is covered
    along each parameter however few the points are."""
    from scipy.stats import qmc

    tr = problem.transform
    z0 = np.asarray(z0, np.float64)
    theta = tr.theta(z0)
    lo, hi = tr.lower, tr.upper
    half = np.where(np.abs(theta) < 1e-12, box * 0.05 * (hi - lo), box * np.abs(theta))
    u = qmc.LatinHypercube(d=z0.size, rng=np.random.default_rng(seed)).random(count - 1)
    draws = np.clip(theta[None, :] + (2.0 * u - 1.0) * half[None, :], lo + 1e-6 * (hi - lo), hi - 1e-6 * (hi - lo))
    zs = [tr.to_z(tr.values(np.zeros(z0.size)) | _named(tr, d)) for d in draws]
    return np.stack([z0, *zs])


def multistart_search(
    problem: FitProblem, z0: np.ndarray, *, runs: int = MULTISTART_RUNS, seed: int = 0, **options
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`(starts (runs, n), points (K, n), losses (K,))`: `multistart_points` evaluated on `problem` in one
    batched population; the starts are z0 and the `runs - 1` others of lowest loss (finite and `feasible`)."""
    zs = multistart_points(problem, z0, seed=seed, **options)
    rs = population_residuals(problem, zs)
    losses = np.einsum("ij,ij->i", rs, rs)
    losses = np.where(np.isfinite(losses) & feasible(problem, zs), losses, np.inf)
    order = [int(k) for k in np.argsort(losses[1:], kind="stable") + 1 if np.isfinite(losses[k])]
    return zs[[0, *order[: runs - 1]]], zs, losses
