"""Batched studies of one shift: Monte Carlo over tooth phase and tolerances, sweeps over a grid of values.

- `monte_carlo`: N shifts with the initial tooth phase uniform over a pitch and each toleranced parameter
  uniform within `value * (1 +- rel)` (clipped to its range), seeded; metrics of `physics.metrics`
  (the discrete ones, e.g. the clash flag and the nibble count, belong here), their distribution and the
  probability of a clash.
- `sweep`: batched runs over a grid of parameter or operating values (`NAME=START:STOP:N`, several make a full
  grid), the "pre-processor" of `docs/references.md [2]`; metrics of `physics.metrics` per point.

Monte Carlo and sweeps run through the batch engine (`physics.batch`: vmapped chunks of a fixed size, one
compilation, the chunks on every core or device, gathered in order) with a progress bar; `--ray` runs the same
chunks on a Ray cluster (`author.fit.cluster`). The sensitivities of one shift by forward-mode derivatives are
in `author.fit.sensitivities`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import jax
import numpy as np

from physics import OPERATING_PARAMS
from physics import batch as batch_engine
from physics.errors import StudyError
from physics.simulate import SimInput, setup_arrays, sim_input
from profiles import Profile

from .progress import progress_bar


@dataclass(frozen=True)
class BatchStudy:
    """A batched study ready to run, locally or on a cluster: `total` runs of one kind, gate and manoeuvre,
    whose inputs `lanes_of(start, stop)` makes chunk by chunk (`physics.batch.Lanes`)."""

    kind: str
    gate: dict
    dt: float
    maneuver: object
    n_steps: int
    total: int
    lanes_of: Callable[[int, int], batch_engine.Lanes]
    desc: str = "runs"


def run_study(study: BatchStudy, *, progress: bool = True, chunk: int | None = None) -> dict[str, np.ndarray]:
    """`physics.metrics` of every run of a study on this machine (the batch engine): metric -> (N,)."""
    bar = progress_bar(study.total, study.desc, progress)
    seen = [0]

    def on_chunk(done: int, total: int) -> None:
        bar.update(done - seen[0])
        seen[0] = done

    try:
        return batch_engine.run_lanes(
            study.kind,
            study.gate,
            study.maneuver,
            study.n_steps,
            study.dt,
            study.total,
            study.lanes_of,
            chunk=chunk,
            on_chunk=on_chunk,
        )
    finally:
        bar.close()


def sims_lanes(sims: Sequence[SimInput]) -> Callable[[int, int], batch_engine.Lanes]:
    """`lanes_of` over a list of runs (each its own `SimInput`)."""

    def lanes_of(start: int, stop: int) -> batch_engine.Lanes:
        chunk = sims[start:stop]
        stack = lambda *v: np.stack([np.asarray(x, np.float64) for x in v])  # noqa: E731
        params = jax.tree.map(stack, *[s.params for s in chunk])
        operating = jax.tree.map(stack, *[s.operating for s in chunk])
        setups = np.stack([np.asarray(setup_arrays(s.setup)) for s in chunk])
        return batch_engine.Lanes(params, operating, setups)

    return lanes_of


def run_batch(
    sims: Sequence[SimInput],
    maneuver,
    n_steps: int,
    *,
    progress: bool = True,
    desc: str = "runs",
    batch: int | None = None,
) -> dict[str, np.ndarray]:
    """`physics.metrics` of many shifts of one kind and gate (the batch engine, in chunks of `batch` lanes,
    default `physics.batch.chunk_for`): metric -> (N,)."""
    s0 = sims[0]
    study = BatchStudy(s0.kind, s0.gate, s0.dt, maneuver, n_steps, len(sims), sims_lanes(sims), desc)
    return run_study(study, progress=progress, chunk=batch)


def parse_tolerances(items: Sequence[str] | None, profile: Profile) -> dict[str, float]:
    """`--tolerance NAME=REL` (repeatable): relative tolerance per model parameter, REL in (0, 1)."""
    out: dict[str, float] = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        name = name.strip()
        if not sep:
            raise StudyError(f"--tolerance {item!r}: expected NAME=REL (e.g. sync.cone_mu=0.1)")
        if name not in profile.param_set:
            raise StudyError(
                f"--tolerance {name}: unknown parameter of a {profile.kind} profile{profile.param_set.suggest(name)}"
            )
        spec = profile.param_set[name]
        if not spec.fittable:
            raise StudyError(f"--tolerance {name}: a fixed part of the model's structure has no tolerance")
        try:
            rel = float(text)
        except ValueError:
            raise StudyError(f"--tolerance {item!r}: REL is not a number") from None
        if not 0 < rel < 1:
            raise StudyError(f"--tolerance {item!r}: REL must be between 0 and 1 (a fraction of the value)")
        out[name] = rel
    return out


def _check_memory(what: str, runs: int, inputs_per_run: int) -> None:
    """A study's inputs and per-run results (its chunks are made as they run) must fit in half the memory."""
    need = runs * (inputs_per_run + len(batch_engine.metrics_mod.METRIC_KEYS) + 2) * 8
    try:
        have = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (OSError, ValueError, AttributeError):
        have = 2**36
    if need > have // 2:
        raise StudyError(
            f"{what}: the per-run inputs and results alone need {need / 2**30:.3g} GiB, more than half this "
            f"machine's memory ({have / 2**30:.3g} GiB); split the study"
        )


