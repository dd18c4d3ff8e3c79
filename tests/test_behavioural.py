"""The behavioural feel model: dynamic synchronization, clash and grind, second bump over the tooth phase,
per-gear tables, the curve, the library profiles, and finite forces for any lever state.

Force-driven pushes run as one `jax.lax.scan` over `step` with a knob mass integrated by semi-implicit Euler
along the shift axis (the select position held in a plane). Every jitted function takes the parameters as
packed vectors, so each compiles once for the module whatever the profile.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from physics import behavioural as B
from physics import gate as G
from physics.behavioural_params import BEHAVIOURAL_PARAMS as BP
from physics.gate_params import GATE_PARAMS as GP
from physics.gears import GOLDEN
from physics.operating_params import OPERATING_PARAMS as OP
from profiles import parse_profile, resolve_profile

DT = 1e-4
STEPS = 8000  # 0.8 s of pushing
HAND_DAMPING = 15.0  # the driver's arm on the knob, N s/m
LIBRARY = ("crisp-sport", "soft-comfort", "notchy-heavy", "presentation-demo")


class Case:
    """Packed parameter vectors of one feel: behavioural, gate, operating."""

    def __init__(self, params=None, gate=None, operating=None):
        self.p = jnp.asarray(BP.pack({**BP.defaults(), **(params or {})}))
        self.g = jnp.asarray(GP.pack({**GP.defaults(), **(gate or {})}))
        self.o = jnp.asarray(OP.pack({**OP.defaults(), **(operating or {})}))

    @classmethod
    def of_profile(cls, profile):
        return cls(profile.parameters, profile.gate, profile.operating)

    def values(self, name: str) -> float:
        for pset, vec in ((BP, self.p), (GP, self.g), (OP, self.o)):
            if name in pset:
                return np.asarray(pset.unpack(vec)[name])
        raise KeyError(name)

    def with_params(self, changes: dict[str, object]) -> Case:
        """A copy with some behavioural parameters changed."""
        new = Case()
        values = BP.unpack(np.asarray(self.p))
        new.p = jnp.asarray(BP.pack({**values, **{k: np.asarray(v, np.float64) for k, v in changes.items()}}))
        new.g, new.o = self.g, self.o
        return new


def _with(state, **fields):
    """A flat behavioural state with some fields set by name."""
    named = B.BehaviouralState.from_flat(state)
    return named._replace(**{k: jnp.asarray(v, jnp.float64) for k, v in fields.items()}).to_flat()


def _unpack(pv, gv, ov):
    return BP.unpack(pv), GP.unpack(gv), OP.unpack(ov)


@jax.jit
def _run(pv, gv, ov, forces, plane, engaged):
    """Knob from rest at the gear `engaged` (0: neutral) of the layout, y held at `plane`, pushed along x by
    `forces` (STEPS,) N through an arm with HAND_DAMPING. Returns x (STEPS,), hand force x (STEPS,), signals
    (dict of (STEPS,))."""
    p, g, o = _unpack(pv, gv, ov)
    y = G.plane_y(g, plane)
    x0, _ = G.gear_position(g, engaged)
    mass = p["knob.mass"]

    def body(carry, push):
        state, x, v = carry
        state, f, sig = B.step(p, g, o, state, jnp.stack([x, y, v, 0.0]), DT)
        v = v + DT * (push - HAND_DAMPING * v - f[0]) / mass
        return (state, x + DT * v, v), (x, f[0], sig)

    _, (xs, fs, sig) = jax.lax.scan(body, (B.init_state(p, g, o, engaged), x0, 0.0), forces)
    return xs, fs, sig


def run(case: Case, forces, plane=1, engaged=0):
    forces = np.broadcast_to(np.asarray(forces, np.float64), (STEPS,))
    xs, fs, sig = _run(case.p, case.g, case.o, jnp.asarray(forces), plane, engaged)
    return np.asarray(xs), np.asarray(fs), {k: np.asarray(v) for k, v in sig.items()}


@jax.jit
def _step(pv, gv, ov, state, lever):
    """One step from `state` at `lever`: new state, hand force (2,), signals."""
    return B.step(*_unpack(pv, gv, ov), state, lever, DT)


def _static(pv, gv, ov, state, lever):
    return _step(pv, gv, ov, state, lever)[1:]


SWEEP = 256  # every sweep is padded to this many points: one compilation
_sweep_padded = jax.jit(jax.vmap(lambda *a: _static(*a), in_axes=(None, None, None, 0, 0)))


def _sweep(pv, gv, ov, states, levers):
    n = states.shape[0]
    pad = (-n) % SWEEP
    states = jnp.concatenate([states, jnp.repeat(states[-1:], pad, axis=0)])
    levers = jnp.concatenate([levers, jnp.repeat(levers[-1:], pad, axis=0)])
    f, sig = [], []
    for i in range(0, n + pad, SWEEP):
        fi, si = _sweep_padded(pv, gv, ov, states[i : i + SWEEP], levers[i : i + SWEEP])
        f.append(fi)
        sig.append(si)
    return jnp.concatenate(f)[:n], {k: jnp.concatenate([s[k] for s in sig])[:n] for k in sig[0]}


@jax.jit
def _stiffness(pv, gv, ov, state, lever):
    """d(hand force)/d(knob position), (2, 2), as the renderer derives the local impedance."""

    def force(pos):
        return B.step(*_unpack(pv, gv, ov), state, jnp.concatenate([pos, lever[2:]]), DT)[1]

    return jax.jacfwd(force)(lever[:2])


def sync_numbers(case: Case, push: float, plane=1):
    """Wall contact, release and sync time (s), the hand's impulse push * t_sync and the wall's impulse (N s)."""
    xs, fs, sig = run(case, push, plane)
    contact = int(np.argmax(sig["blocking_force"] > 0.0))
    release = int(np.argmax(sig["sync_progress"] >= 1.0))
    assert contact > 0 and release > contact, "the push must reach the wall and release within the run"
    t_sync = (release - contact) * DT
    wall_impulse = float(np.sum(sig["blocking_force"][: release + 1]) * DT)
    return {
        "t_sync": t_sync,
        "hand_impulse": abs(push) * t_sync,
        "wall_impulse": wall_impulse,
        "xs": xs,
        "sig": sig,
        "contact": contact,
        "release": release,
    }


def test_sync_time_halves_when_the_push_doubles():
    case = Case()
    impulse = float(case.values("sync.impulse"))
    slow, fast = sync_numbers(case, 50.0), sync_numbers(case, 100.0)
    print(
        f"\nsync 50 N: {slow['t_sync'] * 1e3:.1f} ms, hand {slow['hand_impulse']:.3f} N s, wall {slow['wall_impulse']:.3f} N s;"
        f" 100 N: {fast['t_sync'] * 1e3:.1f} ms, hand {fast['hand_impulse']:.3f} N s, wall {fast['wall_impulse']:.3f} N s"
    )
    assert fast["t_sync"] / slow["t_sync"] == pytest.approx(0.5, rel=0.05)
    assert fast["hand_impulse"] == pytest.approx(slow["hand_impulse"], rel=0.05)
    for r in (slow, fast):
        assert r["wall_impulse"] == pytest.approx(impulse, rel=0.01)
        assert r["sig"]["engaged_gear"][-1] == 4  # plane 1 of 5+R, +x


def test_sync_blocks_until_the_impulse_is_delivered():
    case = Case()
    impulse, wall, k = (float(case.values(n)) for n in ("sync.impulse", "sync.position", "sync.wall_stiffness"))
    # 80 N for 50 ms against the wall, then a weaker 30 N: the wall holds until the impulse is complete.
    forces = np.full(STEPS, 80.0)
    first = sync_numbers(case, 80.0)
    forces[first["contact"] + 500 :] = 30.0
    xs, _, sig = run(case, forces)
    release = int(np.argmax(sig["sync_progress"] >= 1.0))
    blocked = slice(first["contact"], release)
    settled = slice(first["contact"] + 200, release)  # after the knob's arrival transient (20 ms)
    assert np.all(xs[blocked] < wall + 3.0 * 80.0 / k)
    assert np.all(xs[settled] < wall + 1.05 * 80.0 / k)
    assert np.all(sig["phase"][blocked][50:] == 4)
    delivered = np.sum(sig["blocking_force"][: release + 1]) * DT
    assert delivered == pytest.approx(impulse, rel=0.01)
    early = np.sum(sig["blocking_force"][: first["contact"] + 500]) * DT  # arrival and 50 ms at 80 N
    expected = 0.05 + (impulse - early) / 30.0  # the rest at 30 N
    assert (release - first["contact"]) * DT == pytest.approx(expected, rel=0.05)
    assert np.all(np.diff(sig["sync_progress"][: release + 1]) >= 0.0)
    # The virtual slip falls with the impulse delivered and is zero once synchronized.
    slip0 = float(case.values("sync.slip_speed"))
    assert sig["slip_speed"][blocked] == pytest.approx(slip0 * (1.0 - sig["sync_progress"][blocked]), abs=slip0 * 0.01)
    assert sig["slip_speed"][release + 1] == 0.0
    # After the release the knob goes on into gear.
    assert xs[-1] > float(case.values("end_stop.position")) - float(case.values("detent.in_gear_width"))


def test_per_gear_impulse_scale_sets_the_sync_of_that_gear():
    case = Case(params={"gear.impulse_scale": np.array([2.0, 1, 1, 1, 1, 1, 1])})
    first = sync_numbers(case, -80.0, plane=0)  # plane 0, -x: first gear
    second = sync_numbers(case, 80.0, plane=0)  # plane 0, +x: second gear
    assert first["wall_impulse"] == pytest.approx(2.0 * second["wall_impulse"], rel=0.01)
    assert first["sig"]["engaged_gear"][-1] == 1 and second["sig"]["engaged_gear"][-1] == 2


def test_early_release_clashes_and_grinds_until_the_speeds_converge():
    case = Case().with_params({"sync.release_fraction": 0.8})
    xs, fs, sig = run(case, 80.0)
    dog = float(case.values("second_bump.position") - 0.5 * case.values("second_bump.width"))
    grinding = (sig["phase"] == 7) & (sig["slip_speed"] > 0.0) & (sig["blocking_force"] > 0.0)
    assert grinding.sum() > 100  # > 10 ms at the dog teeth
    assert np.all(xs[grinding] > dog)
    slip = sig["slip_speed"][grinding]
    assert slip[0] == pytest.approx(0.2 * float(case.values("sync.slip_speed")), rel=0.02)
    assert np.all(np.diff(slip) <= 0.0)
    assert sig["engaged_gear"][-1] == 4
    # Static: the grind amplitude falls with the slip, its frequency is slip x teeth / 2 pi.
    p, g, o = _unpack(case.p, case.g, case.o)
    x = dog + 1e-3
    teeth = float(case.values("grind.teeth"))
    for q in (0.8, 0.9, 0.95):
        base = _with(B.init_state(p, g, o, 0), sync_progress=q, armed=0.0)
        f_peak = _static(case.p, case.g, case.o, _with(base, grind_phase=0.25), jnp.array([x, 0.0, 0.0, 0.0]))[0][0]
        f_zero = _static(case.p, case.g, case.o, _with(base, grind_phase=0.0), jnp.array([x, 0.0, 0.0, 0.0]))[0][0]
        assert float(f_peak - f_zero) == pytest.approx(float(case.values("grind.force")) * (1.0 - q), rel=1e-6)
        new_state, _, sig1 = _step(case.p, case.g, case.o, base, jnp.array([x, 0.0, 0.0, 0.0]))
        frequency = float(B.BehaviouralState.from_flat(new_state).grind_phase) / DT
        assert frequency == pytest.approx(float(sig1["slip_speed"]) * teeth / (2 * np.pi), rel=1e-9)


def test_healthy_sync_never_grinds():
    xs, fs, sig = run(Case(), 80.0)
    released_at_dogs = (sig["slip_speed"] > 0.0) & (sig["phase"] == 7)
    assert not released_at_dogs.any()


def test_second_bump_varies_with_the_tooth_phase():
    case = Case()
    p, g, o = _unpack(case.p, case.g, case.o)
    force, width, centre, gap = (
        float(case.values(f"second_bump.{n}")) for n in ("force", "width", "position", "gap_fraction")
    )
    phases = np.linspace(0.0, 1.0, 21)
    us = np.linspace(centre - width, centre + width, 201)
    synced = np.asarray(_with(B.init_state(p, g, o, 0), sync_progress=1.0, armed=0.0))
    states = np.repeat(synced[None], len(phases) * len(us), axis=0)
    states[:, B.BehaviouralState._fields.index("tooth_phase")] = np.repeat(phases, len(us))
    levers = np.zeros((len(phases) * len(us), 4))
    levers[:, 0] = np.tile(us, len(phases))
    states, levers = jnp.asarray(states), jnp.asarray(levers)
    f, _ = _sweep(case.p, case.g, case.o, states, levers)
    fx = np.asarray(f[:, 0]).reshape(len(phases), len(us))
    bumps = fx - fx[0]  # phase 0 lies in the gap: no second bump there
    peaks = bumps.max(axis=1)
    expected = np.clip((4 * phases * (1 - phases) - gap) / (1 - gap), 0.0, 1.0) * force
    assert peaks == pytest.approx(expected, abs=0.01 * force)
    assert peaks[10] == pytest.approx(force, rel=1e-3)  # tip to tip at phase 0.5
    onsets = [us[np.argmax(b > 0.01 * force)] for b, e in zip(bumps, expected, strict=True) if e > 0.2 * force]
    assert max(onsets) - min(onsets) > 0.2 * width  # glancing phases start later


def test_each_shift_draws_a_new_tooth_phase():
    case = Case()
    phi0 = float(case.values("operating.tooth_phase"))
    # In, out to neutral, in again: two shifts leave free travel, two new phases.
    forces = np.concatenate([np.full(3000, 80.0), np.full(2000, -25.0), np.full(3000, 80.0)])
    xs, fs, sig = run(case, forces)
    drawn = sig["tooth_phase"][np.r_[0, np.flatnonzero(np.diff(sig["tooth_phase"])) + 1]]  # in order of drawing
    assert len(drawn) >= 3
    assert drawn == pytest.approx((phi0 + np.arange(len(drawn)) * GOLDEN) % 1.0, abs=1e-12)
    assert len(set(np.round(sig["second_bump_size"], 9))) == len(drawn)
    assert np.all(np.isfinite(fs))


def test_engaged_gear_follows_the_knob():
    case = Case()
    forces = np.concatenate([np.full(3000, 80.0), np.full(5000, -80.0)])
    xs, fs, sig = run(case, forces)
    e = sig["engaged_gear"]
    assert e[2999] == 4 and e[-1] == 3  # 4th, then through neutral into 3rd
    assert np.any(e[3000:] == 0)
    pulled = run(case, 30.0, engaged=3)[2]  # from 3rd gear (-x), pulled out through neutral on into 4th
    assert pulled["engaged_gear"][0] == 3 and pulled["engaged_gear"][-1] == 4
    assert {1, 2, 8} <= set(np.unique(pulled["phase"]))


def test_blocking_wall_gives_its_local_stiffness():
    case = Case()
    p, g, o = _unpack(case.p, case.g, case.o)
    state = _with(B.init_state(p, g, o, 0), armed=0.0)
    x = float(case.values("sync.position")) + 1e-3
    k = np.asarray(_stiffness(case.p, case.g, case.o, state, jnp.array([x, 0.0, 0.0, 0.0])))
    assert k[0, 0] == pytest.approx(float(case.values("sync.wall_stiffness")), rel=0.02)
    assert np.all(np.isfinite(k))


def test_force_travel_curve_alone_describes_the_shift():
    knots = np.linspace(0.0, 0.075, 16)
    curve = 40.0 * np.sin(knots / 0.075 * 2 * np.pi)
    zero = {
        n: 0.0
        for n in (
            "detent.neutral_force",
            "detent.in_gear_force",
            "presync.force",
            "release.force",
            "second_bump.force",
            "engine.vibration_force",
            "latch.force",
            "click.force",
            "knob.friction",
            "free_fly.drag",
        )
    }
    case = Case(
        params={**{k: np.float64(v) for k, v in zero.items()}, "curve.force": curve, "sync.impulse": np.float64(0.5)}
    )
    p, g, o = _unpack(case.p, case.g, case.o)
    synced = _with(B.init_state(p, g, o, 0), sync_progress=1.0)
    us = np.linspace(0.001, 0.054, 40)
    for s in (1.0, -1.0):
        levers = jnp.asarray(np.stack([s * us, 0 * us, 0 * us, 0 * us], axis=1))
        f, _ = _sweep(case.p, case.g, case.o, jnp.repeat(synced[None], len(us), axis=0), levers)
        assert np.asarray(f[:, 0]) == pytest.approx(s * np.interp(us, knots, curve), abs=1e-9)


@pytest.fixture(scope="module")
def library():
    return {name: resolve_profile(name) for name in LIBRARY}


def test_library_profiles_validate_and_render_finite_forces(library):
    for name, profile in library.items():
        assert profile.kind == "behavioural" and profile.id == name and profile.description
        assert parse_profile(profile.to_json()).content_hash == profile.content_hash
        case = Case.of_profile(profile)
        home = int(case.values("gate.home_plane"))
        xs, fs, sig = run(case, 100.0, plane=home)
        target = int(G.plane_gears(GP.unpack(case.g), home)[1])
        assert sig["engaged_gear"][-1] == target, name
        assert np.all(np.isfinite(fs)) and all(np.all(np.isfinite(v)) for v in sig.values()), name
        # Held still anywhere along the travel, before and after the sync, the features stay within the limits.
        p, g, o = _unpack(case.p, case.g, case.o)
        for q, reach in ((0.0, "sync.position"), (1.0, "end_stop.position")):
            us = np.linspace(-1.0, 1.0, SWEEP) * float(case.values(reach))
            levers = jnp.asarray(np.stack([us, np.full_like(us, float(G.plane_y(g, home))), 0 * us, 0 * us], axis=1))
            state = _with(B.init_state(p, g, o, 0), sync_progress=q, armed=0.0)
            f, _ = _sweep(case.p, case.g, case.o, jnp.repeat(state[None], SWEEP, axis=0), levers)
            assert np.abs(np.asarray(f)).max() < float(profile.limits["limits.max_force"]), name
        assert float(case.values("end_stop.position")) == pytest.approx(float(case.values("gate.shift_travel")))


def test_library_feels_differ_as_described(library):
    cases = {name: Case.of_profile(p) for name, p in library.items()}
    sport, comfort, heavy, demo = (cases[n] for n in LIBRARY)
    push = 80.0
    t = {n: sync_numbers(c, push, plane=int(c.values("gate.home_plane")))["t_sync"] for n, c in cases.items()}
    # Sport: shorter throw, quicker sync, firmer detents than comfort.
    assert sport.values("end_stop.position") < comfort.values("end_stop.position")
    assert t["crisp-sport"] < 0.7 * t["soft-comfort"]
    assert sport.values("detent.in_gear_force") > 1.5 * comfort.values("detent.in_gear_force")
    assert sport.values("sync.wall_stiffness") > comfort.values("sync.wall_stiffness")
    # Heavy: the longest sync, the biggest second bump.
    assert t["notchy-heavy"] == max(t.values())
    assert heavy.values("second_bump.force") == max(c.values("second_bump.force") for c in cases.values())
    # Demo: it clashes and grinds, and the engine buzz is the strongest.
    xs, fs, sig = run(demo, push, plane=int(demo.values("gate.home_plane")))
    assert np.any((sig["phase"] == 7) & (sig["slip_speed"] > 0.0) & (sig["blocking_force"] > 0.0))
    assert demo.values("engine.vibration_force") == max(c.values("engine.vibration_force") for c in cases.values())


_PROFILE_CASES = [Case()] + [Case.of_profile(resolve_profile(n)) for n in LIBRARY]


@settings(max_examples=80, deadline=None)
@given(
    which=st.integers(0, len(LIBRARY)),
    lever=st.tuples(st.floats(-0.12, 0.12), st.floats(-0.08, 0.08), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)),
    q=st.floats(0.0, 1.5),
    armed=st.sampled_from([0.0, 1.0]),
    phases=st.tuples(*[st.floats(0.0, 0.999999)] * 4),
    engaged=st.integers(0, 7),
    click=st.tuples(st.sampled_from([0.0, 1.0]), st.floats(0.0, 1.0)),
)
def test_random_lever_states_give_finite_forces(which, lever, q, armed, phases, engaged, click):
    case = _PROFILE_CASES[which]
    state = jnp.array([q, armed, phases[0], float(engaged), phases[1], phases[2], click[0], click[1], phases[3]])
    f, sig = _static(case.p, case.g, case.o, state, jnp.asarray(lever, jnp.float64))
    assert np.all(np.isfinite(np.asarray(f)))
    assert set(sig) == set(B.SIGNAL_NAMES)
    assert all(np.isfinite(float(v)) for v in sig.values())
    assert 1 <= float(sig["phase"]) <= 8
    assert 0.0 <= float(sig["sync_progress"]) <= 1.0
