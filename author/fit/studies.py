"""Parameter studies of one shift: sensitivities by JAX, Monte Carlo over tooth phase and tolerances, sweeps.

- `sensitivity`: the derivative of every smooth metric (`physics.smooth_metrics`) with respect to every
  fittable model parameter, by forward-mode differentiation of the whole shift, reported as elasticities
  `(p / m) dm/dp` (a table counts as one parameter: all its knots scaled together). Sorted, they say which
  parameters matter for the second load, the sync force and the shift time.
- `monte_carlo`: N shifts with the initial tooth phase uniform over a pitch and each toleranced parameter
  uniform within `value * (1 +- rel)` (clipped to its range), seeded; metrics of `physics.metrics`
  (the discrete ones, e.g. the clash flag and the nibble count, belong here), their distribution and the
  probability of a clash.
- `sweep`: batched runs over a grid of parameter or operating values (`NAME=START:STOP:N`, several make a full
  grid), the "pre-processor" of seed 001; metrics of `physics.metrics` per point.

Batches are vmapped in chunks of fixed size (one compilation, padded last chunk) with a progress bar.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physics.maneuvers import RobotManeuver
from physics.metrics import METRIC_KEYS
from physics.models import model_kind
from physics.operating_params import OPERATING_PARAMS
from physics.simulate import SimInput, _run, _setup_arrays, sim_input
from physics.smooth_metrics import SMOOTH_METRIC_KEYS
from profiles import Profile
from profiles.errors import UserError

from .simulation import JACOBIAN_COMPILER_OPTIONS, columns_metrics, shift_columns

SENSITIVITY_CHUNK = 8
BATCH = 32
MAX_RUNS = 100_000


class StudyError(UserError):
    """A study request that cannot run: names the option and the cause."""


def _progress(total: int, desc: str, enabled: bool):
    from tqdm import tqdm

    return tqdm(total=total, desc=desc, file=sys.stderr, leave=False, disable=not enabled)


# --- sensitivity ---------------------------------------------------------------------------------------------


ELASTICITY_TRUST = 50.0  # a larger elasticity is a derivative through a chaotic trajectory, not a sensitivity


def sensitivity_names(profile: Profile) -> list[str]:
    """Every fittable model parameter of the profile's kind (the ones a derivative exists for)."""
    return [s.name for s in profile.param_set if s.fittable]