def monte_carlo_study(
    profile: Profile,
    shift: str | None,
    maneuver,
    n_steps: int,
    runs: int,
    tolerances: dict[str, float] | None = None,
    *,
    seed: int = 0,
) -> tuple[dict[str, np.ndarray], BatchStudy]:
    """`(samples, study)`: the sampled tooth phase and parameters (name -> (N,) or (N, k)), and the batched
    study that runs them (any size: the engine makes the inputs chunk by chunk)."""
    if runs < 1:
        raise StudyError(f"--monte-carlo {runs}: must be at least 1")
    _check_memory(f"--monte-carlo {runs}", runs, 1 + sum(int(np.size(profile.parameters[n])) for n in tolerances or {}))
    rng = np.random.default_rng(seed)
    tolerances = tolerances or {}
    base = sim_input(profile, shift)
    samples: dict[str, np.ndarray] = {"operating.tooth_phase": rng.uniform(0.0, 1.0, runs)}
    for name, rel in tolerances.items():
        spec = profile.param_set[name]
        nominal = np.asarray(profile.parameters[name], np.float64)
        factor = 1.0 + rel * rng.uniform(-1.0, 1.0, (runs,) + nominal.shape)
        samples[name] = np.clip(nominal * factor, spec.lower, spec.upper)
    params = {k: np.asarray(v, np.float64) for k, v in base.params.items()}
    operating = {k: np.asarray(v, np.float64) for k, v in base.operating.items()}
    setup = np.asarray(setup_arrays(base.setup))

    def lanes_of(start: int, stop: int) -> batch_engine.Lanes:
        lanes = batch_engine.broadcast_lanes(params, operating, setup, stop - start)
        p, op = dict(lanes.params), dict(lanes.operating)
        for name in tolerances:
            p[name] = samples[name][start:stop]
        op["operating.tooth_phase"] = samples["operating.tooth_phase"][start:stop]
        return batch_engine.Lanes(p, op, lanes.setups)

    study = BatchStudy(base.kind, base.gate, base.dt, maneuver, n_steps, runs, lanes_of, "monte carlo")
    return samples, study


