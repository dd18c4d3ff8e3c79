"""Sensitivities of one shift: the derivative of every smooth metric with respect to every fittable parameter.

By forward-mode differentiation of the whole shift (`physics.smooth_metrics`), reported as elasticities
`(p / m) dm/dp` (a table counts as one parameter: all its knots scaled together). Sorted, they say which
parameters matter for the second load, the sync force and the shift time. The parameters go
`SENSITIVITY_CHUNK` at a time, here or as Ray tasks (`author.fit.cluster.sensitivity_on_ray`), in the same
chunks (`tangent_chunks`).

Every entry is checked against central differences of the same metric at two relative steps (`FD_STEPS`,
all of them vmapped lanes of one compiled shift, `difference_check`). A shift whose trajectory is chaotic for
tangents (a lightly damped blocker ring chatters) has tangents of 1e8 to 1e22 while the metric itself moves
smoothly at the scale of a percent; where it does not move smoothly, no number describes it. So each entry is
one of `STATUSES`:

- `tangent`: both differences agree with each other and with the tangent (within `AGREE_REL`): the tangent;
- `difference`: the differences agree with each other but not with the tangent: the difference is the
  sensitivity, the tangent is not;
- `chaotic`: the two differences disagree (or are not finite, or beyond `ELASTICITY_TRUST`): not a number;
- `no event`: the metric is missing (NaN) or zero in this shift: no elasticity exists;
- `unchecked`: no difference check was run (a `Sensitivity` built from tangents alone): not shown.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physics import batch as batch_engine
from physics.simulate import SimInput, setup_arrays
from physics.smooth_metrics import SMOOTH_METRIC_KEYS
from profiles import Profile

from .progress import progress_bar
from .simulation import JACOBIAN_COMPILER_OPTIONS, columns_metrics, shift_columns

SENSITIVITY_CHUNK = 8
ELASTICITY_TRUST = 50.0  # a larger elasticity is a derivative through a chaotic trajectory, not a sensitivity
# Relative steps of the two central differences. 1 % and 0.3 %: large enough to step over the ring's chatter
# (whose tangents explode), small enough that the curvature of a smooth metric moves a difference by well under
# 1 % (the truncation error goes with the step squared). Two steps a factor 3.3 apart that agree say the
# metric is smooth at that scale.
FD_STEPS = (1e-2, 3e-3)
AGREE_REL = 0.10  # two estimates of one elasticity agree within 10 % of the larger ...
AGREE_ABS = 1e-3  # ... or within 1e-3 (an elasticity that small is no measurable effect)
FD_CHUNK = 16  # lanes (scaled parameter sets) per compiled call of the difference check
STATUSES = ("tangent", "difference", "chaotic", "no event", "unchecked")


def tangent_chunks(n: int) -> list[tuple[list[int], np.ndarray]]:
    """The parameter chunks of a sensitivity of `n` parameters: (indices, unit tangents (SENSITIVITY_CHUNK, n))."""
    chunks = []
    for start in range(0, n, SENSITIVITY_CHUNK):
        idx = list(range(start, min(start + SENSITIVITY_CHUNK, n)))
        tangents = np.zeros((SENSITIVITY_CHUNK, n))
        for row, j in enumerate(idx):
            tangents[row, j] = 1.0
        chunks.append((idx, tangents))
    return chunks


def sensitivity_names(profile: Profile) -> list[str]:
    """Every fittable model parameter of the profile's kind (the ones a derivative exists for)."""
    return [s.name for s in profile.param_set if s.fittable]


def _metrics_at(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, scales):
    """Smooth metrics (`SMOOTH_METRIC_KEYS`, (M,)) of the shift with parameter `names[i]` scaled by `scales[i]`."""
    p = dict(params)
    for i, name in enumerate(names):
        p[name] = params[name] * scales[i]
    cols = shift_columns(kind, p, gate, operating, setup, maneuver, n_steps, dt, position)
    m = columns_metrics(kind, p, gate, {k: v[None] for k, v in cols.items()}, dt)
    return jnp.stack([m[k][0] for k in SMOOTH_METRIC_KEYS])


