"""The behavioural feel model: a shift in engineers' words, on the same H-gate as the physical model.

Same contract as the physical model, so one renderer wraps both:

```
init_state(p, gate, operating, engaged_gear) -> state (N_STATE,) float64
step(p, gate, operating, state, lever, dt) -> (state, hand_force (2,), signals)
```

The flat state is `BehaviouralState.to_flat()`; inside, the step reads it by name and runs as stages:
`shift_axis` (the target gear and the travel towards it), `rearm`, `shift_forces` (the features along the
travel, the blocking wall, the latch), `vibrations`, `next_state` and `phase_signal`.

`p`, `gate`, `operating`: dotted names to arrays (`ParamSet.unpack`); `lever` (4,) = [x, y, vx, vy] at
the knob (m, m/s); `dt` the model step (s). `hand_force` is the force the hand applies to hold or
move the knob against the features (what a load cell reads in a quasi-static push; the knob mass
`knob.mass` is rendered by the drive, the model sees no acceleration). The select axis and the gate
walls come from `physics.gate`; this module adds the shift axis.

**Shift axis.** With `s = sign(x)`, the target gear is the gear on that side of the nearest plane and
`u = |x| / gate.travel_scale[plane]` the travel towards it. Along `u` (all forces scaled by the target
gear's `gear.force_scale`, walls excepted): neutral detent, free travel, pre-sync bump, blocking wall,
release, free fly drag, second bump, in-gear detent, end stop, the optional force-travel curve.

**Synchronization is dynamic.** The state holds the sync progress `q`, the impulse the hand has
delivered against the blocking wall over the target impulse `J = sync.impulse * gear.impulse_scale`:
`q += F_wall dt / J`. The wall stands at `sync.position` until `q` reaches `sync.release_fraction`,
so a constant push F syncs in `J / F` (plus the knob's arrival momentum over F): twice the force,
half the time, the same impulse. The virtual slip speed falls as `slip0 * (1 - q)`. If the blocker
lets go early (release fraction below 1), the dog teeth become the wall until `q` reaches 1: the shift
clashes, and a grind vibrates at the tooth-passing frequency of the slip with an amplitude falling as
the speeds converge. Back in free travel (`u < travel.free`) the synchronizer re-arms (`q = 0`); the
next shift that leaves it advances the tooth phase by the golden ratio (mod 1), a deterministic
low-discrepancy sequence that covers every phase and keeps the offline simulation and the rig alike.

**Second bump.** Its size over the tooth phase `phi` is `a = (4 phi (1 - phi) - g) / (1 - g)` clipped to
[0, 1] (tip to tip at phi = 0.5; inside the gap share `g` the teeth slide in): force
`second_bump.force * a`, starting `(1 - a)` half-widths late and ending where the full bump ends.

**Effects.** Engine-order vibration (shift axis), grind on clash, the gate-entry latch (a notch at the
slot entry `gate.lane_width`), and the end-of-slot click (a decaying buzz triggered when the knob
reaches the end stop, re-armed once it has left the in-gear detent). Each vibration keeps its phase in
the state (cycles mod 1): three sines per step are the only transcendental functions.

**Phase signal** (docs/physics.md section 2): 1 leaving the gear, 2 neutral and free travel,
3 pre-sync, 4 blocking, 5 release, 6 free fly, 7 engagement (second bump, or grinding at the dog teeth),
8 final travel and in gear.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from .gate import FRICTION_SPEED, bump, contact, detent, gate_hand_force, notch, plane_gears, plane_index
from .gears import GOLDEN

Values = Mapping[str, jnp.ndarray]
TWO_PI = 2.0 * np.pi
SIGNAL_NAMES = (
    "engaged_gear",
    "target_gear",
    "plane",
    "phase",
    "slip_speed",
    "sync_progress",
    "blocking_force",
    "tooth_phase",
    "second_bump_size",
)


class BehaviouralState(NamedTuple):
    """The behavioural model's state: float64 scalars, in the order of the flat vector (`to_flat`)."""

    sync_progress: jax.Array  # q: impulse delivered against the blocking wall over the target impulse
    armed: jax.Array  # 1 while the synchronizer waits for the next shift (back in free travel)
    tooth_phase: jax.Array  # dog-tooth phase of the coming engagement, fraction of a pitch
    engaged_gear: jax.Array  # gear code, 0 out of gear
    engine_phase: jax.Array  # engine-order vibration, cycles mod 1
    grind_phase: jax.Array  # grind vibration, cycles mod 1
    click_armed: jax.Array  # 1 while the end-of-slot click may fire
    click_envelope: jax.Array  # decaying amplitude of the click, 1 when it fires
    click_phase: jax.Array  # click vibration, cycles mod 1

    @classmethod
    def from_flat(cls, flat: jax.Array) -> BehaviouralState:
        """The named state of a flat vector (N_STATE,)."""
        return cls(*(flat[i] for i in range(len(cls._fields))))

    def to_flat(self) -> jax.Array:
        """The flat vector (N_STATE,) float64."""
        return jnp.stack(self).astype(jnp.float64)


