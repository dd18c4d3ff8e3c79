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

from . import jaxconfig  # noqa: F401  (float64)
from .contact import coulomb, dead_zone, dead_zone_weight, table, tooth_contact, wrap

# State layout.
X_S, V_S = 0, 1
TH_RA, W_RA, TH_RB, W_RB = 2, 3, 4, 5
TH_CS, W_CS = 6, 7
TH_1, W_1, Q_12, W_2, Q_23, W_3 = 8, 9, 10, 11, 12, 13
GEAR_A, GEAR_B = 14, 15  # gear codes of the plane's sides (data carried in the state: 0 none, 1..6, 7 R)
PHASES = 16  # 7 entries: dog-tooth phase of each gear (1..6, R) at zero shaft angles, fraction of a pitch
STATE_SIZE = 23
GOLDEN = 0.6180339887498949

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

RING_LUG_HZ = 800.0  # index-stop (lug) contact frequency on the ring inertia
RING_LUG_DAMPING_RATIO = 0.2
CONE_SLIP_EPS = 0.05  # rad/s, regularisation of the cone friction sign


def gear_index(code):
    """Gear code (1..6, 7 = R) to the index into the 7-entry gear tables; 0 (no gear) maps to 0."""
    return jnp.clip(code.astype(jnp.int32) - 1, 0, 6)


def _side(p, state, s, gear_code, th_r, w_r, w_hub, th_out):
    """Forces of one synchronizer side s (+1 towards +x, -1 towards -x).

    Returns axial force on the sleeve along +x, torque on the ring, torque on the idler gear, torque on
    the hub, plus signals.
    """
    present = (gear_code > 0.5).astype(jnp.float64)
    gi = gear_index(gear_code)
    phase = state[PHASES + gi]
    ratio = p["gearbox.ratios"][gi]
    cones = p["sync.cones"][gi]
    i_cm = p["gearbox.constant_mesh_ratio"]
    r_b = p["sync.blocker_radius"]
    pitch = 2.0 * jnp.pi * r_b / p["sync.teeth"]
    xi = s * state[X_S]  # travel towards this side's gear
    xi_rate = s * state[V_S]
    k, c = p["sync.contact_stiffness"], p["sync.contact_damping"]

    shape = p["sync.tip_shape"]
    land = jnp.where(shape == 1.0, p["sync.tip_size"], 0.0)
    radius = jnp.where(shape == 2.0, p["sync.tip_size"], 2.0e-5)
    # Blocker ring chamfers: the ring's gap centre sits on the sleeve tooth at ring angle 0.
    ring_ax, ring_tan, _ = tooth_contact(
        xi - p["sync.blocker_travel"], xi_rate, -r_b * th_r, -r_b * w_r, pitch, p["sync.tooth_thickness"],
        p["sync.chamfer_angle"], p["sync.flank_mu"], land, radius, k, c,
    )
    presync = table(p["sync.presync_position"], p["sync.presync_force"], xi)
    ring_press = -ring_ax + presync  # axial force pressing the ring on the cone, N (>= 0)

    # Cone friction: static above dynamic near zero slip (a smooth rational blend), sign regularised.
    w_gear = state[W_CS] * i_cm / ratio
    slip = w_gear - w_hub
    mu = p["sync.cone_mu"] * (1.0 + (p["sync.cone_mu_static_ratio"] - 1.0)
                              / (1.0 + (slip / p["sync.cone_stick_speed"]) ** 2))
    cone = cones * mu * ring_press * p["sync.cone_radius"] / jnp.sin(p["sync.cone_half_angle"])
    cone_torque = cone * jnp.tanh(slip / CONE_SLIP_EPS) * present  # on the ring, from the gear

    # Engagement (dog) teeth: the gear angle relative to the hub, modulo the pitch (seed 001's remainder).
    rel_angle = state[TH_CS] * i_cm / ratio - th_out
    offset = wrap(-(r_b * rel_angle + phase * pitch), pitch)
    dshape = p["sync.dog_tip_shape"]
    dland = jnp.where(dshape == 1.0, p["sync.dog_tip_size"], 0.0)
    dradius = jnp.where(dshape == 2.0, p["sync.dog_tip_size"], 2.0e-5)
    dog_ax, dog_tan, _ = tooth_contact(
        xi - p["sync.dog_travel"], xi_rate, offset, -r_b * slip, pitch, p["sync.dog_tooth_thickness"],
        p["sync.dog_chamfer_angle"], p["sync.flank_mu"], dland, dradius, k, c,
    )

    # Ring index stops (lugs in the hub) and drag.
    lug_k = p["sync.ring_inertia"] * (2.0 * jnp.pi * RING_LUG_HZ) ** 2
    lug_c = 2.0 * RING_LUG_DAMPING_RATIO * jnp.sqrt(lug_k * p["sync.ring_inertia"])
    gap = p["sync.index_travel"]
    lug = -lug_k * dead_zone(th_r, gap) - lug_c * w_r * dead_zone_weight(th_r, gap)
    ring_drag = -p["sync.ring_damping"] * w_r

    axial = s * (ring_ax + dog_ax - presync) * present
    # `tooth_contact` returns the tangential force on the sleeve along +offset (+u in the hub frame);
    # the ring's and the gear's teeth get the reaction.
    ring_torque = (cone_torque - ring_tan * r_b + lug + ring_drag) * present
    gear_torque = (-cone_torque - dog_tan * r_b) * present
    hub_torque = (-(lug + ring_drag) + (ring_tan + dog_tan) * r_b) * present
    signals = {
        "gear_speed": w_gear,
        "slip": slip,
        "cone_torque": cone_torque,
        "ring_axial": -ring_ax * present,
        "dog_axial": -dog_ax * present,
        "presync": presync * present,
        "in_gear": (xi > p["sync.dog_travel"] + 0.5 * (p["sync.engaged_travel"] - p["sync.dog_travel"])) & (present > 0),
        "phase": _phase(p, xi, -ring_ax, -dog_ax, slip, th_r, present),
    }
    return axial, ring_torque, gear_torque, hub_torque, ratio, signals


