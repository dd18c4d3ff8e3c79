"""Shift-quality metrics that are smooth functions of the parameters, computed from a recorded trace.

`physics.metrics` counts samples of the discrete phase signal, so its durations move in whole steps and
have zero derivative. The metrics here are built only from continuous signals, so JAX derivatives
(sensitivities, metric terms of a fit) agree with finite differences:

- **events** are interpolated threshold crossings of continuous signals: the time between the two samples
  where the signal passes the level, by linear interpolation (`crossing_time`); it moves continuously with
  the parameters instead of jumping by a step;
- **windows** between two event times weigh each sample by the share of its step that lies inside
  (`window`), so a window edge that moves by part of a step changes integrals and peaks by part of a sample;
- **peaks** are soft: the mean of the samples weighted by `exp(F / SOFT_FORCE_N)` inside the window
  (`soft_peak`), within about `SOFT_FORCE_N` of the largest sample and smooth where the largest sample
  changes.

Inputs are one shift's samples at the model step: time `t` (n,) s, knob position `x` (n,) m (positive
towards the target gear), knob force `force` (n,) N (what the hand applies, positive towards the target
gear), synchronizer slip `slip` (n,) rad/s, blocker-ring and dog-tooth axial forces `ring`, `dog` (n,) N
(the simulation signals `slip_speed_rad_s`, `ring_axial_force_N`, `dog_axial_force_N`), and the knob's
nominal end position `knob_end` m (`ModelKind.knob_end`).

Events (each the first crossing after the previous event):

- `t_move`: the knob has left its start by `START_TRAVEL_M`;
- `t_contact`: the ring axial force rises through `CONTACT_FORCE_N` (the sleeve meets the blocker chamfers);
- `t_synced`: the slip magnitude falls through `SYNC_SLIP_RAD_S`;
- `t_release`: the ring axial force falls back through `CONTACT_FORCE_N` (the ring has turned back);
- `t_end`: the knob reaches `knob_end` (in gear);
- `t_neutral`: the knob passes neutral (x = 0) on the way out of the old gear.

Metrics (`SMOOTH_METRIC_KEYS`; NaN when an event they need does not happen):

- `peak_sync_force_N`: soft peak of the force from `t_contact` to `t_synced + PEAK_MARGIN_S` (the peak often
  comes just as the ring lets go, a few ms after synchronization; the slip falls steadily through its threshold,
  while the ring force may flicker as the ring turns back);
- `sync_time_s`: `t_synced - t_contact`;
- `sync_impulse_Ns`: integral of the force from `t_contact` to `t_synced`;
- `release_dip_N`: soft minimum of the force from `t_release` to `t_end` (the dip after release);
- `engage_peak_N`: soft peak of the force from the (soft) time of that dip to `t_end`;
- `second_load_N`: `engage_peak_N - release_dip_N`, at least 0 (how far the force rises again at the dog
  teeth; compare `physics.metrics.second_load_N`);
- `shift_time_s`: `t_end - t_move`;
- `detent_out_peak_N`: soft peak of the force from the start to `t_neutral` (leaving the old gear; NaN
  for a shift from neutral);
- `sync_position_m`: knob position at `t_contact` (where the blocking wall stands, as the hand feels it);
- `end_position_m`: the knob's nominal position in gear, `knob_end` (the travel into gear; a parameter of the
  model rather than of the trace, so that it stays smooth where the trace after engagement is not).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from . import jaxconfig  # noqa: F401  (float64)

START_TRAVEL_M = 0.002
CONTACT_FORCE_N = 5.0
SYNC_SLIP_RAD_S = 1.0
PEAK_MARGIN_S = 0.010
SOFT_FORCE_N = 0.5

SMOOTH_METRIC_KEYS = (
    "peak_sync_force_N",
    "sync_time_s",
    "sync_impulse_Ns",
    "release_dip_N",
    "engage_peak_N",
    "second_load_N",
    "shift_time_s",
    "detent_out_peak_N",
    "sync_position_m",
    "end_position_m",
)


def crossing_time(t, signal, level, after=None):
    """First time after `after` (s) at which `signal` rises through `level`, interpolated between samples.

    Shapes: t (n,), signal (n,). Returns `(time, found)`; when there is no such crossing, `time` is the last
    sample time and `found` is False. For a falling crossing pass `-signal` and `-level`.
    """
    below = signal[:-1] < level
    above = signal[1:] >= level
    hit = below & above
    if after is not None:
        hit = hit & (t[1:] > after)
    found = jnp.any(hit)
    k = jnp.argmax(hit)  # index of the sample before the crossing
    s0, s1 = signal[k], signal[k + 1]
    span = jnp.where(found, s1 - s0, 1.0)
    frac = jnp.clip((level - s0) / span, 0.0, 1.0)
    time = t[k] + frac * (t[k + 1] - t[k])
    return jnp.where(found, time, t[-1]), found


def window(t, start, stop):
    """Weight (n,) in [0, 1] of each sample in [start, stop]: the share of its step that lies inside.

    Sample i stands for the step [t_i - dt/2, t_i + dt/2] (uniform steps).
    """
    dt = t[1] - t[0]
    rise = jnp.clip((t - start) / dt + 0.5, 0.0, 1.0)
    fall = jnp.clip((stop - t) / dt + 0.5, 0.0, 1.0)
    return rise * fall


def _soft_weights(values, weights, tau):
    top = jax.lax.stop_gradient(jnp.max(jnp.where(weights > 0.0, values, -jnp.inf)))
    top = jnp.where(jnp.isfinite(top), top, 0.0)
    inside = weights > 0.0
    e = weights * jnp.exp(jnp.where(inside, (values - jnp.where(inside, top, values)) / tau, -jnp.inf))
    total = jnp.sum(e)
    return e / jnp.where(total > 0.0, total, 1.0), total > 0.0


def soft_peak(values, weights, tau=SOFT_FORCE_N):
    """Smooth maximum of `values` (n,) inside `weights` (n,): their mean weighted by `weights * exp(v / tau)`.

    Within about `tau` below the largest value inside the window; NaN for an empty window.
    """
    p, ok = _soft_weights(values, weights, tau)
    return jnp.where(ok, jnp.sum(p * values), jnp.nan)


def soft_argpeak(t, values, weights, tau=SOFT_FORCE_N):
    """Time of the soft peak: the sample times weighted as in `soft_peak` (s); NaN for an empty window."""
    p, ok = _soft_weights(values, weights, tau)
    return jnp.where(ok, jnp.sum(p * t), jnp.nan)


def integral(t, values, weights):
    """Integral of `values` over a window given by `weights` (rectangle rule at the model step)."""
    return jnp.sum(values * weights) * (t[1] - t[0])


def events(t, x, slip, ring, knob_end):
    """Event times (s) and whether each happened: dict name -> (time, found). See the module docstring."""
    x0 = x[0]
    t_move = crossing_time(t, x - x0, START_TRAVEL_M)
    t_contact = crossing_time(t, ring, CONTACT_FORCE_N, t_move[0])
    t_synced = crossing_time(t, -jnp.abs(slip), -SYNC_SLIP_RAD_S, t_contact[0])
    t_release = crossing_time(t, -ring, -CONTACT_FORCE_N, t_synced[0])
    t_end = crossing_time(t, x, knob_end, t_release[0])
    t_neutral = crossing_time(t, x, 0.0)
    return {
        "t_move": t_move,
        "t_contact": (t_contact[0], t_contact[1] & t_move[1]),
        "t_synced": (t_synced[0], t_synced[1] & t_contact[1]),
        "t_release": (t_release[0], t_release[1] & t_synced[1] & t_contact[1]),
        "t_end": (t_end[0], t_end[1] & t_move[1]),
        "t_neutral": (t_neutral[0], t_neutral[1] & (x0 < 0.0)),
    }


def smooth_metrics(t, x, force, slip, ring, knob_end):
    """The metrics of `SMOOTH_METRIC_KEYS` of one shift, as a dict of scalars (NaN where an event is missing).

    Shapes: t, x, force, slip, ring (n,); knob_end scalar. Differentiable with respect to everything.
    """
    ev = events(t, x, slip, ring, knob_end)
    nan = jnp.nan
    t_contact, ok_contact = ev["t_contact"]
    t_synced, ok_synced = ev["t_synced"]
    t_release, ok_release = ev["t_release"]
    t_end, ok_end = ev["t_end"]
    t_move, ok_move = ev["t_move"]
    t_neutral, ok_neutral = ev["t_neutral"]

    peak = soft_peak(force, window(t, t_contact, t_synced + PEAK_MARGIN_S))
    impulse = integral(t, force, window(t, t_contact, t_synced))
    after = window(t, t_release, t_end)
    dip = -soft_peak(-force, after)
    t_dip = soft_argpeak(t, -force, after)
    engage = soft_peak(force, window(t, jnp.where(jnp.isfinite(t_dip), t_dip, t_release), t_end))
    detent = soft_peak(force, window(t, t[0], t_neutral))
    return {
        "peak_sync_force_N": jnp.where(ok_synced, peak, nan),
        "sync_time_s": jnp.where(ok_synced, t_synced - t_contact, nan),
        "sync_impulse_Ns": jnp.where(ok_synced, impulse, nan),
        "release_dip_N": jnp.where(ok_release & ok_end, dip, nan),
        "engage_peak_N": jnp.where(ok_release & ok_end, engage, nan),
        "second_load_N": jnp.where(ok_release & ok_end, jnp.maximum(engage - dip, 0.0), nan),
        "shift_time_s": jnp.where(ok_end & ok_move, t_end - t_move, nan),
        "detent_out_peak_N": jnp.where(ok_neutral, detent, nan),
        "sync_position_m": jnp.where(ok_contact, jnp.interp(t_contact, t, x), nan),
        "end_position_m": knob_end + 0.0 * x[0],
    }


def force_at_travel(x, force, grid):
    """Knob force at the first time the knob reaches each travel of `grid` (K,), interpolated: (K,) N.

    The force-over-travel curve of a shift, read where the knob first passes each position (so a knob that
    stands still while blocking contributes its force where it stands). A position the knob never reaches
    takes the force at the knob's furthest position.
    """

    def one(level):
        hit = (x[:-1] < level) & (x[1:] >= level)
        found = jnp.any(hit)
        k = jnp.argmax(hit)
        span = jnp.where(found, x[k + 1] - x[k], 1.0)
        frac = jnp.clip((level - x[k]) / span, 0.0, 1.0)
        at = force[k] + frac * (force[k + 1] - force[k])
        return jnp.where(found, at, force[jnp.argmax(x)])

    return jax.vmap(one)(grid)