N_STATE = len(BehaviouralState._fields)


class ShiftAxis(NamedTuple):
    """Where the knob is along the shift axis of its plane, and the target gear's factors (scalars)."""

    plane: jax.Array  # plane index
    side: jax.Array  # sign of x: -1 towards the plane's backward gear, +1 the forward one
    gear: jax.Array  # target gear code (0: no gear on that side)
    has_gear: jax.Array  # bool
    travel: jax.Array  # u: |x| over the plane's travel scale, m
    rate: jax.Array  # du/dt, m/s
    force_scale: jax.Array  # the target gear's feature-force factor
    impulse: jax.Array  # sync impulse of the target gear, N s
    slip_speed: jax.Array  # virtual slip speed at the start of synchronization, rad/s


class Rearmed(NamedTuple):
    """Synchronizer bookkeeping after the free-travel check (scalars)."""

    progress: jax.Array  # q, reset to 0 in free travel
    armed: jax.Array
    tooth_phase: jax.Array  # advanced by GOLDEN when a shift leaves free travel
    in_free: jax.Array  # bool: the knob is in free travel


class ShiftForces(NamedTuple):
    """Forces along the shift axis (N, positive resisting travel towards the gear) and what they depend on."""

    total: jax.Array  # features (scaled), blocking wall and end stop
    latch: jax.Array  # gate-entry latch
    wall: jax.Array  # blocking wall (chamfers, or the dog teeth after an early release): takes the hand's impulse
    wall_on: jax.Array  # bool
    released: jax.Array  # bool: the progress has reached the release fraction
    synced: jax.Array  # bool: the progress has reached 1
    second_bump_size: jax.Array  # a in [0, 1] over the tooth phase


class Vibrations(NamedTuple):
    """The vibration force along x and what the next state needs (scalars)."""

    force: jax.Array  # N
    engine_frequency: jax.Array  # Hz, capped at effects.max_frequency
    slip: jax.Array  # virtual slip speed, rad/s
    grinding: jax.Array  # bool: released against the dog teeth
    grind_frequency: jax.Array  # Hz, capped
    click_fired: jax.Array  # bool: the knob reached the end stop with the click armed
    click_envelope: jax.Array
    click_phase: jax.Array


