"""One fit from start to end: the problem, the optimiser with a progress bar, the fitted profile."""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from profiles import Profile

from .optimizer import LMResult, levenberg_marquardt
from .problem import FitProblem


@dataclass
class FitResult:
    """A finished (or interrupted) fit. `seconds`: wall time of the optimisation, compilation included."""

    problem: FitProblem
    lm: LMResult
    z0: np.ndarray
    start_values: dict[str, np.ndarray]
    fitted_values: dict[str, np.ndarray]
    profile: Profile
    seconds: float
    jacobian: np.ndarray  # (m, n) with respect to z at the fitted point
    residuals: np.ndarray  # (m,)
    search: str = "single"  # the global stage that ran (`defaults.LIBRARY_SEARCHES`)

    @property
    def runs(self) -> int:
        """Runs of the fit's stages made (the start's and the global stage's others, abandoned ones included)."""
        return len(self.lm.run_ends) or 1

    @property
    def simulations(self) -> int:
        """Shifts simulated: every residual and Jacobian evaluation simulates each target at each phase once."""
        if self.lm.parameter_sets:
            return self.lm.parameter_sets * self.problem.shifts_per_evaluation
        return (self.lm.residual_evaluations + self.lm.jacobian_evaluations) * self.problem.shifts_per_evaluation


def _merge(stages: list[LMResult], lm: LMResult, initial: float) -> LMResult:
    """One record of a fit in stages: iterations, evaluations and secant updates summed, the last stage's loss
    from `initial` (the last stage's loss at the start point), its history numbered on from the earlier stages'."""
    before = sum(s.iterations for s in stages)
    history = [(it + before, loss, lam) for it, loss, lam in lm.history]
    return LMResult(
        lm.z,
        lm.loss,
        initial,
        before + lm.iterations,
        sum(s.residual_evaluations for s in stages) + lm.residual_evaluations,
        sum(s.jacobian_evaluations for s in stages) + lm.jacobian_evaluations,
        lm.stop_reason,
        any(s.interrupted for s in stages) or lm.interrupted,
        lm.residuals,
        lm.jacobian,
        history,
        stage_iterations=tuple(s.iterations for s in stages),
        secant_updates=sum(s.secant_updates for s in stages) + lm.secant_updates,
        parameter_sets=sum(s.parameter_sets for s in stages) + lm.parameter_sets,
    )


def fitted_profile(start: Profile, problem: FitProblem, values: Mapping[str, np.ndarray], note: str = "") -> Profile:
    """The start profile with the fitted values, validated like a file, id `<start>-fit`."""
    updates: dict[str, object] = {}
    for p in problem.transform.free:
        v = np.asarray(values[p.name], np.float64)
        updates[p.name] = v.tolist() if p.shape else float(v)
    profile = start.with_values(updates, "fit")
    text = f"{start.description} Fitted to {note}." if note else start.description
    return profile.renamed(f"{start.id}-fit"[:64], f"{start.name} (fitted)", text[:500])