@partial(jax.jit, static_argnames=("kind", "names", "n_steps", "position"), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def metric_jvp(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, tangents):
    """Smooth metrics at scale 1 and their derivatives along each row of `tangents` (k, len(names))."""

    def metrics_of(scales):
        return _metrics_at(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, scales)

    ones = jnp.ones(len(names))
    values, derivs = jax.vmap(lambda t: jax.jvp(metrics_of, (ones,), (t,)))(tangents)
    return values[0], derivs


@partial(jax.jit, static_argnames=("kind", "names", "n_steps", "position"))
def scaled_metrics(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, scales):
    """Smooth metrics of the shift at each row of `scales` (L, len(names)) (vmapped lanes): (L, M)."""

    def one(row):
        return _metrics_at(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, row)

    return jax.vmap(one)(scales)


def difference_scales(n: int) -> np.ndarray:
    """The lanes of the difference check of `n` parameters, (4 n, n): for parameter j and step h of `FD_STEPS`,
    row `4 j + 2 k` scales it by 1 + h_k and row `4 j + 2 k + 1` by 1 - h_k (the others stay at 1)."""
    rows = np.ones((2 * len(FD_STEPS) * n, n))
    for j in range(n):
        for k, h in enumerate(FD_STEPS):
            rows[(2 * j + k) * 2, j] = 1.0 + h
            rows[(2 * j + k) * 2 + 1, j] = 1.0 - h
    return rows


def agree(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Whether two estimates of an elasticity agree: within `AGREE_REL` of the larger or `AGREE_ABS`; False
    where either is not finite."""
    with np.errstate(invalid="ignore"):
        close = np.abs(a - b) <= AGREE_REL * np.maximum(np.abs(a), np.abs(b)) + AGREE_ABS
    return np.isfinite(a) & np.isfinite(b) & close


@dataclass
class Sensitivity:
    """Sensitivities of one shift. `scaled[i, j]` = dm_i / ds_j for a scale s_j on parameter j (at 1)."""

    metrics: tuple[str, ...]
    names: list[str]
    values: np.ndarray  # (M,) metric values
    scaled: np.ndarray  # (M, P) dm/ds: the change of the metric per unit relative change of the parameter
    # (M, P, len(FD_STEPS)) central-difference elasticities at each step of FD_STEPS; None: not checked
    differences: np.ndarray | None = None

    def elasticity(self) -> np.ndarray:
        """(p / m) dm/dp = (dm/ds) / m by the tangent; NaN where the metric is 0 or missing."""
        m = self.values[:, None]
        with np.errstate(invalid="ignore", over="ignore"):
            return np.where(np.isfinite(m) & (m != 0), self.scaled / np.where(m != 0, m, 1.0), np.nan)

    def status(self) -> np.ndarray:
        """(M, P) str: each entry's `STATUSES` (see the module's docstring)."""
        el = self.elasticity()
        m = self.values[:, None]
        out = np.full(el.shape, "unchecked", dtype=object)
        if self.differences is not None:
            fd = self.differences
            bounded = np.all(np.abs(np.nan_to_num(fd, nan=np.inf)) <= ELASTICITY_TRUST, axis=-1)
            stable = agree(fd[..., 0], fd[..., -1]) & bounded
            out[:] = "chaotic"
            out[stable] = "difference"
            out[stable & agree(el, fd[..., -1])] = "tangent"
        out[np.broadcast_to(~(np.isfinite(m) & (m != 0)), el.shape)] = "no event"
        return out

    def shown(self) -> np.ndarray:
        """(M, P) the elasticity to print: the tangent where it is trusted, the central difference at the
        smaller step where only that is stable, NaN otherwise (not a number: flagged instead)."""
        st = self.status()
        out = np.full(st.shape, np.nan)
        out[st == "tangent"] = self.elasticity()[st == "tangent"]
        if self.differences is not None:
            out[st == "difference"] = self.differences[..., -1][st == "difference"]
        return out

    def trusted(self) -> np.ndarray:
        """(M, P) bool: the tangent agrees with stable central differences (`status` is `tangent`)."""
        return self.status() == "tangent"

    def rows(self, profile: Profile) -> list[dict[str, object]]:
        """One row per (metric, parameter), each metric's shown entries sorted by |shown elasticity|, largest
        first, then the flagged ones (`shown` None: their elasticity is no measure of anything). `elasticity`
        is the tangent's, `difference` the central difference at the smaller step, `status` says which holds."""
        el = self.elasticity()
        ok = self.trusted()
        st = self.status()
        shown = self.shown()
        diffs = self.differences if self.differences is not None else np.full((*el.shape, len(FD_STEPS)), np.nan)
        fd = diffs[..., -1]
        out = []
        for i, metric in enumerate(self.metrics):
            has = np.isfinite(shown[i])
            order = sorted(range(len(self.names)), key=lambda j: (not has[j], -abs(shown[i, j]) if has[j] else 0.0))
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
                        "difference": float(fd[i, j]),
                        "differences": [float(d) for d in diffs[i, j]],
                        "shown": float(shown[i, j]),
                        "status": str(st[i, j]),
                        "trusted": bool(ok[i, j]),
                    }
                )
        return out


