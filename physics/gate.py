"""The H-gate: the select axis and the walls of the shift slots, shared by both model kinds.

Coordinates at the knob: shift travel `x` (m, + forward), select travel `y` (m, + right), y = 0 at
the home plane, plane k at `y_k = (k - gate.home_plane) * gate.plane_pitch`. Every force here is the
force the HAND must apply at the knob to hold or move it against the gate (positive pushes +x / +y);
the drive renders the opposite.

Gate features (all of them pure functions of the lever state, no state of their own):

- neutral-lane spring towards the home plane with a preload, built up over the slot play;
- plane detents: a groove at each plane along y (`detent`: the force to leave it peaks a third of
  `gate.plane_detent_width` out and is gone at its end);
- reverse lock-out: a threshold force that builds over `gate.reverse_lockout_width` and then gives way
  over half that travel: on the select axis, centred half-way to reverse, when reverse has a plane of
  its own; on the shift axis from the slot entry when it shares a plane with a forward gear;
- walls, as plain penalty springs of `gate.wall_stiffness` with `gate.wall_damping` while pressed
  (`contact`; the renderer derives their local stiffness by `jax.jacfwd` and sends it as local
  impedance): the interlock wall at
  `|x| = gate.lane_width` while the knob is between planes or in front of a side without a gear,
  the slot walls in y once the knob is inside a slot, and the two ends of the neutral lane. Inside
  the region between two slots (only reachable by pushing into a wall) the wall of the shallower
  penetration pushes back, as a chamfered gate guides the knob into the nearer slot;
- select damping and Coulomb friction.

Gear codes: 0 = none / N, 1..6 = gears, 7 = R (the index of a name in `GEAR_NAMES`). The layouts of
`physics.gate_params.GATE_LAYOUTS` become one constant table indexed by the `gate.layout` value.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from .gate_params import GATE_LAYOUTS, GATE_PARAMS, LAYOUT_NAMES, MAX_PLANES
from .gears import gear_code

# Velocity over which Coulomb friction builds to its full value (linear, no tanh), m/s. Explicit friction
# is stable while F_c h / (m v) < 2 (docs/physics.md section 5): 5 N at h = 1e-4 s on 0.2 kg needs v > 1.25 mm/s.
FRICTION_SPEED = 0.005
# Penetration over which a wall's damping builds up (Hunt-Crossley-like), m.
CONTACT_DEPTH = 0.0005


def _layout_tables() -> tuple[np.ndarray, ...]:
    n = len(LAYOUT_NAMES)
    gears = np.zeros((n, MAX_PLANES, 2), np.int32)
    planes = np.zeros(n, np.int32)
    r_plane = np.full(n, -1, np.int32)
    r_side = np.zeros(n, np.int32)
    r_alone = np.zeros(n, bool)
    for i, name in enumerate(LAYOUT_NAMES):
        layout = GATE_LAYOUTS[name]
        planes[i] = len(layout)
        for k, pair in enumerate(layout):
            gears[i, k] = [gear_code(g) for g in pair]
            if "R" in pair:
                r_plane[i], r_side[i] = k, pair.index("R")
                r_alone[i] = pair[1 - pair.index("R")] == ""
    return gears, planes, r_plane, r_side, r_alone


# (layouts, MAX_PLANES, 2) gear codes at -x / +x; (layouts,) plane count; reverse plane, side (0: -x, 1: +x),
# and whether reverse has its plane to itself (-1 plane: the layout has no reverse).
LAYOUT_GEARS, LAYOUT_PLANES, REVERSE_PLANE, REVERSE_SIDE, REVERSE_ALONE = _layout_tables()


def contact(stiffness: jnp.ndarray, damping: jnp.ndarray, depth: jnp.ndarray, speed: jnp.ndarray) -> jnp.ndarray:
    """Penalty force (N, >= 0) of a wall pressed `depth` m deep at `speed` m/s inwards; zero when not pressed.

    The damping builds up over the first CONTACT_DEPTH of penetration, so a contact starts without a force step."""
    grip = jnp.clip(depth / CONTACT_DEPTH, 0.0, 1.0)
    return jnp.where(depth > 0.0, jnp.maximum(stiffness * depth + damping * grip * speed, 0.0), 0.0)


def detent(r: jnp.ndarray) -> jnp.ndarray:
    """A detent groove over `r` in [0, 1] from its bottom (r = 0) to the land beyond (r = 1), zero outside:
    the force to climb out rises at once (slope 27/4), peaks at 1 at r = 1/3 and falls smoothly to zero."""
    inside = (r > 0.0) & (r < 1.0)
    return jnp.where(inside, 6.75 * r * (1.0 - r) * (1.0 - r), 0.0)


def notch(r: jnp.ndarray) -> jnp.ndarray:
    """A latch notch over `r` in [0, 1], zero outside: the force peaks at 1 near r = 0.21, crosses zero at the
    crest (r = 0.5) and pulls on into the valley at r = 1 with the opposite sign; its net work is zero."""
    inside = (r > 0.0) & (r < 1.0)
    return jnp.where(inside, 6.0 * np.sqrt(3.0) * r * (1.0 - r) * (1.0 - 2.0 * r), 0.0)


def bump(r: jnp.ndarray) -> jnp.ndarray:
    """A smooth one-signed bump over `r` in [0, 1], zero outside, peak 1 at r = 0.5."""
    inside = (r > 0.0) & (r < 1.0)
    return jnp.where(inside, 16.0 * r * r * (1.0 - r) * (1.0 - r), 0.0)


def _threshold(r: jnp.ndarray) -> jnp.ndarray:
    """Lock-out shape: rises linearly to 1 over r in [0, 1], gives way to 0 over r in [1, 1.5]."""
    return jnp.where(r < 0.0, 0.0, jnp.where(r < 1.0, r, jnp.clip(3.0 - 2.0 * r, 0.0, 1.0)))


def _layout(gate: Mapping[str, jnp.ndarray]) -> jnp.ndarray:
    return jnp.asarray(gate["gate.layout"]).astype(jnp.int32)


def plane_y(gate: Mapping[str, jnp.ndarray], plane: jnp.ndarray) -> jnp.ndarray:
    """Select position of a plane (m); plane 0 is the leftmost."""
    return (plane - gate["gate.home_plane"]) * gate["gate.plane_pitch"]


def plane_index(gate: Mapping[str, jnp.ndarray], y: jnp.ndarray) -> jnp.ndarray:
    """Nearest existing plane to select position `y` (m): int32 scalar."""
    n = jnp.asarray(LAYOUT_PLANES)[_layout(gate)]
    k = jnp.round(y / gate["gate.plane_pitch"] + gate["gate.home_plane"])
    return jnp.clip(k, 0, n - 1).astype(jnp.int32)


def plane_gears(gate: Mapping[str, jnp.ndarray], plane: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Gear codes (at -x, at +x) of a plane: int32 scalars, 0 where that side has no gear."""
    row = jnp.asarray(LAYOUT_GEARS)[_layout(gate), plane]
    return row[0], row[1]


