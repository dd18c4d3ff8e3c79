"""The behavioural feel model: a shift in engineers' words, on the same H-gate as the physical model.

Same contract as the physical model, so one renderer wraps both:

```
init_state(p, gate, operating, engaged_gear) -> state (N_STATE,) float64
step(p, gate, operating, state, lever, dt) -> (state, hand_force (2,), signals)
```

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

**Phase signal** (reference/physics.md section 2): 1 leaving the gear, 2 neutral and free travel,
3 pre-sync, 4 blocking, 5 release, 6 free fly, 7 engagement (second bump, or grinding at the dog teeth),
8 final travel and in gear.
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from .gate import FRICTION_SPEED, bump, contact, detent, gate_hand_force, notch, plane_gears, plane_index
from .gears import GOLDEN

# State vector layout.
Q, ARMED, TOOTH_PHASE, ENGAGED, ENGINE_PHASE, GRIND_PHASE, CLICK_ARMED, CLICK_ENVELOPE, CLICK_PHASE = range(9)
N_STATE = 9
STATE_NAMES = (
    "sync_progress", "armed", "tooth_phase", "engaged_gear", "engine_phase", "grind_phase", "click_armed",
    "click_envelope", "click_phase",
)  # fmt: skip
SIGNAL_NAMES = (
    "engaged_gear", "target_gear", "plane", "phase", "slip_speed", "sync_progress", "blocking_force", "tooth_phase",
    "second_bump_size",
)  # fmt: skip
TWO_PI = 2.0 * np.pi

Values = Mapping[str, jnp.ndarray]


def init_state(p: Values, gate: Values, operating: Values, engaged_gear: int | jnp.ndarray) -> jnp.ndarray:
    """State (N_STATE,) float64 of a knob at rest in neutral (`engaged_gear` 0) or in gear 1..6 / 7 = R.

    The knob is expected at `physics.gate.gear_position(gate, engaged_gear)`; `engaged_gear` may be traced.
    """
    gear = jnp.asarray(engaged_gear, jnp.float64)
    in_gear = jnp.where(gear != 0.0, 1.0, 0.0)
    zero = jnp.zeros((), jnp.float64)
    state = [zero] * N_STATE
    state[Q] = in_gear
    state[ARMED] = 1.0 - in_gear
    state[TOOTH_PHASE] = jnp.asarray(operating["operating.tooth_phase"], jnp.float64)
    state[ENGAGED] = gear
    state[CLICK_ARMED] = 1.0 - in_gear
    return jnp.stack(state)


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


def step(
    p: Values, gate: Values, operating: Values, state: jnp.ndarray, lever: jnp.ndarray, dt: float | jnp.ndarray
) -> tuple[jnp.ndarray, jnp.ndarray, dict[str, jnp.ndarray]]:
    """One model step: new state (N_STATE,), hand force (2,) N, signals (scalars)."""
    x, y, vx, vy = lever[0], lever[1], lever[2], lever[3]
    fx_gate, fy_gate = gate_hand_force(gate, x, y, vx, vy)

    plane = plane_index(gate, y)
    g_minus, g_plus = plane_gears(gate, plane)
    s = jnp.where(x >= 0.0, 1.0, -1.0)
    gear = jnp.where(x >= 0.0, g_plus, g_minus)
    has_gear = gear != 0
    stretch = gate["gate.travel_scale"][plane]
    u = jnp.abs(x) / stretch
    vu = s * vx / stretch
    fscale = _per_gear(p["gear.force_scale"], gear)
    impulse = p["sync.impulse"] * _per_gear(p["gear.impulse_scale"], gear)
    slip0 = p["sync.slip_speed"] * _per_gear(p["gear.slip_scale"], gear)

    q, armed, phi = state[Q], state[ARMED], state[TOOTH_PHASE]
    engaged = state[ENGAGED]

    # Re-arm in free travel; a shift that leaves it starts with the next tooth phase.
    free = p["travel.free"]
    in_free = u < free
    new_shift = (armed > 0.5) & ~in_free
    phi = jnp.where(new_shift, _frac(phi + GOLDEN), phi)
    armed = jnp.where(in_free, 1.0, jnp.where(new_shift, 0.0, armed))
    q = jnp.where(in_free, 0.0, q)

    released = q >= p["sync.release_fraction"]
    synced = q >= 1.0
    is_engaged = engaged > 0.5

    u_sync = p["sync.position"]
    w2 = p["second_bump.width"]
    u_dog = p["second_bump.position"] - 0.5 * w2
    end = p["end_stop.position"]
    w_ig = p["detent.in_gear_width"]
    w_rel = p["release.width"]

    # Blocking wall (chamfers), or the dog teeth after an early release; it takes the hand's impulse.
    wall_at = jnp.where(released, u_dog, u_sync)
    pen = u - wall_at
    wall_on = has_gear & ~synced & (pen > 0.0)
    f_wall = jnp.where(wall_on, contact(p["sync.wall_stiffness"], p["sync.wall_damping"], pen, vu), 0.0)

    # Second bump over the tooth phase.
    gap = p["second_bump.gap_fraction"]
    size = jnp.clip((4.0 * phi * (1.0 - phi) - gap) / (1.0 - gap), 0.0, 1.0)
    start = u_dog + 0.5 * (1.0 - size) * w2
    f_second = p["second_bump.force"] * size * bump((u - start) / (w2 * (0.5 + 0.5 * size)))

    engaging = ~is_engaged
    features = (
        p["detent.neutral_force"] * detent(u / p["detent.neutral_width"])
        + p["presync.force"] * bump((u - free) / p["presync.width"])
        + jnp.where(
            released & engaging & (u > u_sync), p["release.force"] * jnp.clip(1.0 - (u - u_sync) / w_rel, 0.0, 1.0), 0.0
        )
        + jnp.where((u > u_sync) & (u < end - w_ig), p["free_fly.drag"] * jnp.clip(vu / FRICTION_SPEED, -1.0, 1.0), 0.0)
        + jnp.where(synced & engaging, f_second, 0.0)
        - p["detent.in_gear_force"] * detent((end - u) / w_ig)
        + _table(u, p["curve.position"], p["curve.force"])
    )
    f_end = contact(p["end_stop.stiffness"], p["end_stop.damping"], u - end, vu)
    f_u = fscale * features + f_wall + f_end
    latch = jnp.where(
        has_gear, p["latch.force"] * notch((jnp.abs(x) - gate["gate.lane_width"]) / p["latch.width"] + 0.5), 0.0
    )

    # Vibrations: phases in cycles, frequencies capped.
    f_max = p["effects.max_frequency"]
    engine_speed = jnp.where(is_engaged, operating["operating.shift_speed"], operating["operating.neutral_input_speed"])
    f_engine = jnp.minimum(p["engine.order"] * engine_speed / TWO_PI, f_max)
    slip = jnp.where(has_gear & ~is_engaged, slip0 * (1.0 - jnp.clip(q, 0.0, 1.0)), 0.0)
    grinding = released & wall_on
    f_grind = jnp.minimum(slip * p["grind.teeth"] / TWO_PI, f_max)
    grind_amp = jnp.where(grinding & (slip0 > 0.0), p["grind.force"] * slip / jnp.maximum(slip0, 1e-12), 0.0)
    hit_end = (state[CLICK_ARMED] > 0.5) & has_gear & (u >= end)
    envelope = jnp.where(hit_end, 1.0, state[CLICK_ENVELOPE])
    click_phase = jnp.where(hit_end, 0.0, state[CLICK_PHASE])
    vibration = (
        p["engine.vibration_force"] * jnp.sin(TWO_PI * state[ENGINE_PHASE])
        + grind_amp * jnp.sin(TWO_PI * state[GRIND_PHASE])
        + p["click.force"] * envelope * jnp.sin(TWO_PI * click_phase)
    )

    fx = (
        fx_gate
        + s * (f_u + latch)
        + vibration
        + p["knob.damping"] * vx
        + p["knob.friction"] * jnp.clip(vx / FRICTION_SPEED, -1.0, 1.0)
    )
    hand_force = jnp.stack([fx, fy_gate])

    # State update.
    q_new = q + f_wall * dt / impulse
    engage_now = engaging & has_gear & synced & (u >= end - w_ig)
    engaged_new = jnp.where(engage_now, gear.astype(jnp.float64), jnp.where(is_engaged & (u < u_dog), 0.0, engaged))
    click_armed = jnp.where(hit_end, 0.0, jnp.where(u < end - w_ig, 1.0, state[CLICK_ARMED]))
    new_state = jnp.stack(
        [
            q_new,
            armed,
            phi,
            engaged_new,
            _frac(state[ENGINE_PHASE] + f_engine * dt),
            jnp.where(grinding, _frac(state[GRIND_PHASE] + f_grind * dt), 0.0),
            click_armed,
            envelope * jnp.maximum(1.0 - dt / p["click.decay_time"], 0.0),
            _frac(click_phase + jnp.minimum(p["click.frequency"], f_max) * dt),
        ]
    )

    leaving = is_engaged & (vu < -FRICTION_SPEED) & (u >= end - w_ig) & (u < end)
    phase = jnp.where(
        is_engaged,
        jnp.where(leaving, 1.0, 8.0),
        jnp.where(
            in_free,
            2.0,
            jnp.where(
                ~released,
                jnp.where(u <= u_sync, 3.0, 4.0),
                jnp.where(u < u_sync + w_rel, 5.0, jnp.where(u < u_dog, 6.0, jnp.where(u < end - w_ig, 7.0, 8.0))),
            ),
        ),
    )
    signals = {
        "engaged_gear": engaged_new,
        "target_gear": gear.astype(jnp.float64),
        "plane": plane.astype(jnp.float64),
        "phase": phase,
        "slip_speed": slip,
        "sync_progress": jnp.clip(q_new, 0.0, 1.0),
        "blocking_force": f_wall,
        "tooth_phase": phi,
        "second_bump_size": size,
    }
    return new_state, hand_force, signals
