"""The fit's residual vector: knob force over time and over travel, optional metric terms, per target and phase.

For every target t (weight w_t, sum W) and tooth phase p (P of them), with term weights c (`--terms`,
`author.fit.terms`):

- **time**: the mean knob force over each `TIME_STEP_S` (1 ms, `author.fit.sampling`) minus the target's over the
  same time, each weighted `sqrt(w_t / W * c_time / (P m))` for m windows. The window mean (rather than every
  tenth sample) keeps the chatter of an impact (backlash taken up, a contact closing) from aliasing into the
  residuals, where it would make them jump with the parameters;
- **travel**: the knob force where the knob first reaches each of `TRAVEL_POINTS` positions spread over the
  target's travel (`physics.smooth_metrics.force_at_travel`) minus the target's, weighted
  `sqrt(w_t / W * c_travel / (P K))`;
- **impulse** (optional): the running integral of the knob force over time, divided by `IMPULSE_TIME_S`, at the
  time samples; **work** (optional): the running integral of the force over the travel points, divided by
  `WORK_TRAVEL_M`. A feature that stands at another time or place changes these over the whole span in between,
  not only where it stands, which widens the basin of a far-off start;
- **metrics** (optional, profile targets): each smooth metric minus the target's, divided by its unit in
  `METRIC_UNITS` (1 N, 1 ms, 0.1 N s, 1 mm) and weighted `sqrt(w_t / W * c_metric / P)`.

So the loss (sum of squares) is in N^2: with c_time = 1 alone it is the mean square force error, and a metric
term of weight 1 counts an error of one unit like a force error of 1 N all along the trace. With `huber`
(delta in N) each force difference d enters as `sign(d) sqrt(rho(d))` with the Huber function rho
(d^2 inside delta, 2 delta |d| - delta^2 outside): a robust loss for outliers in measured data that
Gauss-Newton handles as a plain sum of squares. A metric whose event is missing in the fit (e.g. no
blocking at all) contributes 0; the force terms still see the difference.

Parameters and targets are data (a pytree) and the structure is a hashable `Layout`, so the jitted residual
and Jacobian compile once per structure and are shared by every fit of that structure.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physics.smooth_metrics import force_at_travel

from .sampling import cumulative_work, window_mean
from .simulation import JACOBIAN_COMPILER_OPTIONS, columns_metrics, phase_columns


@dataclass(frozen=True)
class TargetLayout:
    """Static structure of one target's residuals (hashable: part of the compiled function's key)."""

    kind: str
    n_steps: int
    position: bool
    stride: int
    time: bool
    travel: bool
    impulse: bool
    work: bool
    metrics: tuple[str, ...]
    huber: bool = False
    phase_mean: bool = False


@dataclass(frozen=True)
class Layout:
    """Static structure of a fit: free parameters (name, shape, section), targets, Huber on or off."""

    free: tuple[tuple[str, tuple[int, ...], str], ...]
    targets: tuple[TargetLayout, ...]
    huber: bool


def bounded_values(z, data):
    """The free values (n,) at unbounded variables z (n,): a logistic map into each range, log-scaled where asked."""
    s = data["lo"] + (data["hi"] - data["lo"]) * jax.nn.sigmoid(z)
    return jnp.where(data["log"], jnp.exp(jnp.where(data["log"], s, 0.0)), s)


def _huber(d, delta):
    inner = jnp.maximum(2.0 * delta * jnp.abs(d) - delta * delta, delta * delta)
    return jnp.where(jnp.abs(d) <= delta, d, jnp.sign(d) * jnp.sqrt(inner))


def candidate(theta, layout: Layout, td):
    """The model values `(params, gate)` of one target's data `td` with the free values `theta` (n,) put in."""
    params, gate = dict(td["params"]), dict(td["gate"])
    i = 0
    for name, shape, section in layout.free:
        size = int(np.prod(shape)) if shape else 1
        value = theta[i] if not shape else theta[i : i + size].reshape(shape)
        (params if section == "parameters" else gate)[name] = value
        i += size
    return params, gate