def monte_carlo(
    profile: Profile,
    shift: str | None,
    maneuver,
    n_steps: int,
    runs: int,
    tolerances: dict[str, float] | None = None,
    *,
    seed: int = 0,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """`(samples, metrics)`: the sampled tooth phase and parameters (name -> (N,) or (N, k)), and the metrics."""
    samples, study = monte_carlo_study(profile, shift, maneuver, n_steps, runs, tolerances, seed=seed)
    return samples, run_study(study, progress=progress)


def distribution(values: np.ndarray) -> dict[str, float]:
    """mean, std, min, p5, p50, p95, max of the finite values (NaN when none)."""
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {k: math.nan for k in ("mean", "std", "min", "p5", "p50", "p95", "max")}
    return {
        "mean": float(v.mean()),
        "std": float(v.std()),
        "min": float(v.min()),
        "p5": float(np.percentile(v, 5)),
        "p50": float(np.percentile(v, 50)),
        "p95": float(np.percentile(v, 95)),
        "max": float(v.max()),
    }


@dataclass(frozen=True)
class SweepAxis:
    name: str
    values: np.ndarray


def parse_sweep(items: Sequence[str], profile: Profile) -> list[SweepAxis]:
    """`--sweep NAME=START:STOP:N` (repeatable, a full grid): scalar model parameters or operating values."""
    from profiles import section_of

    axes = []
    for item in items:
        name, sep, text = item.partition("=")
        name = name.strip()
        parts = text.split(":")
        if not sep or len(parts) != 3:
            raise StudyError(f"--sweep {item!r}: expected NAME=START:STOP:N (e.g. sync.cone_mu=0.08:0.12:5)")
        section = section_of(profile.kind, name)
        if section != "parameters" and name not in OPERATING_PARAMS:
            raise StudyError(
                f"--sweep {name}: not a model parameter or operating value of a {profile.kind} profile"
                f"{profile.param_set.suggest(name)}"
            )
        spec = profile.param_set[name] if section == "parameters" else None
        if spec is not None and (spec.shape != () or spec.choices is not None):
            raise StudyError(f"--sweep {name}: a {'table' if spec.shape else 'choice'}; sweep a scalar value")
        try:
            start, stop, count = float(parts[0]), float(parts[1]), int(parts[2])
        except ValueError:
            raise StudyError(f"--sweep {item!r}: START and STOP must be numbers and N a whole number") from None
        if not (math.isfinite(start) and math.isfinite(stop)):
            raise StudyError(f"--sweep {name}: START and STOP must be finite (got {parts[0]}:{parts[1]})")
        if count < 1 or (count > 1 and start == stop):
            raise StudyError(f"--sweep {name}: empty range {parts[0]}:{parts[1]}:{parts[2]} (N >= 1, START != STOP)")
        _check_memory(f"--sweep {name}", count * math.prod(a.values.size for a in axes), len(axes) + 1)
        values = np.linspace(start, stop, count)
        for v in (values[0], values[-1]):  # each end checked like a --set before any run
            profile.with_values({name: float(v)}, "--sweep")
        axes.append(SweepAxis(name, values))
    seen = [a.name for a in axes]
    for name in seen:
        if seen.count(name) > 1:
            raise StudyError(f"--sweep {name}: given twice")
    return axes


def sweep_study(
    profile: Profile,
    shift: str | None,
    axes: list[SweepAxis],
    maneuver_for: Callable[[SimInput], object],
    n_steps: int,
) -> tuple[dict[str, np.ndarray], BatchStudy]:
    """`(points, study)`: every grid point's values (name -> (N,)) and the batched study that runs them. Each
    point is validated like a `--set` when its chunk is made; the manoeuvre is built for the first point (a sweep
    varies the shift, not the driver)."""
    grids = np.meshgrid(*[a.values for a in axes], indexing="ij")
    points = {a.name: g.reshape(-1) for a, g in zip(axes, grids, strict=True)}
    total = next(iter(points.values())).size

    def sim_at(i: int) -> SimInput:
        return sim_input(profile.with_values({k: float(v[i]) for k, v in points.items()}, "--sweep"), shift)

    first = sim_at(0)
    maneuver = maneuver_for(first)
    sims_of = sims_lanes(_LazySims(sim_at, total))
    study = BatchStudy(first.kind, first.gate, first.dt, maneuver, n_steps, total, sims_of, "sweep")
    return points, study


class _LazySims(Sequence):
    """The runs of a sweep, made when a chunk asks for them (a grid of millions is never held at once)."""

    def __init__(self, sim_at: Callable[[int], SimInput], total: int):
        self._sim_at, self._total = sim_at, total

    def __len__(self) -> int:
        return self._total

    def __getitem__(self, index):
        if isinstance(index, slice):
            return [self._sim_at(i) for i in range(*index.indices(self._total))]
        return self._sim_at(index)


def sweep(
    profile: Profile,
    shift: str | None,
    axes: list[SweepAxis],
    maneuver_for: Callable[[SimInput], object],
    n_steps: int,
    *,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """`(points, metrics)`: every grid point's values (name -> (N,)) and its metrics (see `sweep_study`)."""
    points, study = sweep_study(profile, shift, axes, maneuver_for, n_steps)
    return points, run_study(study, progress=progress)
