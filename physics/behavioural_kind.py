"""The behavioural kind: the feel model of `physics.behavioural`, on the rig and offline.

The behavioural model (`physics.behavioural`) already spans the whole gate, so the rig renders it as it is.
Offline, a shift A-B is driven along the gate path between the two gears: the manoeuvre moves one knob
coordinate `xi` from the old gear (-travel) to the new one (+travel); the shift position is
`x = -side_old * xi` before neutral and `x = side_new * xi` after it, and the select position moves from
the old plane to the new one while the knob crosses the neutral lane. The hand force along `xi` is the
shift force projected on that path; the select force is recorded as `hand_force_y_N`.

Quantities a behavioural model does not have (sleeve, countershaft, cone torque) are NaN in traces; the
gear speed is the virtual slip speed relative to the hub (hub speed 0).
"""

from __future__ import annotations

import jax.numpy as jnp

from . import behavioural as bh
from . import gate as gate_mod
from . import jaxconfig  # noqa: F401  (float64)
from .kind import ModelKind

RIG_SIGNAL_NAMES = (*bh.SIGNAL_NAMES, "hand_force_x_N", "hand_force_y_N")
SIM_SIGNAL_NAMES = (
    "sleeve_position_m",
    "countershaft_speed_rad_s",
    "gear_speed_rad_s",
    "hub_speed_rad_s",
    "slip_speed_rad_s",
    "cone_torque_Nm",
    "ring_axial_force_N",
    "dog_axial_force_N",
    "engaged_gear",
    "phase",
    "sync_progress",
    "second_bump_size",
    "shift_position_m",
    "select_position_m",
    "hand_force_x_N",
    "hand_force_y_N",
)


def _path(gate, setup, xi, v_xi):
    """Knob position and velocity on the gate for path coordinate xi (m, m/s); dx/dxi."""
    side_old, side_new = setup[7], setup[8]
    lane = gate["gate.lane_width"]
    before = xi < 0.0
    dx = jnp.where(before, -side_old, side_new)
    x = dx * xi
    u = jnp.clip((xi + lane) / (2.0 * lane), 0.0, 1.0)
    blend = u * u * (3.0 - 2.0 * u)
    y = setup[6] + (setup[5] - setup[6]) * blend
    du = jnp.where((xi > -lane) & (xi < lane), 6.0 * u * (1.0 - u) / (2.0 * lane), 0.0)
    vy = (setup[5] - setup[6]) * du * v_xi
    return jnp.stack([x, y, dx * v_xi, vy]), dx


def _path_step(p, gate, operating, state, lever, dt, setup):
    """One offline step along the shift path: the knob on the gate from `_path`, the hand force projected back."""
    knob, dx = _path(gate, setup, lever[0], lever[2])
    state, hand, sig = bh.step(p, gate, operating, state, knob, dt)
    phase = sig["phase"]
    wall = sig["blocking_force"]
    nan = jnp.full((), jnp.nan)
    signals = {
        "sleeve_position_m": nan,
        "countershaft_speed_rad_s": nan,
        "gear_speed_rad_s": sig["slip_speed"],
        "hub_speed_rad_s": jnp.zeros(()),
        "slip_speed_rad_s": sig["slip_speed"],
        "cone_torque_Nm": nan,
        "ring_axial_force_N": jnp.where((phase == 4.0) | (phase == 5.0), wall, 0.0),
        "dog_axial_force_N": jnp.where(phase == 7.0, wall + sig["second_bump_size"], 0.0),
        "engaged_gear": sig["engaged_gear"],
        "phase": phase,
        "sync_progress": sig["sync_progress"],
        "second_bump_size": sig["second_bump_size"],
        "shift_position_m": knob[0],
        "select_position_m": knob[1],
        "hand_force_x_N": hand[0],
        "hand_force_y_N": hand[1],
    }
    return state, jnp.stack([dx * hand[0], hand[1]]), signals


def _travel(p, gate, gear_code):
    x, _ = gate_mod.gear_position(gate, gear_code)
    del p
    return jnp.abs(x)


class BehaviouralKind(ModelKind):
    """The behavioural feel model: on the rig as it is, offline along the path of a shift."""

    signal_names = SIM_SIGNAL_NAMES
    needs_setup = True
    rig_signal_names = RIG_SIGNAL_NAMES
    rig_state_size = bh.N_STATE
    knob_mass_param = "knob.mass"

    def prepare(self, p):
        return p

    def step(self, p, gate, operating, state, lever, dt, setup):
        return _path_step(p, gate, operating, state, lever, dt, setup)

    def initial_state(self, p, gate, operating, setup):
        engaged = jnp.where(setup[2] < 0.0, setup[0], 0.0)
        return bh.init_state(p, gate, operating, engaged)

    def knob_start(self, p, gate, setup):
        return jnp.where(setup[2] < 0.0, -_travel(p, gate, setup[0]), 0.0)

    def knob_end(self, p, gate):
        """Path coordinate of the target gear: the end stop (the behavioural knob travel), at the plane's scale."""
        return p["end_stop.position"] + jnp.zeros(())

    def outer_mass(self, p):
        return p["knob.mass"] + jnp.zeros(())

    def vehicle_speed_in_gear(self, p, gear_code, input_speed):
        return None

    def rig_step(self, p, gate, operating, state, lever, dt):
        state, hand, sig = bh.step(p, gate, operating, state, lever, dt)
        signals = dict(sig)
        signals["hand_force_x_N"] = hand[0]
        signals["hand_force_y_N"] = hand[1]
        return state, hand, signals

    def rig_initial_state(self, p, gate, operating):
        return bh.init_state(p, gate, operating, 0)


KIND = BehaviouralKind()
