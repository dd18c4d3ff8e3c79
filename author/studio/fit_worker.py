"""The Fit tab's worker: the fit and the sensitivity study as they run on the panel's thread, as `shiftfeel fit`
and `shiftfeel study` run them, reporting progress through callbacks and ending at a `StopFit` raised in one."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from profiles import Profile

from .simulation import SimSettings


class StopFit(KeyboardInterrupt):
    """Raised in the optimiser's progress callback when Stop is pressed: the optimiser's interruption path
    (Ctrl-C on the command line) ends the fit and keeps its best point."""


@dataclass(frozen=True)
class FitJob:
    """What one fit starts from: the working profile, the target, the free parameters (empty: the default set),
    the Simulate tab's settings and the iteration budget per stage."""

    start: Profile
    target: object  # author.fit.Target
    free: tuple[str, ...]
    settings: SimSettings
    max_iterations: int


@dataclass(frozen=True)
class FitOutcome:
    """A finished (or stopped) fit: `result` (`author.fit.FitResult`), its `analysis` (`author.fit.Analysis`) and
    the fitted `values` as JSON numbers or lists, by parameter name."""

    result: object
    analysis: object
    values: dict[str, object]


def fit_problem(job: FitJob) -> tuple[object, bool]:
    """The job's `author.fit.FitProblem` as `shiftfeel fit` builds it, and whether it is a population fit."""
    from author.fit import build_problem, resolve_free
    from author.fit.defaults import default_method
    from author.fit.recovery import PHASES, POPULATION_TERMS
    from physics.phases import phase_grid

    s = job.settings
    population = default_method(job.start.kind, [job.target]) == "population"  # as `shiftfeel fit` chooses
    problem = build_problem(
        job.start,
        [job.target],
        resolve_free(job.start.kind, job.free or None),
        shift=s.shift,
        maneuver=s.maneuver if job.target.is_profile else None,
        push_force=s.push_force_N,
        phases=phase_grid(s.phases or PHASES) if population else phase_grid(s.phases) if s.phases else None,
        duration_s=s.duration_s,
        terms=dict(POPULATION_TERMS) if population else None,
        phase_mean=population,
    )
    return problem, population


def target_trace(problem) -> dict[str, np.ndarray]:
    """The knob trace the fit aims at (its first set-up): `time_s` (s), `knob_position_m` (m), `knob_force_N` (N)."""
    setup = problem.setups[0]
    return {
        "time_s": setup.columns["time_s"],
        "knob_position_m": np.asarray(setup.columns["x"])[0],
        "knob_force_N": np.asarray(setup.columns["force"])[0],
    }


def run_fit_job(
    job: FitJob, problem, population: bool, on_iteration: Callable[[int, int, float, float], None]
) -> FitOutcome:
    """Run the fit with the default global stage (`defaults.default_search`: the basins for a trace's population fit);
    `on_iteration(iteration, total iterations, loss N^2, damping)` after each step may raise `StopFit` (the fit
    then ends with the best point of its runs so far). The total is the most iterations the runs may take."""
    from author.fit import alignment_problem, analyse, run_fit
    from author.fit.defaults import default_search, max_runs
    from author.fit.population import POLISH_RUNS

    # as `shiftfeel fit` does: a profile target's smooth metrics first, then the force curves
    align = alignment_problem(problem) if job.target.is_profile else None
    stages = [align] if align is not None else [problem] if population else []
    method = "population" if population else "exact"
    per_run = len(stages) + 1 + (POLISH_RUNS if population else 0)  # the stages, the final fit, its polish's runs
    total = job.max_iterations * per_run * max_runs(default_search(method, problem.start.kind, [job.target]))
    result = run_fit(
        problem,
        max_iterations=job.max_iterations,
        progress=False,
        stages=stages,
        on_iteration=lambda it, loss, damping: on_iteration(it, total, loss, damping),
        method=method,
    )
    values = {
        name: (np.asarray(v).tolist() if np.asarray(v).shape else float(v)) for name, v in result.fitted_values.items()
    }
    return FitOutcome(result, analyse(result), values)


def run_sensitivity(profile: Profile, settings: SimSettings, on_chunk: Callable[[int, int], None]):
    """The sensitivity study of `profile` under the Simulate tab's settings (`author.fit.sensitivity`);
    `on_chunk(parameters done, total)` after each chunk may raise `StopFit`."""
    from author.fit import sensitivity
    from author.maneuver_spec import build_maneuver
    from physics.simulate import sim_input

    sim = sim_input(profile, settings.shift)
    maneuver = build_maneuver(sim, settings.maneuver, settings.push_force_N)
    n_steps = int(round(settings.duration_s / sim.dt))
    return sensitivity(profile, sim, maneuver, n_steps, False, progress=False, on_chunk=on_chunk)
