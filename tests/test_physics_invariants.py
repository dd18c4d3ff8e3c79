"""Physics invariants of the physical model (docs/physics.md section 1), checked on the JAX model."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physics import physical as ph
from physics.maneuvers import ForceManeuver, PositionManeuver
from physics.simulate import sim_input, simulate
from physics.stability import eigen_report
from physics.synchronizer import SYNC_SLIP_THRESHOLD

# Friction and drag off, vehicle held by the preset friction: the conditions of the analytic relations.
IDEAL = {
    "gearbox.drag_torque": 0.0,
    "gearbox.drag_viscous": 0.0,
    "inner.friction": 0.0,
    "linkage.outer_friction": 0.0,
}


@pytest.fixture(scope="module")
def ideal(default_profile):
    return default_profile.with_values(IDEAL)


def _constant_force_sync(profile, push):
    """Sync under a constant axial force: from the moment the ring press reaches the push (knob force times
    ratio and efficiency; the linkage needs a moment to take it up) to the end of blocking.

    Returns (measured time s, slip at its start rad/s, analytic time s, sync impulse at the knob N s).
    """
    sim = sim_input(profile, "1-2")
    trace = simulate(sim, ForceManeuver(push_force_N=push), 1.0)
    c, p = trace.columns, profile.parameters
    axial = push * p["linkage.ratio"] * p["linkage.efficiency"]
    blocking = np.flatnonzero(c["phase"] == 4)
    press = c["ring_axial_force_N"] + c["presync_force_N"]
    start = blocking[np.argmax(press[blocking] >= 0.98 * axial)]
    held = np.arange(start, blocking[-1] + 1)
    assert np.all(np.abs(press[held] / axial - 1.0) < 0.03), "axial force not constant while blocking"
    gear = trace.setup.gear_b
    j_r = p["gearbox.primary_inertia"] * p["gearbox.ratios"][gear - 1] ** 2
    dw = abs(c["slip_speed_rad_s"][start]) - SYNC_SLIP_THRESHOLD
    torque = p["sync.cones"][gear - 1] * p["sync.cone_mu"] * axial * p["sync.cone_radius"]
    analytic = j_r * dw * math.sin(p["sync.cone_half_angle"]) / torque
    return held.size * sim.dt, dw, analytic, trace.metrics["sync_impulse_Ns"]


@pytest.mark.parametrize("push", [60.0, 120.0])
def test_sync_time_matches_analytic(ideal, push):
    measured, _, analytic, _ = _constant_force_sync(ideal, push)
    assert measured == pytest.approx(analytic, rel=0.03)


def test_doubling_push_halves_sync_time_and_keeps_impulse(ideal):
    t_low, dw_low, _, impulse_low = _constant_force_sync(ideal, 60.0)
    t_high, dw_high, _, impulse_high = _constant_force_sync(ideal, 120.0)
    # Twice the force synchronizes the same slip in half the time (each run is scaled to the slip it starts from).
    assert t_high / dw_high == pytest.approx(0.5 * t_low / dw_low, rel=0.03)
    assert impulse_high == pytest.approx(impulse_low, rel=0.03)


def _blocks(profile, push):
    """Whether the ring held the sleeve until synchronization: slip when the sleeve passes the ring."""
    sim = sim_input(profile, "1-2")
    trace = simulate(sim, ForceManeuver(push_force_N=push), 0.6)
    phase = trace.columns["phase"]
    passed = np.flatnonzero(phase >= 6)
    assert passed.size > 0
    return abs(trace.columns["slip_speed_rad_s"][passed[0]]) < 2.0 * SYNC_SLIP_THRESHOLD


@pytest.mark.parametrize("angle_deg, blocks", [(57.5, True), (42.0, False)])
def test_blocking_does_not_depend_on_push_force(ideal, angle_deg, blocks):
    p = ideal.parameters
    # A flatter chamfer is longer along the shaft: the dog teeth move back by as much, so the sleeve still passes
    # the blocker chamfers before it meets them (the profile validator's synchronizer geometry).
    past_ring = p["sync.blocker_travel"] + p["sync.tooth_thickness"] / math.tan(math.radians(angle_deg))
    dog = max(float(p["sync.dog_travel"]), past_ring + 2e-4)
    shift = dog - float(p["sync.dog_travel"])
    profile = ideal.with_values(
        {
            "sync.chamfer_angle": math.radians(angle_deg),
            "sync.dog_travel": dog,
            "sync.engaged_travel": float(p["sync.engaged_travel"]) + shift,
        }
    )
    p = profile.parameters
    # Locking safety T_c / T_i from geometry alone (docs/physics.md section 1).
    t_c = p["sync.cone_mu"] * p["sync.cone_radius"] / math.sin(p["sync.cone_half_angle"])
    tb, mu_b = math.tan(p["sync.chamfer_angle"]), p["sync.flank_mu"]
    t_i = p["sync.blocker_radius"] * (1 - mu_b * tb) / (tb + mu_b)
    assert (t_c / t_i > 1.0) == blocks
    assert _blocks(profile, 50.0) == blocks
    assert _blocks(profile, 150.0) == blocks


def test_synchronizers_of_a_plane_mirror_each_other(ideal):
    sim = sim_input(ideal, "1-2")
    p, op = ph.prepare(sim.params), sim.operating
    rng = np.random.default_rng(3)
    for _ in range(20):
        s = ph.PlaneState.from_flat(ph.initial_state(p, op, 1.0, 2.0, 0.0, 300.0, 7.0, 0.3))
        ring_angles, ring_rates = rng.uniform(-0.06, 0.06, 2), rng.uniform(-1, 1, 2)
        s = s._replace(
            sleeve_position=jnp.asarray(rng.uniform(-0.0095, 0.0095)),
            sleeve_velocity=jnp.asarray(rng.uniform(-0.1, 0.1)),
            ring_angle_a=jnp.asarray(ring_angles[0]),
            ring_angle_b=jnp.asarray(ring_angles[1]),
            ring_rate_a=jnp.asarray(ring_rates[0]),
            ring_rate_b=jnp.asarray(ring_rates[1]),
            tooth_phases=jnp.asarray(rng.uniform(0, 1, 7)),
            gear_a=jnp.asarray(2.0),  # the same gear on both sides: an exact mirror image
            gear_b=jnp.asarray(2.0),
        )
        lever = np.array([rng.uniform(-0.06, 0.06), 0.0, rng.uniform(-0.3, 0.3), 0.0])
        m = s._replace(
            sleeve_position=-s.sleeve_position,
            sleeve_velocity=-s.sleeve_velocity,
            ring_angle_a=s.ring_angle_b,
            ring_rate_a=s.ring_rate_b,
            ring_angle_b=s.ring_angle_a,
            ring_rate_b=s.ring_rate_a,
        )
        ml = lever * np.array([-1.0, 1.0, -1.0, 1.0])
        acc, hand, _ = ph.accelerations(p, op, s, jnp.asarray(lever))
        macc, mhand, _ = ph.accelerations(p, op, m, jnp.asarray(ml))
        # Detent and outer tables are symmetric by default; the mirrored state must give the mirrored forces.
        np.testing.assert_allclose(float(macc.sleeve), -float(acc.sleeve), rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(float(macc.ring_a), float(acc.ring_b), rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(float(macc.countershaft), float(acc.countershaft), rtol=1e-9, atol=1e-6)
        np.testing.assert_allclose(float(mhand), -float(hand), rtol=1e-9, atol=1e-6)


def test_zero_slip_gives_no_sync_peak(ideal):
    p = ideal.parameters
    # A shift N-2 with the input already turning at the speed of gear 2's idler: nothing to synchronize.
    v = float(ideal.operating["operating.vehicle_speed"])
    w_hub = v / p["driveline.wheel_radius"] * p["driveline.final_drive"]
    profile = ideal.with_values({"operating.neutral_input_speed": float(w_hub * p["gearbox.ratios"][1])})
    trace = simulate(sim_input(profile, "N-2"), ForceManeuver(push_force_N=80.0), 0.6)
    assert trace.metrics["sync_time_s"] == 0.0
    assert trace.metrics["peak_sync_force_N"] == 0.0
    assert np.nanmax(trace.columns["ring_axial_force_N"]) < 5.0


def test_cone_friction_work_matches_kinetic_energy(ideal):
    sim = sim_input(ideal, "1-2")
    trace = simulate(sim, ForceManeuver(push_force_N=80.0), 1.0)
    c = trace.columns
    work = float(np.sum(c["cone_torque_Nm"] * c["slip_speed_rad_s"]) * sim.dt)
    p = ideal.parameters
    j_r = p["gearbox.primary_inertia"] * p["gearbox.ratios"][1] ** 2
    dw0 = abs(c["slip_speed_rad_s"][0])
    assert work == pytest.approx(0.5 * j_r * dw0**2, rel=0.05)


def test_eigen_report_matches_two_mass_case_by_hand():
    m1, m2, k = 0.4, 1.3, 2.5e4

    def derivative(s):
        x1, x2, v1, v2 = s
        f = k * (x2 - x1)
        return jnp.stack([v1, v2, f / m1, -f / m2])

    report = eigen_report(derivative, jnp.zeros(4), 1e-4)
    expected = math.sqrt(k * (1 / m1 + 1 / m2)) / (2 * math.pi)
    assert report["highest_eigenfrequency_Hz"] == pytest.approx(expected, rel=1e-9)
    assert report["oscillation_bound_step_s"] == pytest.approx(0.25 / expected, rel=1e-9)
    assert report["ok"]


def test_sleeve_on_linkage_mode_in_the_model(ideal):
    """At 5 mm sleeve travel only the linkage holds the sleeve: its mode is sqrt(k / m)."""
    sim = sim_input(ideal, "1-2")
    p, op = sim.params, sim.operating
    start = ph.PlaneState.from_flat(ph.initial_state(p, op, 1.0, 2.0, 0.0, 300.0, 7.0, 0.3))
    s = start._replace(sleeve_position=jnp.asarray(0.005)).to_flat()
    x_knob = (0.005 + 0.5 * p["linkage.backlash"] + 2e-4) * p["linkage.ratio"]
    jac = jax.jacfwd(lambda st: ph.state_derivative(p, op, st, jnp.array([x_knob, 0.0, 0.0, 0.0])))(s)
    freqs = np.abs(np.linalg.eigvals(np.asarray(jac)).imag) / (2 * math.pi)
    expected = math.sqrt(float(p["linkage.stiffness"] / p["inner.mass"])) / (2 * math.pi)
    assert np.min(np.abs(freqs - expected)) / expected < 0.02


def test_derivative_matches_central_differences(ideal):
    sim = sim_input(ideal, "1-2")
    # Out of gear 1 into neutral along a smooth path: linkage, backlash, detents and the dog-teeth friction.
    t = np.arange(0.0, 0.25, sim.dt)
    u = np.clip(t / 0.2, 0, 1)
    x = -0.054 + 0.05 * u**2 * (3 - 2 * u)
    man = PositionManeuver.from_samples(t, x, sim.dt)
    names = ["linkage.stiffness", "linkage.outer_damping", "linkage.damping", "inner.damping", "linkage.efficiency"]
    from physics.simulate import position_arrays, run_shift_loop, setup_arrays

    arrays = position_arrays(man, sim.dt, len(t))
    setup = setup_arrays(sim.setup)

    def loss(scales):
        params = dict(sim.params)
        for i, n in enumerate(names):
            params[n] = sim.params[n] * scales[i]
        _, rows, _ = run_shift_loop(
            "physical", params, sim.gate, sim.operating, setup, arrays, len(t), sim.dt, True, True, 1
        )
        force = rows[0][:, 3]
        return jnp.mean(force**2) * 1e-3

    x0 = jnp.ones(len(names))
    grad = np.asarray(jax.jit(jax.grad(loss))(x0))
    f = jax.jit(loss)
    h = 1e-4
    for i in range(len(names)):
        e = np.zeros(len(names))
        e[i] = h
        fd = (float(f(x0 + e)) - float(f(x0 - e))) / (2 * h)
        assert grad[i] == pytest.approx(fd, rel=5e-3), names[i]
