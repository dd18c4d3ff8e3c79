"""The simulation a fit and a study differentiate: one shift (or a batch over tooth phases) as trace columns.

A thin layer over `physics.simulate.run_shift_loop` (the same jitted driver `shiftfeel simulate` uses), with scan
unrolling 1 (a forward-mode Jacobian compiles and runs several times faster than with unrolling 8:
docs/performance.md, "Fitting and studies") and one rule for the robot driver: the robot starts where the
simulated knob rests, so a parameter that moves the knob's rest position (lever ratio, sleeve travel) does
not preload the robot's spring; its target position stays where the manoeuvre puts it.
"""

from __future__ import annotations

import dataclasses
from functools import partial

import jax
import jax.numpy as jnp

from physics import model_kind
from physics.maneuvers import RobotManeuver
from physics.simulate import run_shift_loop
from physics.smooth_metrics import smooth_metrics

COLUMNS = ("x", "force", "slip", "ring", "dog", "phase")
_SIGNALS = {"slip": "slip_speed_rad_s", "ring": "ring_axial_force_N", "dog": "dog_axial_force_N", "phase": "phase"}
# XLA's CPU compiler hands a matrix product with 8 or more columns to a library kernel (YNNPACK). Under n
# tangents (a Jacobian: `jax.vmap` of `jax.jvp`) the model's gear selections (`pick @ ...` in physics/physical.py,
# (2, 7) by (7,)) become (2, 7) by (7, n) products, and a loop whose body holds a library kernel runs kernel by
# kernel instead of as one compiled function (physics/jaxconfig.py), about four times slower (docs/performance.md).
# Without the library the products are compiled in line like the rest.
JACOBIAN_COMPILER_OPTIONS = {"xla_cpu_experimental_ynn_fusion_type": ""}


def shift_columns(kind, params, gate, operating, setup, maneuver, n_steps, dt, position, columns=COLUMNS):
    """One shift's trace columns (`columns` of `COLUMNS`, each (n_steps,)): knob position m, knob force N, slip
    rad/s, ring and dog axial forces N, phase code. `maneuver`: a manoeuvre pytree, or `(x, v, a)` arrays when
    `position` (the knob follows them). Only the signals among `columns` are recorded."""
    model = model_kind(kind)
    if isinstance(maneuver, RobotManeuver):
        maneuver = dataclasses.replace(maneuver, start_m=model.knob_start(params, gate, setup))
    keys = [k for k in _SIGNALS if k in columns]
    record = True if len(keys) == len(_SIGNALS) else tuple(_SIGNALS[k] for k in keys)
    _, (rows, _), _ = run_shift_loop(kind, params, gate, operating, setup, maneuver, n_steps, dt, record, position, 1)
    names = model.signal_names if record is True else record
    out = {"x": rows[:, 0], "force": rows[:, 2]}
    for key in keys:
        out[key] = rows[:, 4 + names.index(_SIGNALS[key])]
    return {k: v for k, v in out.items() if k in columns}


def phase_columns(kind, params, gate, operating, setup, maneuver, phases, n_steps, dt, position):
    """`shift_columns` for each initial tooth phase of `phases` (P,) (vmapped): each column (P, n_steps)."""

    def one(phase):
        op = dict(operating)
        op["operating.tooth_phase"] = phase
        return shift_columns(kind, params, gate, op, setup, maneuver, n_steps, dt, position)

    return jax.vmap(one)(phases)


def lane_columns(kind, params, gate, operating, setup, maneuver, n_steps, dt, position, columns=COLUMNS):
    """`shift_columns` of a lane-last batch (`physics.lanes`; the kind's `lane_last`): every leaf of `params`,
    `operating` and `setup` (SETUP_SIZE, lanes) with the lane as its trailing axis, `gate` and `maneuver` shared
    (a robot starts, per lane, where that lane's knob rests). Each column (lanes, n_steps), without `jax.vmap`."""
    lanes = jnp.shape(setup)[-1]
    if position:  # the knob's motion, per lane: the step reads the knob as a per-lane scalar
        maneuver = tuple(jnp.broadcast_to(jnp.asarray(a)[:, None], (jnp.shape(a)[0], lanes)) for a in maneuver)
    cols = shift_columns(kind, params, gate, operating, setup, maneuver, n_steps, dt, position, columns)
    return {k: v.T for k, v in cols.items()}


def columns_metrics(kind, params, gate, cols, dt):
    """Smooth metrics (`physics.smooth_metrics`) of columns with a leading phase axis: each metric (P,)."""
    knob_end = model_kind(kind).knob_end(params, gate)
    n = cols["x"].shape[-1]
    t = dt * jnp.arange(n)
    return jax.vmap(lambda x, f, s, r: smooth_metrics(t, x, f, s, r, knob_end))(
        cols["x"], cols["force"], cols["slip"], cols["ring"]
    )


@partial(jax.jit, static_argnames=("kind", "n_steps", "position"))
def phase_columns_and_metrics(kind, params, gate, operating, setup, maneuver, phases, n_steps, dt, position):
    """Jitted `phase_columns` plus their smooth metrics: `(columns, metrics)`."""
    cols = phase_columns(kind, params, gate, operating, setup, maneuver, phases, n_steps, dt, position)
    return cols, columns_metrics(kind, params, gate, cols, dt)
