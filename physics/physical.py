"""The physical shift model of one shift plane (seed 000 section 3, seed 001), in JAX.

Degrees of freedom (the fused state vector, float64, indices below):

- sleeve (inner mass: selector rail, fork, sleeve): position `x_s` from neutral (m), velocity;
- blocker ring of each synchronizer, side A (gear at -x) and side B (gear at +x): angle relative to the
  hub (rad), rate; it turns between its index stops;
- primary side: countershaft angle and speed; the idler of gear m turns at
  `w_cs * constant_mesh_ratio / ratio_m`, the inertia of clutch disc, input shaft and cluster is reflected;
- output side, at the wheels: gearbox output and final drive J1 (angle, speed), half-shaft twist, wheels
  J2 speed, tyre twist, vehicle J3 speed, with the switchable friction to the preset vehicle speed.

The knob (outer linkage) is an input: `lever = [x, y, vx, vy]` at the knob. The spring-damper-backlash
element couples the knob, through the lever ratio, to the sleeve. `hand_force` is the force the hand
applies at the knob (the drive renders the opposite; the outer mass is the manoeuvre's business).

Sign conventions: every synchronizer quantity of side s in {-1 (A), +1 (B)} is computed in the side's
own axial coordinate `s * x_s`, which makes the two synchronizers of a plane exact mirror images.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from .contact import coulomb, dead_zone, dead_zone_weight, smooth_sign, table, tooth_contact, wrap
from .gears import GOLDEN

# State layout.
X_S, V_S = 0, 1
TH_RA, W_RA, TH_RB, W_RB = 2, 3, 4, 5
TH_CS, W_CS = 6, 7
TH_1, W_1, Q_12, W_2, Q_23, W_3 = 8, 9, 10, 11, 12, 13
GEAR_A, GEAR_B = 14, 15  # gear codes of the plane's sides (data carried in the state: 0 none, 1..6, 7 R)
PHASES = 16  # 7 entries: dog-tooth phase of each gear (1..6, R) at zero shaft angles, fraction of a pitch
STATE_SIZE = 23

SIGNAL_NAMES = (
    "sleeve_position_m",
    "sleeve_velocity_m_s",
    "countershaft_speed_rad_s",
    "gear_speed_rad_s",
    "other_gear_speed_rad_s",
    "hub_speed_rad_s",
    "slip_speed_rad_s",
    "cone_torque_Nm",
    "ring_axial_force_N",
    "dog_axial_force_N",
    "presync_force_N",
    "linkage_force_N",
    "ring_angle_rad",
    "vehicle_speed_m_s",
    "engaged_gear",
    "phase",
    "hand_force_x_N",
)

CONE_SLIP_EPS = 0.05  # rad/s, regularisation of the cone friction sign
CONTACT_FORCE_THRESHOLD = 5.0  # N, a tooth contact counts as loaded above this
SYNC_SLIP_THRESHOLD = 1.0  # rad/s, synchronization counts as reached below this slip
POINTED_TIP_RADIUS = 2.0e-4  # m, edge radius of a "pointed" tip (and of a flat land's edges): keeps the contact normal
# from turning faster than the step can follow at tip-to-tip contact
SIDES = (-1.0, 1.0)  # side A (gear at -x), side B (gear at +x)


def gear_index(code):
    """Gear code (1..6, 7 = R) to the index into the 7-entry gear tables; 0 (no gear) maps to 0."""
    return jnp.clip(code.astype(jnp.int32) - 1, 0, 6)


def _tip(shape, size):
    """Flat land half-width and tip radius of a tip shape code (0 pointed, 1 flat, 2 rounded)."""
    return jnp.where(shape == 1.0, size, 0.0), jnp.where(shape == 2.0, size, POINTED_TIP_RADIUS)


def prepare(p):
    """Parameters plus the constants derived from them, computed once per run instead of once per step.

    The result is what `derivatives` and `step` read; derived entries start with an underscore.
    """
    c = dict(p)
    r_b = p["sync.blocker_radius"]
    c["_pitch"] = 2.0 * jnp.pi * r_b / p["sync.teeth"]
    land, radius = _tip(p["sync.tip_shape"], p["sync.tip_size"])
    dland, dradius = _tip(p["sync.dog_tip_shape"], p["sync.dog_tip_size"])
    # Contact rows: ring A, ring B, dog A, dog B.
    two = jnp.ones(2)
    c["_thickness"] = jnp.concatenate([two * p["sync.tooth_thickness"], two * p["sync.dog_tooth_thickness"]])
    c["_cot"] = jnp.concatenate([two / jnp.tan(p["sync.chamfer_angle"]), two / jnp.tan(p["sync.dog_chamfer_angle"])])
    c["_land"] = jnp.concatenate([two * land, two * dland])
    c["_radius"] = jnp.concatenate([two * radius, two * dradius])
    c["_travel"] = jnp.concatenate([two * p["sync.blocker_travel"], two * p["sync.dog_travel"]])
    c["_cone_gain"] = p["sync.cone_mu"] * p["sync.cone_radius"] / jnp.sin(p["sync.cone_half_angle"])
    j1, k1, j3 = driveline_constants(p)
    c["_j1"], c["_k1"], c["_j3"] = j1, k1, j3
    c["_j_cs"] = p["gearbox.primary_inertia"] * p["gearbox.constant_mesh_ratio"] ** 2
    c["_prepared"] = jnp.ones(())
    return c


def _phase(c, xi, ring_force, dog_force, slip, ring_angle, present):
    """Shift phase 1..8 of reference/physics.md section 2, seen from one side's synchronizer (0 if absent).

    From the side's own sleeve travel `xi` and contact forces: 2 neutral free travel, 3 pre-synchronization
    (strut zone and approach to the chamfers, ring indexed, no chamfer load), 4 blocking (chamfer loaded, slip
    above the threshold), 5 ring turn-back (chamfer loaded at low slip), 6 free fly (ring turned back or
    passed, no load), 7 engagement (dog tips reached, not yet through), 8 final travel. Phase 1 (leaving the
    old gear) is assigned by the caller from the other side.
    """
    presync_start = c["sync.presync_position"][1]
    ring_through = c["sync.blocker_travel"] + c["sync.tooth_thickness"] * c["_cot"][0]
    dog_through = c["sync.dog_travel"] + c["sync.dog_tooth_thickness"] * c["_cot"][2]
    loaded = ring_force > CONTACT_FORCE_THRESHOLD
    turned_back = jnp.abs(ring_angle) < 0.5 * c["sync.index_travel"]
    free = (xi > ring_through) | ((xi > c["sync.blocker_travel"]) & turned_back)
    phase = jnp.select(
        [
            xi >= dog_through,
            (xi >= c["sync.dog_travel"]) | (dog_force > CONTACT_FORCE_THRESHOLD),
            loaded & (jnp.abs(slip) > SYNC_SLIP_THRESHOLD),
            loaded,
            free,
            xi > presync_start,
        ],
        [8.0, 7.0, 4.0, 5.0, 6.0, 3.0],
        2.0,
    )
    return phase * present


def driveline_constants(p):
    """Effective output-side constants at the wheels: J1, half-shaft stiffness (propshaft in series), J3."""
    fd = p["driveline.final_drive"]
    k_prop = p["driveline.propshaft_stiffness"] * fd * fd
    k1 = 1.0 / (1.0 / p["driveline.halfshaft_stiffness"] + 1.0 / k_prop)
    j1 = p["driveline.output_inertia"] + p["driveline.propshaft_inertia"] * fd * fd
    r = p["driveline.wheel_radius"]
    j3 = p["driveline.vehicle_mass"] * r * r
    return j1, k1, j3


def derivatives(c, operating, state, lever):
    """Accelerations of every degree of freedom and the signals, for a knob state `lever` (4,).

    `c` is `prepare(params)`. Both synchronizers are computed at once as vectors over the sides (A, B) and
    their four tooth contacts (ring A, ring B, dog A, dog B) in one call, which keeps the step cheap.
    Returns `(acc, hand_force_x, signals)` where `acc` holds, at the velocity indices of the state, the time
    derivative of that velocity (all other entries 0).
    """
    x_k, v_k = lever[0], lever[2]
    ratio = c["linkage.ratio"]
    fd = c["driveline.final_drive"]
    w_hub = state[W_1] * fd
    th_out = state[TH_1] * fd
    r_b = c["sync.blocker_radius"]
    pitch = c["_pitch"]
    i_cm = c["gearbox.constant_mesh_ratio"]

    # Spring-damper-backlash element between the outer linkage (at the sleeve) and the inner mass.
    d = x_k / ratio - state[X_S]
    d_rate = v_k / ratio - state[V_S]
    half_lash = 0.5 * c["linkage.backlash"]
    link = c["linkage.stiffness"] * dead_zone(d, half_lash) + c["linkage.damping"] * d_rate * dead_zone_weight(
        d, half_lash
    )

    # Both synchronizers, as vectors over the sides (A, B).
    side = jnp.array(SIDES)
    gears = jnp.stack([state[GEAR_A], state[GEAR_B]])
    present = (gears > 0.5).astype(jnp.float64)
    gi = gear_index(gears)
    # Per-gear tables read through one-hot weights instead of gathers: vectorises under vmap.
    pick = (gi[:, None] == jnp.arange(7)[None, :]).astype(jnp.float64)  # (2, 7)
    gear_ratio = pick @ c["gearbox.ratios"]
    phase = pick @ state[PHASES : PHASES + 7]
    th_r = jnp.stack([state[TH_RA], state[TH_RB]])
    w_r = jnp.stack([state[W_RA], state[W_RB]])
    xi = side * state[X_S]
    xi_rate = side * state[V_S]
    w_gear = state[W_CS] * i_cm / gear_ratio
    slip = w_gear - w_hub
    rel_angle = state[TH_CS] * i_cm / gear_ratio - th_out
    dog_offset = wrap(-(r_b * rel_angle + phase * pitch), pitch)

    axial, tangential, _ = tooth_contact(
        jnp.concatenate([xi, xi]) - c["_travel"],
        jnp.concatenate([xi_rate, xi_rate]),
        jnp.concatenate([-r_b * th_r, dog_offset]),
        jnp.concatenate([-r_b * w_r, -r_b * slip]),
        pitch,
        c["_thickness"],
        c["_cot"],
        c["sync.flank_mu"],
        c["_land"],
        c["_radius"],
        c["sync.contact_stiffness"],
        c["sync.contact_damping"],
    )
    ring_ax, dog_ax = axial[:2], axial[2:]
    ring_tan, dog_tan = tangential[:2], tangential[2:]
    presync = table(c["sync.presync_position"], c["sync.presync_force"], xi)
    ring_press = -ring_ax + presync  # axial force pressing each ring on its cone, N

    # Cone friction: static above dynamic near zero slip (a smooth rational blend), sign regularised.
    cones = pick @ c["sync.cones"]
    mu_blend = 1.0 + (c["sync.cone_mu_static_ratio"] - 1.0) / (1.0 + (slip / c["sync.cone_stick_speed"]) ** 2)
    cone_torque = cones * c["_cone_gain"] * mu_blend * ring_press * smooth_sign(slip / CONE_SLIP_EPS) * present

    # Ring index stops (lugs in the hub) as ideal stops: while a ring is at a stop and pushed outwards the lug
    # takes the whole torque (the ring does not accelerate, the hub gets the reaction); arriving at a stop the
    # ring's outward speed is reset by `_ring_stops` after the step (an inelastic stop: no stiff lug mode, and
    # no energy stored in a lug spring that could fling the ring back).
    ring_drag = -c["sync.ring_damping"] * w_r
    # `tooth_contact` returns the tangential force on the sleeve along +offset (+u in the hub frame);
    # the ring's and the gear's teeth get the reaction.
    net = cone_torque - ring_tan * r_b + ring_drag
    outward = jnp.sign(th_r)
    at_stop = (jnp.abs(th_r) >= c["sync.index_travel"]) & (net * outward > 0.0)
    lug = jnp.where(at_stop, -net, 0.0)
    ring_torque = (net + lug) * present
    gear_torque = (-cone_torque - dog_tan * r_b) * present
    hub_torque = jnp.sum((-(lug + ring_drag) + (ring_tan + dog_tan) * r_b) * present)
    sync_axial = jnp.sum(side * (ring_ax + dog_ax - presync) * present)

    travel = c["sync.engaged_travel"]
    end_stop = -c["inner.end_stop_stiffness"] * dead_zone(state[X_S], travel)
    f_sleeve = (
        link
        + table(c["inner.detent_position"], c["inner.detent_force"], state[X_S])
        - c["inner.damping"] * state[V_S]
        - coulomb(c["inner.friction"], state[V_S], 5.0e-3)
        + sync_axial
        + end_stop
    )

    w_in = state[W_CS] * i_cm
    drag = i_cm * (coulomb(c["gearbox.drag_torque"], w_in, 1.0) + c["gearbox.drag_viscous"] * w_in)
    t_cs = jnp.sum(gear_torque * i_cm / gear_ratio) - drag

    r = c["driveline.wheel_radius"]
    t12 = c["_k1"] * state[Q_12] + c["driveline.halfshaft_damping"] * (state[W_1] - state[W_2])
    t23 = c["driveline.tyre_stiffness"] * state[Q_23] + c["driveline.tyre_damping"] * (state[W_2] - state[W_3])
    preset = operating["operating.vehicle_speed"] / r
    hold = coulomb(c["driveline.hold_torque"], state[W_3] - preset, c["driveline.hold_slip_speed"])
    resist = coulomb(c["driveline.resistance_force"] * r, state[W_3], 0.1)

    zero = jnp.zeros(())
    ring_acc = ring_torque / c["sync.ring_inertia"]
    # Accelerations at the velocity indices, zero elsewhere; built by stacking (no scatter in the hot loop).
    acc = jnp.concatenate(
        [
            jnp.stack(
                [
                    zero,
                    f_sleeve / c["inner.mass"],
                    zero,
                    ring_acc[0],
                    zero,
                    ring_acc[1],
                    zero,
                    t_cs / c["_j_cs"],
                    zero,
                    (hub_torque * fd - t12) / c["_j1"],
                    zero,
                    (t12 - t23) / c["driveline.wheel_inertia"],
                    zero,
                    (t23 - hold - resist) / c["_j3"],
                ]
            ),
            jnp.zeros(STATE_SIZE - 14),
        ]
    )

    hand = (
        link / (ratio * c["linkage.efficiency"])
        - table(c["linkage.outer_detent_position"], c["linkage.outer_detent_force"], x_k)
        + c["linkage.outer_damping"] * v_k
        + coulomb(c["linkage.outer_friction"], v_k, 1.0e-2)
    )
    half_in = c["sync.dog_travel"] + 0.5 * (travel - c["sync.dog_travel"])
    in_gear = (xi > half_in) & (present > 0.5)
    engaged = jnp.where(in_gear[1], gears[1], jnp.where(in_gear[0], gears[0], 0.0))
    # The phase of the shift towards B; leaving gear A is phase 1 while the sleeve is still in its dog teeth.
    phase_b = _phase(c, xi[1], -ring_ax[1], -dog_ax[1], slip[1], th_r[1], present[1])
    shift_phase = jnp.where((xi[0] > c["sync.dog_travel"]) & (present[0] > 0.5), 1.0, phase_b)
    signals = {
        "sleeve_position_m": state[X_S],
        "sleeve_velocity_m_s": state[V_S],
        "countershaft_speed_rad_s": state[W_CS],
        "gear_speed_rad_s": w_gear[1],
        "other_gear_speed_rad_s": w_gear[0],
        "hub_speed_rad_s": w_hub,
        "slip_speed_rad_s": slip[1],
        "cone_torque_Nm": cone_torque[1],
        "ring_axial_force_N": -ring_ax[1] * present[1],
        "dog_axial_force_N": -dog_ax[1] * present[1],
        "presync_force_N": presync[1] * present[1],
        "linkage_force_N": link,
        "ring_angle_rad": state[TH_RB],
        "vehicle_speed_m_s": state[W_3] * r,
        "engaged_gear": engaged,
        "phase": shift_phase,
        "hand_force_x_N": hand,
    }
    return acc, hand, signals


# Position rates as `NEXT * v[k + 1] + PREV * v[k - 1]` at every state index k (one elementwise expression, which
# XLA fuses into one loop): d(position) = the velocity after it; d(q12) = w1 - w2, d(q23) = w2 - w3 at the twists.
_NEXT = np.zeros(STATE_SIZE)
_NEXT[[X_S, TH_RA, TH_RB, TH_CS, TH_1]] = 1.0
_NEXT[[Q_12, Q_23]] = -1.0
_PREV = np.zeros(STATE_SIZE)
_PREV[[Q_12, Q_23]] = 1.0
_RING_ANGLE = np.isin(np.arange(STATE_SIZE), (TH_RA, TH_RB))
_RING_RATE = np.isin(np.arange(STATE_SIZE), (W_RA, W_RB))


def _rates(v):
    """Time derivatives of the positions and twists from the velocities in `v` (STATE_SIZE,), 0 at every other
    index (the velocities themselves change by the accelerations)."""
    return _NEXT * jnp.roll(v, -1) + _PREV * jnp.roll(v, 1)


def integrate(state, acc, dt):
    """Semi-implicit (symplectic) Euler: velocities first, then positions and twists with the new velocities."""
    new = state + acc * dt
    return new + _rates(new) * dt


def state_derivative(p, operating, state, lever):
    """Time derivative of the whole state (continuous form of `integrate`), for linearisation. Shape (STATE_SIZE,)."""
    acc, _, _ = derivatives(prepare(p), operating, state, lever)
    return acc + _rates(state)


def _ring_stops(c, state):
    """Project the rings back onto their index stops after a step, zeroing outward speed (inelastic stop).

    Elementwise over the whole state (the angle of a ring rate's ring sits just before it), so it fuses with the
    integration into one loop.
    """
    limit = c["sync.index_travel"]
    angle = jnp.roll(state, 1)  # at a ring rate's index: its ring's angle
    stopped = _RING_RATE & (jnp.abs(angle) > limit) & (state * jnp.sign(angle) > 0.0)
    clipped = jnp.where(_RING_ANGLE, jnp.clip(state, -limit, limit), state)
    return jnp.where(stopped, 0.0, clipped)


def step(c, gate, operating, state, lever, dt):
    """One fixed step of the plane model. `c` = `prepare(params)`.

    Shapes: state (STATE_SIZE,), lever (4,) -> (state, hand (2,), signals).
    """
    del gate  # the select axis is added by the H-gate wrapper
    acc, hand_x, signals = derivatives(c, operating, state, lever)
    return _ring_stops(c, integrate(state, acc, dt)), jnp.stack([hand_x, 0.0]), signals


def initial_state(p, operating, gear_a, gear_b, engaged_side, input_speed, vehicle_speed, phase_b):
    """State at the start of a shift on a plane with gears (A at -x, B at +x).

    `engaged_side` -1: in gear A (sleeve at the end stop, gear A's dog teeth centred on the sleeve teeth);
    0: neutral. `input_speed` (rad/s) when the clutch opens; `vehicle_speed` (m/s) sets the output side;
    `phase_b`: gear B's dog-tooth phase (fraction of a pitch); the other gears get phases spread from it by
    the golden ratio.
    """
    del operating
    w_wheel = vehicle_speed / p["driveline.wheel_radius"]
    codes = jnp.arange(1.0, 8.0)
    phases = phase_b + GOLDEN * (codes - gear_b)
    phases = phases - jnp.floor(phases)
    phases = jnp.where((codes == gear_a) & (engaged_side < 0.0), 0.0, phases)
    state = jnp.zeros(STATE_SIZE)
    state = state.at[X_S].set(engaged_side * p["sync.engaged_travel"])
    state = state.at[W_CS].set(input_speed / p["gearbox.constant_mesh_ratio"])
    state = state.at[W_1].set(w_wheel).at[W_2].set(w_wheel).at[W_3].set(w_wheel)
    state = state.at[GEAR_A].set(gear_a).at[GEAR_B].set(gear_b)
    return state.at[PHASES : PHASES + 7].set(phases)


def hub_speed_at(p, vehicle_speed):
    """Output shaft (hub) speed at a vehicle speed, rad/s."""
    return vehicle_speed / p["driveline.wheel_radius"] * p["driveline.final_drive"]


def cone_torque_per_newton(p, gear_code):
    """Cone torque per axial newton of a gear's synchronizer, n mu R / sin(alpha), N m / N."""
    gi = gear_index(jnp.asarray(gear_code))
    return p["sync.cones"][gi] * p["sync.cone_mu"] * p["sync.cone_radius"] / jnp.sin(p["sync.cone_half_angle"])