def difference_check(
    sens: Sensitivity,
    sim: SimInput,
    maneuver,
    n_steps: int,
    position: bool,
    *,
    on_chunk: Callable[[int, int], None] | None = None,
) -> Sensitivity:
    """`sens` with its central differences (`differences`): every parameter scaled by 1 +- h for each h of
    `FD_STEPS`, `FD_CHUNK` lanes a compiled call (padded at scale 1), chunks on every core.
    `on_chunk(done, total)` after each chunk (an exception raised there ends the check)."""
    names = tuple(sens.names)
    n = len(names)
    scales = difference_scales(n)
    total = scales.shape[0]
    padded = np.ones((-(-total // FD_CHUNK) * FD_CHUNK, n))
    padded[:total] = scales
    setup = setup_arrays(sim.setup)
    out = np.full((padded.shape[0], len(sens.metrics)), np.nan)

    def run(start: int) -> tuple[int, np.ndarray]:
        rows = jnp.asarray(padded[start : start + FD_CHUNK])
        m = scaled_metrics(
            sim.kind, names, sim.params, sim.gate, sim.operating, setup, maneuver, n_steps, sim.dt, position, rows
        )
        return start, np.asarray(m)

    starts = list(range(0, padded.shape[0], FD_CHUNK))
    done = 0

    def gather(result: tuple[int, np.ndarray]) -> None:
        nonlocal done
        start, m = result
        out[start : start + FD_CHUNK] = m
        done += 1
        if on_chunk is not None:
            on_chunk(done, len(starts))

    gather(run(starts[0]))  # the first chunk alone: it compiles the program once
    workers = min(batch_engine.workers_for(), len(starts) - 1)
    if workers > 0:
        with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="sensitivity") as pool:
            for result in pool.map(run, starts[1:]):
                gather(result)
    lanes = out[:total].reshape(n, len(FD_STEPS), 2, -1)  # parameter, step, (+h, -h), metric
    steps = np.asarray(FD_STEPS)[None, :, None]
    m0 = sens.values[None, None, :]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        fd = (lanes[:, :, 0] - lanes[:, :, 1]) / (2 * steps) / np.where(m0 != 0, m0, np.nan)
    return dataclasses.replace(sens, differences=np.transpose(fd, (2, 0, 1)))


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

    The parameters go `SENSITIVITY_CHUNK` at a time, then the difference check (`difference_check`);
    `on_chunk(done, total)` is called after each chunk, with `total` twice the parameters (tangents, then
    differences; an exception raised there, such as a UI's stop, ends the study)."""
    names = tuple(names or sensitivity_names(profile))
    n = len(names)
    chunks = tangent_chunks(n)
    setup = setup_arrays(sim.setup)
    scaled = np.zeros((len(SMOOTH_METRIC_KEYS), n))
    values = None
    bar = progress_bar(2 * len(chunks), "sensitivity", progress)
    try:
        for idx, tangents in chunks:
            value, derivs = metric_jvp(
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
                on_chunk(idx[-1] + 1, 2 * n)
        sens = Sensitivity(SMOOTH_METRIC_KEYS, list(names), values, scaled)

        def checked(done: int, total: int) -> None:
            bar.update(len(chunks) * done // total - len(chunks) * (done - 1) // total)
            if on_chunk is not None:
                on_chunk(n + n * done // total, 2 * n)

        return difference_check(sens, sim, maneuver, n_steps, position, on_chunk=checked)
    finally:
        bar.close()