def _optimise(
    problem: FitProblem,
    z0: np.ndarray,
    max_iterations: int,
    progress: bool,
    desc: str,
    report: Callable[[int, float, float], None] | None = None,
    method: str = "exact",
    **options,
) -> LMResult:
    """One stage of `run_fit`: LM from z0, with a progress bar and/or `report(iteration, loss, damping)`."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(
            total=max_iterations,
            desc=desc,
            unit="step",
            file=sys.stderr,
            leave=False,
            bar_format="{desc} {n_fmt}/{total_fmt} steps |{bar}| {elapsed} {postfix}",
        )
        bar.set_postfix_str("compiling the simulation and its Jacobian")

    def on_iteration(it: int, loss: float, lam: float) -> None:
        if bar is not None:
            bar.update(it - bar.n)
            bar.set_postfix_str(f"loss {loss:.6g}, damping {lam:.2g}")
        if report is not None:
            report(it, loss, lam)

    try:
        if method == "population":
            from .population import population_lm

            return population_lm(problem, z0, max_iterations=max_iterations, on_iteration=on_iteration, **options)
        from .population import feasible

        def residuals(z: np.ndarray) -> np.ndarray:
            """The residuals, or infinite ones (a rejected step) where the synchronizer could not shift."""
            if not feasible(problem, np.asarray(z)[None, :])[0]:
                return np.full(problem.residual_weights().size, np.inf)
            return problem.residuals(z)

        return levenberg_marquardt(
            residuals,
            problem.residuals_and_jacobian,
            z0,
            max_iterations=max_iterations,
            on_iteration=on_iteration,
            **options,
        )
    finally:
        if bar is not None:
            bar.close()


def run_fit(
    problem: FitProblem,
    *,
    max_iterations: int = 50,
    progress: bool = True,
    stages: Sequence[FitProblem] = (),
    on_iteration: Callable[[int, float, float], None] | None = None,
    method: str = "exact",
    search: str | None = None,
    search_seed: int = 0,
    **options,
) -> FitResult:
    """Fit `problem` from its start profile by Levenberg-Marquardt; Ctrl-C returns the best point so far.

    `options` go to `optimizer.levenberg_marquardt` (`max_step`, `damping`, tolerances), or with `method`
    "population" to `population.population_lm`: smoothed Jacobians and batched candidate steps, each stage's
    time windows weighted by the fitted force's spread over the tooth phases where it starts
    (`population.spread_weighted`), the final problem weighted again at its own start. `search`, the global
    stage of the population method (None: `defaults.default_search`, "basins" for a physical start fitted to
    traces only, "single" otherwise):
    "basins" runs the whole fit from the start and from the distinct basins of a screened box
    (`basins.screen_search`, seeded by `search_seed`), "multistart" from several starts
    (`population.multistart_search`), both keeping the run whose end has the lowest loss on its own final
    (spread-weighted) objective; "single" one run, seeded populations around the start first
    (`population.global_search`); "cma" one run, an evolution strategy first (`population.cma_search`); "none"
    one run without a derivative-free stage. "exact": forward-mode Jacobians of the whole shift (smooth
    trajectories only), one run.
    `on_iteration(iteration, loss, damping)`: called after every tried step, iterations numbered on across the
    stages and the runs (a UI's progress; a KeyboardInterrupt raised there stops the fit like Ctrl-C). Ctrl-C in
    a run keeps the lowest end of the runs so far (the interrupted run's best point among them when it stopped
    in its optimiser), or the start when it comes before the first run has a point.
    `stages`: problems on the same free parameters minimised in turn (each from where the one before ended,
    up to `max_iterations` steps each) before `problem` itself: a continuation from a loss with a wide basin
    to the one that is wanted. The final problem (weighted where the stages ended) then runs from the lowest
    point on its own objective of the start, the search's best and each stage's end (the result's
    `lm.final_from` names it when that is not the last stage's end), so a fit never returns a point worse on
    its final objective than its start; `lm.initial_loss` is that objective at the start. Two kinds of stage
    are built in:

    - `problem.alignment_problem`: the smooth metrics of profile targets only. Far from the target, force curves
      whose features (blocking, end of travel) stand at other times and places give a loss with many local
      minima; the metrics say directly where and how strong each feature is, so matching them first brings the
      features into register;
    - `FitProblem.with_terms`: the same residuals with other weights (no new compilation), e.g. time and travel
      first (the force over travel does not care when a feature comes, only where), then time alone, which is
      smooth at the optimum and gives the best-founded standard errors.
    """
    from .defaults import resolve_search

    search = resolve_search(method, search, problem.start.kind, [s.target for s in problem.setups])
    z0 = problem.transform.to_z(problem.start.all_values())
    t0 = time.perf_counter()
    try:
        if search == "multistart":
            problem, lm = _multistart(problem, z0, stages, max_iterations, progress, on_iteration, options)
        elif search == "basins":
            problem, lm = _basins(problem, z0, stages, max_iterations, progress, on_iteration, search_seed, options)
        else:
            first = {"single": True, "none": False}.get(search, search)
            problem, lm = _fit_from(
                problem, z0, z0, stages, max_iterations, progress, on_iteration, method, first, options
            )
    except KeyboardInterrupt:  # before any run had a point (in a screen or a search): the start is the best
        lm = _stopped_at(problem, z0, method)
    seconds = time.perf_counter() - t0
    if lm.jacobian is None:  # interrupted before the Jacobian at the best point was in
        r, jac = _residuals_and_jacobian(problem, lm.z, method)
    else:
        r, jac = lm.residuals, lm.jacobian
    start_values = {p.name: np.asarray(problem.start.all_values()[p.name], np.float64) for p in problem.transform.free}
    fitted = problem.values(lm.z)
    labels = ", ".join(s.target.label for s in problem.setups)
    profile = fitted_profile(problem.start, problem, fitted, labels)
    return FitResult(problem, lm, z0, start_values, fitted, profile, seconds, jac, r, search)


def _stopped_at(problem: FitProblem, z: np.ndarray, method: str) -> LMResult:
    """The record of a fit interrupted at `z` before its optimiser ran: the loss there, no step taken."""
    r = _residuals(problem, z, method)
    loss = float(r @ r)
    return LMResult(z, loss, loss, 0, 1, 0, "interrupted", True, r, None)


def _fit_from(
    problem: FitProblem,
    z0: np.ndarray,
    z_first: np.ndarray,
    stages: Sequence[FitProblem],
    max_iterations: int,
    progress: bool,
    on_iteration: Callable[[int, float, float], None] | None,
    method: str,
    search: bool | str,
    options: dict,
    abandon: Callable[[np.ndarray], bool] | None = None,
) -> tuple[FitProblem, LMResult]:
    """`run_fit`'s stages from `z_first` (z0: the start profile's point): the global stage where asked, each
    stage, the final problem and the population fit's polish. Returns the final (weighted) problem and the
    merged record, its parameter sets all the stages' and searches'. `abandon(z)`, asked where the stages
    before the final problem ended: True ends the run there, its record's loss infinite and its stop reason
    "abandoned" (a multi-start run far above the best one)."""
    z_start, done = z_first, []
    search_sets = 0
    visited = [("the start", z0), ("this run's start", z_first)]  # where the final stage may start, more below
    if method == "population" and search:
        from .population import cma_search, global_search

        first = _weighted(stages[0] if stages else problem, z_first, method)
        if search == "cma":
            z_start, search_sets, _ = cma_search(first, z_first)
        else:
            z_start, search_sets = global_search(first, z_first)
        visited.append(("the search's best", z_start))
    for k, stage in enumerate(stages):
        before = sum(d.iterations for d in done)
        stage = _weighted(stage, z_start, method)
        report = _numbered_on(on_iteration, before)
        pre = _optimise(stage, z_start, max_iterations, progress, f"stage {k + 1}", report, method, **options)
        done.append(pre)
        z_start = pre.z
        visited.append((f"stage {k + 1}'s end", z_start))
        if pre.interrupted:
            break
    if abandon is not None and done and not done[-1].interrupted and abandon(z_start):
        sets = search_sets + sum(d.parameter_sets for d in done)
        iterations = sum(d.iterations for d in done)
        r = done[-1].residuals
        return problem, LMResult(
            z_start, math.inf, math.inf, iterations, 0, 0, "abandoned", False, r, None, parameter_sets=sets
        )

    problem = _weighted(problem, z_start, method)
    labels, points = _distinct([visited[-1], *visited])  # the latest first: it wins a tie
    losses = _losses(problem, points, method)  # on the final objective
    initial = float(losses[next(i for i, z in enumerate(points) if np.array_equal(z, z0))])
    final_from = ""
    if done and done[-1].interrupted:  # interrupted in a stage: its best point is the best so far
        r = _residuals(problem, z_start, method)
        lm = LMResult(z_start, float(r @ r), float(r @ r), 0, 1, 0, "interrupted", True, r, None)
    else:
        # The final stage starts from the lowest of those points on its own objective (the latest on a tie):
        # reweighted where the stages ended, or with other terms, the final objective can be lower at the start
        # than at their end, and a fit never returns a point worse on its final objective than its start.
        k = int(np.argmin(losses))
        z_final, final_from = points[k], labels[k] if k else ""
        before = sum(d.iterations for d in done)
        report = _numbered_on(on_iteration, before)
        lm = _optimise(problem, z_final, max_iterations, progress, "fit", report, method, **options)
    if method == "population" and search and not lm.interrupted:
        before = sum(d.iterations for d in done)
        lm, sets = _polish(problem, lm, done, max_iterations, options, _numbered_on(on_iteration, before))
        search_sets += sets
    if done:
        lm = _merge(done, lm, initial)
    else:
        lm.initial_loss = initial
    if method == "population":
        search_sets += len(losses)
    else:
        lm.residual_evaluations += len(losses)
    if search_sets:
        lm.parameter_sets += search_sets
    lm.final_from = final_from
    return problem, lm


def _multistart(
    problem: FitProblem,
    z0: np.ndarray,
    stages: Sequence[FitProblem],
    max_iterations: int,
    progress: bool,
    on_iteration: Callable[[int, float, float], None] | None,
    options: dict,
) -> tuple[FitProblem, LMResult]:
    """The population fit from several starts (`population.multistart_search`): the stages with their seeded
    populations (`_fit_from`) from the start profile and from the best others of a batch of starting points,
    keeping the run whose end has the lowest loss on its own final objective (the phase-spread weighted loss
    the fit reports; unweighted, the phase mean's minimum lies off the truth where the phases disagree:
    docs/performance.md, "Why recovery cases fail"). The parameter sets of every run and of the batch are
    counted."""
    from .population import multistart_search

    first = _weighted(stages[0] if stages else problem, z0, "population")
    starts, points, _ = multistart_search(first, z0)
    return _lowest_run(problem, z0, starts, stages, max_iterations, progress, on_iteration, options, len(points))


def _lowest_run(
    problem: FitProblem,
    z0: np.ndarray,
    starts: Sequence[np.ndarray],
    stages: Sequence[FitProblem],
    max_iterations: int,
    progress: bool,
    on_iteration: Callable[[int, float, float], None] | None,
    options: dict,
    sets: int,
    abandon: Callable[[np.ndarray], bool] | None = None,
    counted: Callable[[], int] = lambda: 0,
) -> tuple[FitProblem, LMResult]:
    """The population fit's stages (`_fit_from`) from each of `starts` in turn, keeping the run whose end has the
    lowest loss on its own final objective (the first on a tie); `sets` parameter sets spent before the runs,
    `counted()` those an `abandon` check spent, all counted in the kept run's `parameter_sets`; `run_ends` holds
    each run's end; `on_iteration` numbers the iterations on across the runs. Stops after a run that was
    interrupted: in its optimiser, its best point is that run's end; before it had one (in its search), the run
    is left out and the lowest end before it kept (KeyboardInterrupt again when it was the first run)."""
    best: tuple[FitProblem, LMResult] | None = None
    ends = []
    done_iterations = 0
    for z_first in starts:
        report = _numbered_on(on_iteration, done_iterations)
        try:
            final, lm = _fit_from(
                problem, z0, z_first, stages, max_iterations, progress, report, "population", True, options, abandon
            )
        except KeyboardInterrupt:
            if best is None:
                raise
            best[1].interrupted, best[1].stop_reason = True, "interrupted"
            break
        done_iterations += lm.iterations
        sets += lm.parameter_sets
        ends.append((lm.z, lm.loss))
        if best is None or lm.loss < best[1].loss:
            best = (final, lm)
        if lm.interrupted:
            best[1].interrupted, best[1].stop_reason = True, "interrupted"
            break
    assert best is not None
    final, lm = best
    lm.parameter_sets = sets + counted()
    lm.run_ends = tuple(ends)
    return final, lm


def _basins(
    problem: FitProblem,
    z0: np.ndarray,
    stages: Sequence[FitProblem],
    max_iterations: int,
    progress: bool,
    on_iteration: Callable[[int, float, float], None] | None,
    seed: int,
    options: dict,
) -> tuple[FitProblem, LMResult]:
    """The population fit from the start and from distinct basins of a screened box (`basins.screen_search` on
    the first stage's objective weighted at the start): the start's run first and whole (so the fit never ends
    above the single fit on that run's objective), then each basin's. A run whose loss where its stages end,
    on the screen's objective, is `basins.ABANDON_FACTOR` times the lowest so far ends there. Keeps the run
    whose end has the lowest loss on its own final objective; every run's and the screen's parameter sets are
    counted, and `lm.run_ends` holds each run's end (an abandoned run's loss infinite)."""
    from .basins import ABANDON_FACTOR, screen_search
    from .population import population_residuals

    first = _weighted(stages[0] if stages else problem, z0, "population")
    starts, points, _ = screen_search(first, z0, seed=seed)
    stage_ends: list[float] = []

    def abandon(z: np.ndarray) -> bool:
        r = population_residuals(first, z[None, :])[0]
        loss = float(r @ r) if np.all(np.isfinite(r)) else math.inf
        far = bool(stage_ends) and not loss <= ABANDON_FACTOR * min(stage_ends)
        stage_ends.append(loss)
        return far

    return _lowest_run(
        problem,
        z0,
        [z0, *starts],
        stages,
        max_iterations,
        progress,
        on_iteration,
        options,
        len(points),
        abandon if stages else None,
        lambda: len(stage_ends),
    )


def _numbered_on(
    on_iteration: Callable[[int, float, float], None] | None, before: int
) -> Callable[[int, float, float], None] | None:
    """`on_iteration` with the iterations of a stage numbered on from the `before` of the stages before it."""
    if on_iteration is None:
        return None
    return lambda it, loss, lam: on_iteration(before + it, loss, lam)


def _weighted(p: FitProblem, at: np.ndarray, method: str) -> FitProblem:
    """A population fit over the phases' mean force: `p` with its time windows weighted by the fitted force's
    spread over the tooth phases at `at` (`population.spread_weighted`); otherwise `p` itself."""
    if method != "population" or not any(tl.phase_mean for tl in p.layout.targets):
        return p
    from .population import spread_reference, spread_weighted

    return spread_weighted(p, at, spread_reference(p))


def _distinct(points: Sequence[tuple[str, np.ndarray]]) -> tuple[list[str], list[np.ndarray]]:
    """`(labels, points)` of the labelled `points` without repeats (the first label of a point), in order."""
    labels: list[str] = []
    out: list[np.ndarray] = []
    for label, z in points:
        if not any(np.array_equal(z, seen) for seen in out):
            labels.append(label)
            out.append(np.asarray(z, np.float64))
    return labels, out


def _losses(p: FitProblem, points: Sequence[np.ndarray], method: str) -> np.ndarray:
    """The loss (K,) of `p` at each of `points` (K of (n,)) as the method evaluates it, in one population for
    the population method; infinite where it is not finite or the synchronizer cannot shift."""
    from .population import feasible, population_residuals

    zs = np.stack([np.asarray(z, np.float64) for z in points])
    rs = population_residuals(p, zs) if method == "population" else np.stack([p.residuals(z) for z in zs])
    out = np.einsum("ij,ij->i", rs, rs)
    return np.where(np.isfinite(out) & feasible(p, zs), out, np.inf)


def _residuals(p: FitProblem, at: np.ndarray, method: str) -> np.ndarray:
    """The residuals (m,) at `at` as the method evaluates them."""
    if method == "population":
        from .population import population_residuals

        return population_residuals(p, at[None, :])[0]
    return p.residuals(at)


def _residuals_and_jacobian(p: FitProblem, at: np.ndarray, method: str) -> tuple[np.ndarray, np.ndarray]:
    """`(r (m,), J (m, n))` at `at` as the method evaluates them (smoothed for the population method)."""
    if method == "population":
        from .population import smoothed_jacobian

        return smoothed_jacobian(p, at)
    return p.residuals_and_jacobian(at)


def _polish(
    problem: FitProblem,
    lm: LMResult,
    done: list[LMResult],
    max_iterations: int,
    options: dict,
    on_iteration: Callable[[int, float, float], None] | None = None,
) -> tuple[LMResult, int]:
    """After a population fit: the LM from its end with coarser difference steps, then the fine ones again
    (`population.coarse_to_fine`: the way down the 1 % differences lose in the chaos), then populations around
    the end look for a lower loss the smoothed steps missed, and the LM runs again from a better point, up to
    `POLISH_ROUNDS` times. Each run that a later one follows goes to `done`. Returns the last run and the
    parameter sets simulated outside the runs kept in `done` and the last run. `on_iteration(iteration, loss,
    damping)` hears every tried step with the fit's own iteration count (the polish adds none to it), so a UI
    shows the loss and can stop it; Ctrl-C ends the polish with the lowest end in hand, marked interrupted."""
    from .population import POLISH_ROUNDS, POLISH_SEARCH, coarse_to_fine, global_search, population_lm

    count = lm.iterations
    hold = None if on_iteration is None else (lambda _it, loss, lam: on_iteration(count, loss, lam))
    search_sets = 0
    try:
        runs = coarse_to_fine(problem, lm.z, max_iterations=max_iterations, on_iteration=hold, **options)
        if runs[-1].loss < lm.loss:
            done.extend([lm, *runs[:-1]])
            lm = runs[-1]
        else:
            search_sets += sum(r.parameter_sets for r in runs)
        if any(r.interrupted for r in runs):
            raise KeyboardInterrupt
        for round_ in range(POLISH_ROUNDS):
            z_s, sets = global_search(problem, lm.z, rounds=POLISH_SEARCH, seed=1 + round_)
            search_sets += sets
            if np.array_equal(z_s, lm.z):
                break
            done.append(lm)
            lm = population_lm(problem, z_s, max_iterations=max_iterations, on_iteration=hold, **options)
            if lm.interrupted:
                break
    except KeyboardInterrupt:
        lm.interrupted, lm.stop_reason = True, "interrupted"
    return lm, search_sets