def init_state(p: Values, gate: Values, operating: Values, engaged_gear: int | jnp.ndarray) -> jnp.ndarray:
    """State (N_STATE,) float64 of a knob at rest in neutral (`engaged_gear` 0) or in gear 1..6 / 7 = R.

    The knob is expected at `physics.gate.gear_position(gate, engaged_gear)`; `engaged_gear` may be traced.
    """
    gear = jnp.asarray(engaged_gear, jnp.float64)
    in_gear = jnp.where(gear != 0.0, 1.0, 0.0)
    zero = jnp.zeros((), jnp.float64)
    return BehaviouralState(
        sync_progress=in_gear,
        armed=1.0 - in_gear,
        tooth_phase=jnp.asarray(operating["operating.tooth_phase"], jnp.float64),
        engaged_gear=gear,
        engine_phase=zero,
        grind_phase=zero,
        click_armed=1.0 - in_gear,
        click_envelope=zero,
        click_phase=zero,
    ).to_flat()


def _per_gear(table: jnp.ndarray, gear: jnp.ndarray) -> jnp.ndarray:
    """Factor of a target-gear table (7,) for gear code 0..7; 1 for code 0 (no gear)."""
    return jnp.concatenate([jnp.ones(1, table.dtype), table])[gear]


def _table(u: jnp.ndarray, knots: jnp.ndarray, values: jnp.ndarray) -> jnp.ndarray:
    """Piecewise-linear table at `u`, constant beyond the end knots (as `jnp.interp`, without its search loop)."""
    i = jnp.clip(jnp.sum(u >= knots[1:-1]), 0, knots.shape[0] - 2)
    x0, x1 = knots[i], knots[i + 1]
    t = jnp.clip((u - x0) / (x1 - x0), 0.0, 1.0)
    return values[i] + t * (values[i + 1] - values[i])


def _frac(v: jnp.ndarray) -> jnp.ndarray:
    return v - jnp.floor(v)


def shift_axis(p: Values, gate: Values, x, y, vx) -> ShiftAxis:
    """The target gear (the gear on the knob's side of the nearest plane) and the travel `u` towards it."""
    plane = plane_index(gate, y)
    g_minus, g_plus = plane_gears(gate, plane)
    gear = jnp.where(x >= 0.0, g_plus, g_minus)
    s = jnp.where(x >= 0.0, 1.0, -1.0)
    stretch = gate["gate.travel_scale"][plane]
    return ShiftAxis(
        plane=plane,
        side=s,
        gear=gear,
        has_gear=gear != 0,
        travel=jnp.abs(x) / stretch,
        rate=s * vx / stretch,
        force_scale=_per_gear(p["gear.force_scale"], gear),
        impulse=p["sync.impulse"] * _per_gear(p["gear.impulse_scale"], gear),
        slip_speed=p["sync.slip_speed"] * _per_gear(p["gear.slip_scale"], gear),
    )


def rearm(p: Values, axis: ShiftAxis, state: BehaviouralState) -> Rearmed:
    """Re-arm in free travel; a shift that leaves it starts with the next tooth phase."""
    in_free = axis.travel < p["travel.free"]
    new_shift = (state.armed > 0.5) & ~in_free
    return Rearmed(
        progress=jnp.where(in_free, 0.0, state.sync_progress),
        armed=jnp.where(in_free, 1.0, jnp.where(new_shift, 0.0, state.armed)),
        tooth_phase=jnp.where(new_shift, _frac(state.tooth_phase + GOLDEN), state.tooth_phase),
        in_free=in_free,
    )


