"""The H-gate: interlock and slot walls, reverse lock-out, neutral-lane spring, symmetry, geometry."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from physics import GATE_LAYOUTS, GATE_PARAMS, GEAR_NAMES, LAYOUT_NAMES, REVERSE
from physics import gate as G

DT = 1e-4
MASS = 0.4  # knob mass for the force-driven pushes, kg
HAND_DAMPING = 20.0  # a hand on the knob, N s/m: the gate alone has no damping on the shift axis


def gate_values(layout: str = "5+R", **changes: float) -> np.ndarray:
    """Packed gate vector of the defaults with a layout and changes (dotted names without `gate.`)."""
    values = GATE_PARAMS.defaults()
    values["gate.layout"] = np.float64(LAYOUT_NAMES.index(layout))
    for name, value in changes.items():
        values[f"gate.{name}"] = np.asarray(value, np.float64)
    return GATE_PARAMS.pack(values)


def unpack(vector: np.ndarray) -> dict[str, jnp.ndarray]:
    return GATE_PARAMS.unpack(jnp.asarray(vector))


@jax.jit
def _force(vector, x, y, vx, vy):
    return jnp.stack(G.gate_hand_force(GATE_PARAMS.unpack(vector), x, y, vx, vy))


@jax.jit
def _stiffness(vector, x, y):
    """Local stiffness d(hand force)/d(position), (2, 2), as the renderer derives it."""
    return jax.jacfwd(lambda pos: jnp.stack(G.gate_hand_force(GATE_PARAMS.unpack(vector), pos[0], pos[1], 0.0, 0.0)))(
        jnp.stack([x, y])
    )


RAMP = np.minimum(np.arange(6000) * DT / 0.3, 1.0)  # hand force builds up over 0.3 s, then holds for 0.3 s


@jax.jit
def _push(vector, start, hold, push):
    """Knob of MASS from rest at `start` (2,), held by the hand force `hold` (2,) N, plus `push` (2,) N along RAMP;
    the hand damps the knob with HAND_DAMPING."""
    gate = GATE_PARAMS.unpack(vector)

    def body(carry, ramp):
        pos, vel = carry
        f = jnp.stack(G.gate_hand_force(gate, pos[0], pos[1], vel[0], vel[1]))
        vel = vel + DT * (hold + ramp * push - f - HAND_DAMPING * vel) / MASS
        return (pos + DT * vel, vel), pos

    (pos, _), path = jax.lax.scan(body, (start, jnp.zeros(2)), jnp.asarray(RAMP))
    return pos, path


def force(vector, x, y, vx=0.0, vy=0.0) -> np.ndarray:
    return np.asarray(_force(jnp.asarray(vector), x, y, vx, vy))


def push(vector, start, hand, hold=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """End position (2,) and path (n, 2) of a push; see `_push`."""
    args = (jnp.asarray(a, jnp.float64) for a in (vector, start, hold, hand))
    pos, path = _push(*args)
    return np.asarray(pos), np.asarray(path)


def test_interlock_walls_off_shift_travel_between_planes():
    v = gate_values()
    g = unpack(v)
    lane, kw, pitch = float(g["gate.lane_width"]), float(g["gate.wall_stiffness"]), float(g["gate.plane_pitch"])
    y_between = 0.45 * pitch
    # Inside the lane the shift axis is free; beyond it the interlock wall pushes back with the wall stiffness.
    assert force(v, 0.5 * lane, y_between)[0] == pytest.approx(0.0, abs=1e-12)
    assert force(v, lane + 0.001, y_between)[0] == pytest.approx(kw * 0.001, rel=1e-9)
    assert np.asarray(_stiffness(jnp.asarray(v), lane + 0.001, y_between))[0, 0] == pytest.approx(kw, rel=1e-9)
    # In a plane the same travel is free of walls.
    assert force(v, lane + 0.001, 0.0)[0] == pytest.approx(0.0, abs=1e-12)
    # A 100 N push, the select held between planes, stops at the wall; the same push in the plane goes on.
    hold = force(v, 0.0, y_between)[1]
    end, path = push(v, [0.0, y_between], [100.0, 0.0], hold=[0.0, hold])
    assert end[0] == pytest.approx(lane + 100.0 / kw, abs=1e-4)
    assert path[:, 0].max() < lane + 1.5 * 100.0 / kw
    assert abs(end[1] - y_between) < 1e-3
    end, _ = push(v, [0.0, 0.0], [100.0, 0.0])
    assert end[0] > 0.05


def test_slot_walls_hold_select_travel_inside_a_slot():
    v = gate_values()
    g = unpack(v)
    half, kw = 0.5 * float(g["gate.slot_width"]), float(g["gate.wall_stiffness"])
    x_in_slot = 0.03
    no_wall = force(v, x_in_slot, half - 1e-4)[1]
    with_wall = force(v, x_in_slot, half + 1e-3)[1]
    spring = force(v, 0.0, half + 1e-3)[1]  # same select position in the lane: no slot wall there
    assert with_wall - spring == pytest.approx(kw * 1e-3, rel=1e-6)
    assert no_wall < with_wall
    end, _ = push(v, [x_in_slot, 0.0], [0.0, 60.0])
    assert half < end[1] < half + 60.0 / kw + 1e-4


def _lockout_layout_values():
    """6+R: reverse has a plane of its own, the rightmost one (plane 3), the home plane is 1."""
    return gate_values("6+R"), gate_values("6+R", reverse_lockout_force=0.0)


def test_reverse_plane_needs_the_lockout_force():
    v, v_free = _lockout_layout_values()
    g = unpack(v)
    pitch, lock = float(g["gate.plane_pitch"]), float(g["gate.reverse_lockout_force"])
    ys = np.linspace(pitch, 2.0 * pitch, 400)
    profile = np.array([force(v, 0.0, y)[1] for y in ys])
    extra = profile - np.array([force(v_free, 0.0, y)[1] for y in ys])
    assert extra.max() == pytest.approx(lock, rel=0.02)
    assert extra.min() == pytest.approx(0.0, abs=1e-9)
    need = profile.max()
    # A steady select push from the 5-6 plane: a little below the threshold stays out, a little above gets in.
    start = [0.0, pitch]
    hold = force(v, *start)[1]
    below, _ = push(v, start, [0.0, need - 2.0 - hold], hold=[0.0, hold])
    above, _ = push(v, start, [0.0, need + 2.0 - hold], hold=[0.0, hold])
    y_r, half = float(G.plane_y(g, 3)), 0.5 * float(g["gate.slot_width"])
    assert G.plane_gears(g, 3)[0] == REVERSE
    assert below[1] < y_r - 2.0 * half  # held back on the lock-out, short of the reverse plane
    assert above[1] > y_r - half  # at the reverse plane (pressed on to the end of the lane)
    # Without the lock-out the push below the threshold gets into reverse.
    free, _ = push(v_free, start, [0.0, need - 2.0 - hold], hold=[0.0, hold])
    assert free[1] > y_r - half


def test_reverse_sharing_a_plane_locks_out_on_the_shift_axis():
    v = gate_values("5+R")  # plane 2 holds 5 (-x) and R (+x)
    g = unpack(v)
    lane, width, lock = (
        float(g[n]) for n in ("gate.lane_width", "gate.reverse_lockout_width", "gate.reverse_lockout_force")
    )
    y_r = float(G.plane_y(g, 2))
    assert force(v, lane + width, y_r)[0] == pytest.approx(lock, rel=1e-6)
    assert force(v, -(lane + width), y_r)[0] == pytest.approx(0.0, abs=1e-12)  # fifth gear: no lock-out
    assert force(v, lane + width, float(G.plane_y(g, 0)))[0] == pytest.approx(0.0, abs=1e-12)
    hold = force(v, 0.0, y_r)[1]
    below, _ = push(v, [0.0, y_r], [lock - 3.0, 0.0], hold=[0.0, hold])
    above, _ = push(v, [0.0, y_r], [lock + 3.0, 0.0], hold=[0.0, hold])
    assert below[0] < lane + width
    assert above[0] > 0.05


@pytest.mark.parametrize("plane", [0, 2])
def test_neutral_lane_spring_returns_to_home(plane):
    v = gate_values()
    g = unpack(v)
    start = [0.0, float(G.plane_y(g, plane))]
    end, path = push(v, start, [0.0, 0.0])
    assert abs(end[1]) < 5e-4
    assert abs(end[0]) < 1e-9
    assert int(G.plane_index(g, end[1])) == int(g["gate.home_plane"])


def test_gate_is_symmetric():
    v = gate_values("5+R", reverse_lockout_force=0.0)
    g = unpack(v)
    pitch, half = float(g["gate.plane_pitch"]), 0.5 * float(g["gate.slot_width"])
    # Select axis about the home plane (planes at -pitch, 0, +pitch).
    for y in np.linspace(1e-5, pitch + half + 0.002, 97):
        for x in (0.0, 0.003, 0.02):
            assert force(v, x, -y)[1] == pytest.approx(-force(v, x, y)[1], abs=1e-9)
    # Shift axis about the neutral lane, in a plane and between planes.
    for y in (0.0, -pitch, 0.3 * pitch, 0.5 * half):
        for x in np.linspace(1e-5, 0.06, 61):
            assert force(v, -x, y)[0] == pytest.approx(-force(v, x, y)[0], abs=1e-9)


def test_walls_give_the_local_stiffness():
    v = gate_values()
    g = unpack(v)
    kw = float(g["gate.wall_stiffness"])
    k_lane = np.asarray(_stiffness(jnp.asarray(v), 0.0, 0.003))
    y_off = 0.5 * float(g["gate.slot_width"]) + 5e-4
    k_slot = np.asarray(_stiffness(jnp.asarray(v), 0.03, y_off))
    k_lane_same_y = np.asarray(_stiffness(jnp.asarray(v), 0.0, y_off))
    assert k_lane[0, 0] == 0.0
    assert k_slot[1, 1] - k_lane_same_y[1, 1] == pytest.approx(kw, rel=1e-9)
    assert np.all(np.isfinite(k_lane)) and np.all(np.isfinite(k_slot))


@pytest.mark.parametrize("layout", LAYOUT_NAMES)
def test_geometry_matches_the_layout(layout):
    values = GATE_PARAMS.defaults()
    values["gate.layout"] = np.float64(LAYOUT_NAMES.index(layout))
    values["gate.home_plane"] = np.float64(1.0)
    values["gate.travel_scale"] = np.array([1.0, 1.0, 1.1, 1.2])
    geometry = G.gate_geometry(values)
    g = {k: jnp.asarray(a) for k, a in values.items()}
    gears = [gear for plane in GATE_LAYOUTS[layout] for gear in plane if gear]
    assert sorted(geometry) == sorted(["N", *gears])
    assert geometry["N"] == (0.0, 0.0)
    for gear in gears:
        code = GEAR_NAMES.index(gear)
        x, y = (float(a) for a in G.gear_position(g, code))
        assert (x, y) == pytest.approx(geometry[gear], abs=1e-12)
        plane = int(G.plane_index(g, y))
        minus, plus = (int(c) for c in G.plane_gears(g, plane))
        assert code == (plus if x > 0 else minus)
        assert abs(x) == pytest.approx(0.055 * values["gate.travel_scale"][plane])
    # A gear the layout lacks sits in neutral.
    missing = [c for c in range(1, 8) if GEAR_NAMES[c] not in gears]
    for code in missing:
        assert tuple(float(a) for a in G.gear_position(g, code)) == (0.0, 0.0)


def test_gate_geometry_accepts_layout_names():
    geometry = G.gate_geometry({"gate.layout": "6+R-left", "gate.home_plane": 2})
    assert geometry["R"] == pytest.approx((-0.055, -0.044))
    assert geometry["6"] == pytest.approx((0.055, 0.022))
