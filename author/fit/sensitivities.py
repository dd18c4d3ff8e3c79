"""Sensitivities of one shift: the derivative of every smooth metric with respect to every fittable parameter.

By forward-mode differentiation of the whole shift (`physics.smooth_metrics`), reported as elasticities
`(p / m) dm/dp` (a table counts as one parameter: all its knots scaled together). Sorted, they say which
parameters matter for the second load, the sync force and the shift time. The parameters go
`SENSITIVITY_CHUNK` at a time, here or as Ray tasks (`author.fit.cluster.sensitivity_on_ray`), in the same
chunks (`tangent_chunks`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physics.simulate import SimInput, setup_arrays
from physics.smooth_metrics import SMOOTH_METRIC_KEYS
from profiles import Profile

from .progress import progress_bar
from .simulation import JACOBIAN_COMPILER_OPTIONS, columns_metrics, shift_columns

SENSITIVITY_CHUNK = 8
ELASTICITY_TRUST = 50.0  # a larger elasticity is a derivative through a chaotic trajectory, not a sensitivity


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


@partial(jax.jit, static_argnames=("kind", "names", "n_steps", "position"), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def metric_jvp(kind, names, params, gate, operating, setup, maneuver, n_steps, dt, position, tangents):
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
    chunks = tangent_chunks(n)
    setup = setup_arrays(sim.setup)
    scaled = np.zeros((len(SMOOTH_METRIC_KEYS), n))
    values = None
    bar = progress_bar(len(chunks), "sensitivity", progress)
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
                on_chunk(idx[-1] + 1, n)
    finally:
        bar.close()
    return Sensitivity(SMOOTH_METRIC_KEYS, list(names), values, scaled)