def simulation_args(tl, td, params, gate) -> tuple:
    """The arguments of `phase_columns` and `phase_columns_and_metrics` for one target (layout `tl`, data `td`)."""
    return (
        tl.kind,
        params,
        gate,
        td["operating"],
        td["setup"],
        td["maneuver"],
        td["phases"],
        tl.n_steps,
        td["dt"],
        tl.position,
    )


def residual_columns(tl: TargetLayout) -> tuple[str, ...]:
    """The trace columns (`author.fit.simulation.COLUMNS`) that `columns_residuals` reads for a target."""
    return ("x", "force", "slip", "ring") if tl.metrics else ("x", "force")


def target_residuals(tl: TargetLayout, td, params, gate):
    """One target's residuals (see the module docstring) for the model values `params`, `gate`: (m_t,)."""
    return columns_residuals(tl, td, phase_columns(*simulation_args(tl, td, params, gate)), params, gate)


def columns_residuals(tl: TargetLayout, td, cols, params, gate):
    """One target's residuals (m_t,) from its simulated columns `cols` (`author.fit.simulation.COLUMNS`, each
    (P, n_steps), one row per tooth phase of `td["phases"]`) at the model values `params`, `gate`."""
    parts = []
    if tl.phase_mean:  # the phases' mean force (a smoothed trace) against the target's first phase
        d = jnp.mean(window_mean(cols["force"], tl.stride), axis=0) - td["time_target"][0]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["time_w"] * td["time_wv"])
        if tl.impulse:  # an edge that moves in time changes the running integral over the whole span after it
            impulse = jnp.cumsum(jnp.mean(cols["force"], axis=0))[:: tl.stride][: tl.n_steps // tl.stride] * td["dt"]
            parts.append((impulse - td["impulse_target"][0]) * td["impulse_w"] * td["time_wv"])
        if tl.travel:
            at = jnp.mean(jax.vmap(force_at_travel, in_axes=(0, 0, None))(cols["x"], cols["force"], td["grid"]), 0)
            d = at - td["travel_target"][0]
            parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["travel_w"])
        return jnp.concatenate([p.reshape(-1) for p in parts])
    if tl.time:
        d = window_mean(cols["force"], tl.stride) - td["time_target"]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["time_w"])
    if tl.impulse:
        impulse = jnp.cumsum(cols["force"], axis=-1)[:, :: tl.stride][:, : tl.n_steps // tl.stride] * td["dt"]
        parts.append((impulse - td["impulse_target"]) * td["impulse_w"])
    if tl.travel or tl.work:
        at = jax.vmap(force_at_travel, in_axes=(0, 0, None))(cols["x"], cols["force"], td["grid"])
    if tl.travel:
        d = at - td["travel_target"]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["travel_w"])
    if tl.work:
        parts.append((cumulative_work(at, td["grid"]) - td["work_target"]) * td["work_w"])
    if tl.metrics:
        m = columns_metrics(tl.kind, params, gate, cols, td["dt"])
        values = jnp.stack([m[k] for k in tl.metrics], axis=-1)
        d = values - td["metric_target"]
        parts.append(jnp.where(jnp.isfinite(d), d, 0.0) * td["metric_w"])
    return jnp.concatenate([p.reshape(-1) for p in parts])


def residuals(z, data, layout: Layout):
    """The residual vector (see the module docstring) at unbounded variables z (n,)."""
    theta = bounded_values(z, data)
    parts = []
    for tl, td in zip(layout.targets, data["targets"], strict=True):
        params, gate = candidate(theta, layout, td)
        parts.append(target_residuals(tl, td, params, gate))
    return jnp.concatenate(parts)


@partial(jax.jit, static_argnames=("layout",))
def residuals_jit(z, data, layout: Layout):
    return residuals(z, data, layout)


@partial(jax.jit, static_argnames=("layout",), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def residuals_and_tangents(z, tangents, data, layout: Layout):
    """`(r, J @ tangents.T)`: the residuals (m,) and their derivatives (m, k) along each of the k rows of
    `tangents` (k, n), in one forward-mode pass (the k tangents ride along the simulation's single loop)."""
    r, columns = jax.vmap(lambda t: jax.jvp(lambda v: residuals(v, data, layout), (z,), (t,)), out_axes=(None, 1))(
        tangents
    )
    return r, columns