def plane_travel(gate: Mapping[str, jnp.ndarray], plane: jnp.ndarray) -> jnp.ndarray:
    """Knob travel from neutral to the gears of a plane (m)."""
    return gate["gate.shift_travel"] * gate["gate.travel_scale"][plane]


def gear_position(gate: Mapping[str, jnp.ndarray], gear_code: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Knob position (x, y) in m of a gear code; N (0) and gears missing from the layout give (0, 0)."""
    flat = jnp.asarray(LAYOUT_GEARS)[_layout(gate)].reshape(-1)
    hit = flat == gear_code
    idx = jnp.argmax(hit)
    plane, side = idx // 2, idx % 2
    found = jnp.any(hit) & (gear_code != 0)
    x = jnp.where(found, (2.0 * side - 1.0) * plane_travel(gate, plane), 0.0)
    y = jnp.where(found, plane_y(gate, plane), 0.0)
    return x, y


def gate_geometry(gate_values: Mapping[str, object]) -> dict[str, tuple[float, float]]:
    """Knob position (x_m, y_m) of neutral and of every gear of the layout, for a scripted driver hand.

    `gate_values`: the gate section of a profile (dotted names to numbers or arrays; missing names take
    their defaults, the layout as its code or its name).
    """
    values = {**GATE_PARAMS.defaults(), **gate_values}
    layout = values["gate.layout"]
    name = layout if isinstance(layout, str) else LAYOUT_NAMES[int(np.asarray(layout))]
    home = float(np.asarray(values["gate.home_plane"]))
    pitch = float(np.asarray(values["gate.plane_pitch"]))
    travel = float(np.asarray(values["gate.shift_travel"]))
    scale = np.asarray(values["gate.travel_scale"], np.float64)
    out = {"N": (0.0, 0.0)}
    for k, pair in enumerate(GATE_LAYOUTS[name]):
        for side, gear in zip((-1.0, 1.0), pair, strict=True):
            if gear:
                out[gear] = (side * travel * float(scale[k]), (k - home) * pitch)
    return out


def gate_hand_force(
    gate: Mapping[str, jnp.ndarray], x: jnp.ndarray, y: jnp.ndarray, vx: jnp.ndarray, vy: jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Force (fx, fy) in N the hand applies against the gate at knob position (x, y) m, velocity (vx, vy) m/s.

    Shift-axis part: the interlock and no-gear walls and, where reverse shares a plane, its lock-out;
    select-axis part: lane spring, plane detents, reverse lock-out, slot and lane-end walls, damping, friction.
    """
    layout = _layout(gate)
    n = jnp.asarray(LAYOUT_PLANES)[layout]
    pitch = gate["gate.plane_pitch"]
    home = gate["gate.home_plane"]
    half = 0.5 * gate["gate.slot_width"]
    lane = gate["gate.lane_width"]
    kw = gate["gate.wall_stiffness"]

    k = plane_index(gate, y)
    dy = y - plane_y(gate, k)
    sx = jnp.where(x >= 0.0, 1.0, -1.0)
    sy = jnp.where(dy >= 0.0, 1.0, -1.0)
    ady = jnp.abs(dy)
    side = (x >= 0.0).astype(jnp.int32)
    has_slot = jnp.asarray(LAYOUT_GEARS)[layout, k, side] != 0

    # Walls: penetration beyond the lane along x, beyond the slot along y.
    px = jnp.abs(x) - lane
    py = ady - half
    in_slot_x = px > 0.0
    off_plane = py > 0.0
    lane_end = off_plane & (((k == 0) & (dy < 0.0)) | ((k == n - 1) & (dy > 0.0)))
    between = in_slot_x & off_plane & ~lane_end
    x_wall = in_slot_x & (~has_slot | (between & (px < py)))
    y_wall = lane_end | (between & has_slot & (py <= px))
    cw = gate["gate.wall_damping"]
    fx = jnp.where(x_wall, contact(kw, cw, px, vx * sx) * sx, 0.0)
    fy = jnp.where(y_wall, contact(kw, cw, py, vy * sy) * sy, 0.0)

    # Neutral-lane spring with its preload taken up over the slot play, and the plane detents.
    fy = fy + gate["gate.lane_preload"] * jnp.clip(y / half, -1.0, 1.0) + gate["gate.lane_stiffness"] * y
    fy = fy + gate["gate.plane_detent_force"] * sy * detent(ady / gate["gate.plane_detent_width"])

    # Reverse lock-out: across the lane half-way to a plane of its own, or at the entry of its shared slot.
    r_plane = jnp.asarray(REVERSE_PLANE)[layout]
    r_alone = jnp.asarray(REVERSE_ALONE)[layout]
    lock = gate["gate.reverse_lockout_force"]
    width = gate["gate.reverse_lockout_width"]
    toward = jnp.where(r_plane >= home, 1.0, -1.0)
    y_start = plane_y(gate, r_plane) - toward * (0.5 * pitch + 0.75 * width)  # centred half-way between the planes
    f_lock_y = toward * lock * _threshold((y - y_start) * toward / width)
    fy = fy + jnp.where((r_plane >= 0) & r_alone, f_lock_y, 0.0)
    r_dir = 2.0 * jnp.asarray(REVERSE_SIDE)[layout] - 1.0
    f_lock_x = r_dir * lock * _threshold((x * r_dir - lane) / width)
    fx = fx + jnp.where((r_plane >= 0) & ~r_alone & (k == r_plane), f_lock_x, 0.0)

    fy = fy + gate["gate.select_damping"] * vy + gate["gate.select_friction"] * jnp.clip(vy / FRICTION_SPEED, -1.0, 1.0)
    return fx, fy