def shift_forces(p: Values, gate: Values, axis: ShiftAxis, sync: Rearmed, is_engaged, x) -> ShiftForces:
    """The features along the travel, the blocking wall and the end stop, and the gate-entry latch."""
    u, vu, phi = axis.travel, axis.rate, sync.tooth_phase
    released = sync.progress >= p["sync.release_fraction"]
    synced = sync.progress >= 1.0
    u_sync = p["sync.position"]
    w2 = p["second_bump.width"]
    u_dog = p["second_bump.position"] - 0.5 * w2
    end = p["end_stop.position"]
    w_ig = p["detent.in_gear_width"]
    w_rel = p["release.width"]

    # Blocking wall (chamfers), or the dog teeth after an early release; it takes the hand's impulse.
    wall_at = jnp.where(released, u_dog, u_sync)
    pen = u - wall_at
    wall_on = axis.has_gear & ~synced & (pen > 0.0)
    f_wall = jnp.where(wall_on, contact(p["sync.wall_stiffness"], p["sync.wall_damping"], pen, vu), 0.0)

    # Second bump over the tooth phase.
    gap = p["second_bump.gap_fraction"]
    size = jnp.clip((4.0 * phi * (1.0 - phi) - gap) / (1.0 - gap), 0.0, 1.0)
    start = u_dog + 0.5 * (1.0 - size) * w2
    f_second = p["second_bump.force"] * size * bump((u - start) / (w2 * (0.5 + 0.5 * size)))

    engaging = ~is_engaged
    features = (
        p["detent.neutral_force"] * detent(u / p["detent.neutral_width"])
        + p["presync.force"] * bump((u - p["travel.free"]) / p["presync.width"])
        + jnp.where(
            released & engaging & (u > u_sync), p["release.force"] * jnp.clip(1.0 - (u - u_sync) / w_rel, 0.0, 1.0), 0.0
        )
        + jnp.where((u > u_sync) & (u < end - w_ig), p["free_fly.drag"] * jnp.clip(vu / FRICTION_SPEED, -1.0, 1.0), 0.0)
        + jnp.where(synced & engaging, f_second, 0.0)
        - p["detent.in_gear_force"] * detent((end - u) / w_ig)
        + _table(u, p["curve.position"], p["curve.force"])
    )
    f_end = contact(p["end_stop.stiffness"], p["end_stop.damping"], u - end, vu)
    latch = jnp.where(
        axis.has_gear, p["latch.force"] * notch((jnp.abs(x) - gate["gate.lane_width"]) / p["latch.width"] + 0.5), 0.0
    )
    return ShiftForces(
        total=axis.force_scale * features + f_wall + f_end,
        latch=latch,
        wall=f_wall,
        wall_on=wall_on,
        released=released,
        synced=synced,
        second_bump_size=size,
    )


def vibrations(
    p: Values, operating: Values, state: BehaviouralState, axis: ShiftAxis, sync: Rearmed, forces, is_engaged
) -> Vibrations:
    """Engine-order vibration, grind on clash and the end-of-slot click; each keeps its phase in the state."""
    f_max = p["effects.max_frequency"]
    engine_speed = jnp.where(is_engaged, operating["operating.shift_speed"], operating["operating.neutral_input_speed"])
    f_engine = jnp.minimum(p["engine.order"] * engine_speed / TWO_PI, f_max)
    slip0 = axis.slip_speed
    slip = jnp.where(axis.has_gear & ~is_engaged, slip0 * (1.0 - jnp.clip(sync.progress, 0.0, 1.0)), 0.0)
    grinding = forces.released & forces.wall_on
    f_grind = jnp.minimum(slip * p["grind.teeth"] / TWO_PI, f_max)
    grind_amp = jnp.where(grinding & (slip0 > 0.0), p["grind.force"] * slip / jnp.maximum(slip0, 1e-12), 0.0)
    hit_end = (state.click_armed > 0.5) & axis.has_gear & (axis.travel >= p["end_stop.position"])
    envelope = jnp.where(hit_end, 1.0, state.click_envelope)
    click_phase = jnp.where(hit_end, 0.0, state.click_phase)
    force = (
        p["engine.vibration_force"] * jnp.sin(TWO_PI * state.engine_phase)
        + grind_amp * jnp.sin(TWO_PI * state.grind_phase)
        + p["click.force"] * envelope * jnp.sin(TWO_PI * click_phase)
    )
    return Vibrations(force, f_engine, slip, grinding, f_grind, hit_end, envelope, click_phase)