CONTACT_FORCE_THRESHOLD = 5.0  # N, a tooth contact counts as loaded above this
SYNC_SLIP_THRESHOLD = 1.0  # rad/s, synchronization counts as reached below this slip


def _phase(p, xi, ring_force, dog_force, slip, ring_angle, present):
    """Shift phase 1..8 of reference/physics.md section 2, seen from one side's synchronizer (0 if absent).

    From the side's own sleeve travel `xi` and contact forces: 2 neutral free travel, 3 pre-synchronization
    (strut zone and approach to the chamfers, ring indexed, no chamfer load), 4 blocking (chamfer loaded, slip
    above the threshold), 5 ring turn-back (chamfer loaded at low slip), 6 free fly (ring turned back or
    passed, no load), 7 engagement (dog tips reached, not yet through), 8 final travel. Phase 1 (leaving the old gear) is assigned by the caller from the other side.
    """
    presync_start = p["sync.presync_position"][1]
    ring_through = p["sync.blocker_travel"] + p["sync.tooth_thickness"] / jnp.tan(p["sync.chamfer_angle"])
    dog_through = p["sync.dog_travel"] + p["sync.dog_tooth_thickness"] / jnp.tan(p["sync.dog_chamfer_angle"])
    loaded = ring_force > CONTACT_FORCE_THRESHOLD
    turned_back = jnp.abs(ring_angle) < 0.5 * p["sync.index_travel"]
    free = (xi > ring_through) | ((xi > p["sync.blocker_travel"]) & turned_back)
    phase = jnp.select(
        [xi >= dog_through, (xi >= p["sync.dog_travel"]) | (dog_force > CONTACT_FORCE_THRESHOLD),
         loaded & (jnp.abs(slip) > SYNC_SLIP_THRESHOLD), loaded, free, xi > presync_start],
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


def derivatives(p, operating, state, lever):
    """Accelerations of every degree of freedom and the signals, for a knob state `lever` (4,).

    Returns `(acc, hand_force_x, signals)` where `acc` holds, at the velocity indices of the state, the
    time derivative of that velocity (all other entries 0).
    """
    x_k, v_k = lever[0], lever[2]
    ratio = p["linkage.ratio"]
    fd = p["driveline.final_drive"]
    w_hub = state[W_1] * fd
    th_out = state[TH_1] * fd

    # Spring-damper-backlash element between the outer linkage (at the sleeve) and the inner mass.
    d = x_k / ratio - state[X_S]
    d_rate = v_k / ratio - state[V_S]
    half_lash = 0.5 * p["linkage.backlash"]
    link = p["linkage.stiffness"] * dead_zone(d, half_lash) + p["linkage.damping"] * d_rate * dead_zone_weight(d, half_lash)

    ax_a, tr_a, tg_a, th_a, ratio_a, sig_a = _side(p, state, -1.0, state[GEAR_A], state[TH_RA],
                                                   state[W_RA], w_hub, th_out)
    ax_b, tr_b, tg_b, th_b, ratio_b, sig_b = _side(p, state, 1.0, state[GEAR_B], state[TH_RB],
                                                   state[W_RB], w_hub, th_out)

    travel = p["sync.engaged_travel"]
    end_stop = -p["inner.end_stop_stiffness"] * dead_zone(state[X_S], travel)
    f_sleeve = (link + table(p["inner.detent_position"], p["inner.detent_force"], state[X_S])
                - p["inner.damping"] * state[V_S] - coulomb(p["inner.friction"], state[V_S], 5.0e-3)
                + ax_a + ax_b + end_stop)

    i_cm = p["gearbox.constant_mesh_ratio"]
    j_cs = p["gearbox.primary_inertia"] * i_cm * i_cm
    w_in = state[W_CS] * i_cm
    drag = i_cm * (coulomb(p["gearbox.drag_torque"], w_in, 1.0) + p["gearbox.drag_viscous"] * w_in)
    t_cs = tg_a * i_cm / ratio_a + tg_b * i_cm / ratio_b - drag

    j1, k1, j3 = driveline_constants(p)
    r = p["driveline.wheel_radius"]
    t12 = k1 * state[Q_12] + p["driveline.halfshaft_damping"] * (state[W_1] - state[W_2])
    t23 = p["driveline.tyre_stiffness"] * state[Q_23] + p["driveline.tyre_damping"] * (state[W_2] - state[W_3])
    preset = operating["operating.vehicle_speed"] / r
    hold = coulomb(p["driveline.hold_torque"], state[W_3] - preset, p["driveline.hold_slip_speed"])
    resist = coulomb(p["driveline.resistance_force"] * r, state[W_3], 0.1)

    acc = jnp.zeros(STATE_SIZE)
    acc = acc.at[V_S].set(f_sleeve / p["inner.mass"])
    acc = acc.at[W_RA].set(tr_a / p["sync.ring_inertia"])
    acc = acc.at[W_RB].set(tr_b / p["sync.ring_inertia"])
    acc = acc.at[W_CS].set(t_cs / j_cs)
    acc = acc.at[W_1].set(((th_a + th_b) * fd - t12) / j1)
    acc = acc.at[W_2].set((t12 - t23) / p["driveline.wheel_inertia"])
    acc = acc.at[W_3].set((t23 - hold - resist) / j3)

    hand = (link / (ratio * p["linkage.efficiency"])
            - table(p["linkage.outer_detent_position"], p["linkage.outer_detent_force"], x_k)
            + p["linkage.outer_damping"] * v_k + coulomb(p["linkage.outer_friction"], v_k, 1.0e-2))
    engaged = jnp.where(sig_b["in_gear"], state[GEAR_B], jnp.where(sig_a["in_gear"], state[GEAR_A], 0.0))
    # The phase of the shift towards B; leaving gear A is phase 1 while the sleeve is still in its dog teeth.
    leaving = -state[X_S] > p["sync.dog_travel"]
    phase = jnp.where(leaving & (state[GEAR_A] > 0.5), 1.0, sig_b["phase"])
    signals = {
        "sleeve_position_m": state[X_S],
        "sleeve_velocity_m_s": state[V_S],
        "countershaft_speed_rad_s": state[W_CS],
        "gear_speed_rad_s": sig_b["gear_speed"],
        "other_gear_speed_rad_s": sig_a["gear_speed"],
        "hub_speed_rad_s": w_hub,
        "slip_speed_rad_s": sig_b["slip"],
        "cone_torque_Nm": sig_b["cone_torque"],
        "ring_axial_force_N": sig_b["ring_axial"],
        "dog_axial_force_N": sig_b["dog_axial"],
        "presync_force_N": sig_b["presync"],
        "linkage_force_N": link,
        "ring_angle_rad": state[TH_RB],
        "vehicle_speed_m_s": state[W_3] * r,
        "engaged_gear": engaged,
        "phase": phase,
        "hand_force_x_N": hand,
    }
    return acc, hand, signals


_VEL_OF_POS = ((X_S, V_S), (TH_RA, W_RA), (TH_RB, W_RB), (TH_CS, W_CS), (TH_1, W_1))


def integrate(state, acc, dt):
    """Semi-implicit (symplectic) Euler: velocities first, then positions and twists with the new velocities."""
    new = state + acc * dt
    pos_idx = jnp.array([i for i, _ in _VEL_OF_POS] + [Q_12, Q_23])
    rates = jnp.stack([new[v] for _, v in _VEL_OF_POS] + [new[W_1] - new[W_2], new[W_2] - new[W_3]])
    return new.at[pos_idx].add(rates * dt)


def state_derivative(p, operating, state, lever):
    """Time derivative of the whole state (continuous form of `integrate`), for linearisation. Shape (STATE_SIZE,)."""
    acc, _, _ = derivatives(p, operating, state, lever)
    d = acc
    for i, v in _VEL_OF_POS:
        d = d.at[i].set(state[v])
    return d.at[Q_12].set(state[W_1] - state[W_2]).at[Q_23].set(state[W_2] - state[W_3])


def step(p, gate, operating, state, lever, dt):
    """One fixed step of the plane model. Shapes: state (STATE_SIZE,), lever (4,) -> (state, hand (2,), signals)."""
    del gate  # the select axis is added by the H-gate wrapper
    acc, hand_x, signals = derivatives(p, operating, state, lever)
    return integrate(state, acc, dt), jnp.stack([hand_x, 0.0]), signals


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