@partial(jax.jit, static_argnames=("kind", "names", "n_steps", "position"), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def _metric_jvp(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, tangents):
    """Smooth metrics at scale 1 and their derivatives along each row of `tangents` (k, len(names))."""

    def metrics_of(scales):
        p = dict(params)
        for i, name in enumerate(names):
            p[name] = params[name] * scales[i]
        cols = shift_columns(kind, p, gate, operating, setup, maneuver, n_steps, dt, position)
        m = columns_metrics(kind, p, gate, {k: v[None] for k, v in cols.items()}, dt)
        return jnp.stack([m[k][0] for k in SMOOTH_METRIC_KEYS])

    ones = jnp.ones(len(names))
    values, derivs = jax.vmap(lambda t: jax.jvp(metrics_of, (ones,), (t,)))(tangents)
    return values[0], derivs


@dataclass
class Sensitivity:
    """Sensitivities of one shift. `derivative[i, j]` = dm_i / ds_j for a scale s_j on parameter j (at 1)."""

    metrics: tuple[str, ...]
    names: list[str]
    values: np.ndarray  # (M,) metric values
    scaled: np.ndarray  # (M, P) dm/ds: the change of the metric per unit relative change of the parameter

    def elasticity(self) -> np.ndarray:
        """(p / m) dm/dp = (dm/ds) / m; NaN where the metric is 0 or missing."""
        m = self.values[:, None]
        return np.where(np.isfinite(m) & (m != 0), self.scaled / np.where(m != 0, m, 1.0), np.nan)

    def trusted(self) -> np.ndarray:
        """(M, P) bool: a finite elasticity of at most `ELASTICITY_TRUST` in size. A shift whose trajectory is
        chaotic for tangents (a library profile's chattering ring) gives derivatives of 1e8 to 1e22 instead:
        those entries are flagged, not printed as numbers."""
        el = self.elasticity()
        return np.isfinite(el) & (np.abs(np.nan_to_num(el, nan=np.inf)) <= ELASTICITY_TRUST)

    def rows(self, profile: Profile) -> list[dict[str, object]]:
        """One row per (metric, parameter), each metric's trusted parameters sorted by |elasticity|, largest
        first, then the untrusted ones (`trusted` False: their elasticity is no measure of anything)."""
        el = self.elasticity()
        ok = self.trusted()
        out = []
        for i, metric in enumerate(self.metrics):
            order = sorted(range(len(self.names)), key=lambda j: (not ok[i, j], -abs(el[i, j]) if ok[i, j] else 0.0))
            for j in order:
                value = np.asarray(profile.parameters[self.names[j]], np.float64)
                scalar = value.shape == ()
                out.append(
                    {
                        "metric": metric,
                        "metric_value": float(self.values[i]),
                        "parameter": self.names[j],
                        "value": float(value) if scalar else "table",
                        # per unit of the parameter for a scalar; per unit scale of all knots for a table
                        "derivative": float(self.scaled[i, j] / value)
                        if scalar and value != 0
                        else float(self.scaled[i, j]),
                        "elasticity": float(el[i, j]),
                        "trusted": bool(ok[i, j]),
                    }
                )
        return out


def sensitivity(
    profile: Profile,
    sim: SimInput,
    maneuver,
    n_steps: int,
    position: bool,
    *,
    names: Sequence[str] | None = None,
    progress: bool = True,
    on_chunk: Callable[[int, int], None] | None = None,
) -> Sensitivity:
    """Derivatives of every smooth metric with respect to every parameter of `names` (default: all fittable).

    The parameters go `SENSITIVITY_CHUNK` at a time; `on_chunk(done, total)` is called after each chunk (an
    exception raised there, such as a UI's stop, ends the study)."""
    names = tuple(names or sensitivity_names(profile))
    n = len(names)
    chunks = [list(range(i, min(i + SENSITIVITY_CHUNK, n))) for i in range(0, n, SENSITIVITY_CHUNK)]
    setup = _setup_arrays(sim.setup)
    scaled = np.zeros((len(SMOOTH_METRIC_KEYS), n))
    values = None
    bar = _progress(len(chunks), "sensitivity", progress)
    try:
        for idx in chunks:
            tangents = np.zeros((SENSITIVITY_CHUNK, n))
            for row, j in enumerate(idx):
                tangents[row, j] = 1.0
            value, derivs = _metric_jvp(
                sim.kind,
                names,
                sim.params,
                sim.gate,
                sim.operating,
                setup,
                maneuver,
                n_steps,
                sim.dt,
                position,
                jnp.asarray(tangents),
            )
            values = np.asarray(value)
            scaled[:, idx] = np.asarray(derivs)[: len(idx)].T
            bar.update(1)
            if on_chunk is not None:
                on_chunk(idx[-1] + 1, n)
    finally:
        bar.close()
    return Sensitivity(SMOOTH_METRIC_KEYS, list(names), values, scaled)


# --- batched runs (Monte Carlo, sweep) ---------------------------------------------------------------------


@partial(jax.jit, static_argnames=("kind", "n_steps"))
def _batch_metrics(kind, params, gate, operating, setups, maneuver, n_steps, dt):
    """`physics.metrics` of a batch: params and operating dicts and setups with a leading batch axis."""

    def one(p, op, setup):
        man = maneuver
        if isinstance(man, RobotManeuver):  # the robot starts where the knob rests (as in `simulation`)
            man = dataclasses.replace(man, start_m=model_kind(kind).knob_start(p, gate, setup))
        m, _, _ = _run(kind, p, gate, op, setup, man, n_steps, dt, False, False, 1)
        return m

    return jax.vmap(one)(params, operating, setups)


def run_batch(
    sims: Sequence[SimInput], maneuver, n_steps: int, *, progress: bool = True, desc: str = "runs", batch: int = BATCH
) -> dict[str, np.ndarray]:
    """`physics.metrics` of many shifts of one kind and gate (vmapped in chunks of `batch`): metric -> (N,)."""
    total = len(sims)
    out = {k: np.zeros(total) for k in METRIC_KEYS}
    kind, gate, dt = sims[0].kind, sims[0].gate, sims[0].dt
    bar = _progress(total, desc, progress)
    try:
        for start in range(0, total, batch):
            chunk = list(sims[start : start + batch])
            used = len(chunk)
            chunk += [chunk[-1]] * (batch - used)  # pad: one compiled batch size
            params = jax.tree.map(lambda *v: jnp.stack(v), *[s.params for s in chunk])
            operating = jax.tree.map(lambda *v: jnp.stack(v), *[s.operating for s in chunk])
            setups = jnp.stack([_setup_arrays(s.setup) for s in chunk])
            m = _batch_metrics(kind, params, gate, operating, setups, maneuver, n_steps, dt)
            for k in METRIC_KEYS:
                out[k][start : start + used] = np.asarray(m[k])[:used]
            bar.update(used)
    finally:
        bar.close()
    return out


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
    if not 1 <= runs <= MAX_RUNS:
        raise StudyError(f"--monte-carlo {runs}: must be between 1 and {MAX_RUNS}")
    rng = np.random.default_rng(seed)
    tolerances = tolerances or {}
    base = sim_input(profile, shift)
    samples: dict[str, np.ndarray] = {"operating.tooth_phase": rng.uniform(0.0, 1.0, runs)}
    for name, rel in tolerances.items():
        spec = profile.param_set[name]
        nominal = np.asarray(profile.parameters[name], np.float64)
        factor = 1.0 + rel * rng.uniform(-1.0, 1.0, (runs,) + nominal.shape)
        samples[name] = np.clip(nominal * factor, spec.lower, spec.upper)
    sims = []
    for i in range(runs):
        params = dict(base.params)
        for name in tolerances:
            params[name] = jnp.asarray(samples[name][i])
        operating = dict(base.operating)
        operating["operating.tooth_phase"] = jnp.asarray(samples["operating.tooth_phase"][i])
        sims.append(SimInput(base.kind, params, base.gate, operating, base.setup, base.dt))
    return samples, run_batch(sims, maneuver, n_steps, progress=progress, desc="monte carlo")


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
        if not 1 <= count <= MAX_RUNS or not (math.isfinite(start) and math.isfinite(stop)):
            raise StudyError(f"--sweep {item!r}: N must be between 1 and {MAX_RUNS}, START and STOP finite")
        axes.append(SweepAxis(name, np.linspace(start, stop, count)))
    if math.prod(a.values.size for a in axes) > MAX_RUNS:
        raise StudyError(f"--sweep: the grid has more than {MAX_RUNS} points")
    return axes


def sweep(
    profile: Profile,
    shift: str | None,
    axes: list[SweepAxis],
    maneuver_for: Callable[[SimInput], object],
    n_steps: int,
    *,
    progress: bool = True,
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """`(points, metrics)`: every grid point's values (name -> (N,)) and its metrics. Each point is validated
    like a `--set`; the manoeuvre is built for the first point (a sweep varies the shift, not the driver)."""
    grids = np.meshgrid(*[a.values for a in axes], indexing="ij")
    points = {a.name: g.reshape(-1) for a, g in zip(axes, grids, strict=True)}
    total = next(iter(points.values())).size
    sims = []
    for i in range(total):
        sims.append(sim_input(profile.with_values({k: float(v[i]) for k, v in points.items()}, "--sweep"), shift))
    maneuver = maneuver_for(sims[0])
    return points, run_batch(sims, maneuver, n_steps, progress=progress, desc="sweep")