def phase_signal(p: Values, axis: ShiftAxis, sync: Rearmed, forces: ShiftForces, is_engaged):
    """The shift phase 1..8 (docs/physics.md section 2) from the travel and the synchronizer's progress."""
    u = axis.travel
    u_sync = p["sync.position"]
    u_dog = p["second_bump.position"] - 0.5 * p["second_bump.width"]
    end = p["end_stop.position"]
    w_ig = p["detent.in_gear_width"]
    leaving = is_engaged & (axis.rate < -FRICTION_SPEED) & (u >= end - w_ig) & (u < end)
    return jnp.where(
        is_engaged,
        jnp.where(leaving, 1.0, 8.0),
        jnp.where(
            sync.in_free,
            2.0,
            jnp.where(
                ~forces.released,
                jnp.where(u <= u_sync, 3.0, 4.0),
                jnp.where(
                    u < u_sync + p["release.width"],
                    5.0,
                    jnp.where(u < u_dog, 6.0, jnp.where(u < end - w_ig, 7.0, 8.0)),
                ),
            ),
        ),
    )


def step(
    p: Values, gate: Values, operating: Values, state: jnp.ndarray, lever: jnp.ndarray, dt: float | jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, dict[str, jnp.ndarray]]:
    """One model step: new state (N_STATE,), hand force (2,) N, signals (scalars)."""
    x, y, vx, vy = lever[0], lever[1], lever[2], lever[3]
    fx_gate, fy_gate = gate_hand_force(gate, x, y, vx, vy)
    st = BehaviouralState.from_flat(state)
    axis = shift_axis(p, gate, x, y, vx)
    sync = rearm(p, axis, st)
    is_engaged = st.engaged_gear > 0.5
    forces = shift_forces(p, gate, axis, sync, is_engaged, x)
    vib = vibrations(p, operating, st, axis, sync, forces, is_engaged)
    fx = (
        fx_gate
        + axis.side * (forces.total + forces.latch)
        + vib.force
        + p["knob.damping"] * vx
        + p["knob.friction"] * jnp.clip(vx / FRICTION_SPEED, -1.0, 1.0)
    )

    # State update.
    u, end, w_ig = axis.travel, p["end_stop.position"], p["detent.in_gear_width"]
    u_dog = p["second_bump.position"] - 0.5 * p["second_bump.width"]
    q_new = sync.progress + forces.wall * dt / axis.impulse
    engage_now = ~is_engaged & axis.has_gear & forces.synced & (u >= end - w_ig)
    engaged_new = jnp.where(
        engage_now, axis.gear.astype(jnp.float64), jnp.where(is_engaged & (u < u_dog), 0.0, st.engaged_gear)
    )
    f_max = p["effects.max_frequency"]
    new_state = BehaviouralState(
        sync_progress=q_new,
        armed=sync.armed,
        tooth_phase=sync.tooth_phase,
        engaged_gear=engaged_new,
        engine_phase=_frac(st.engine_phase + vib.engine_frequency * dt),
        grind_phase=jnp.where(vib.grinding, _frac(st.grind_phase + vib.grind_frequency * dt), 0.0),
        click_armed=jnp.where(vib.click_fired, 0.0, jnp.where(u < end - w_ig, 1.0, st.click_armed)),
        click_envelope=vib.click_envelope * jnp.maximum(1.0 - dt / p["click.decay_time"], 0.0),
        click_phase=_frac(vib.click_phase + jnp.minimum(p["click.frequency"], f_max) * dt),
    )
    signals = {
        "engaged_gear": engaged_new,
        "target_gear": axis.gear.astype(jnp.float64),
        "plane": axis.plane.astype(jnp.float64),
        "phase": phase_signal(p, axis, sync, forces, is_engaged),
        "slip_speed": vib.slip,
        "sync_progress": jnp.clip(q_new, 0.0, 1.0),
        "blocking_force": forces.wall,
        "tooth_phase": sync.tooth_phase,
        "second_bump_size": forces.second_bump_size,
    }
    return new_state.to_flat(), jnp.stack([fx, fy_gate]), signals
