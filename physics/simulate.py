"""Offline simulation of one shift: a manoeuvre drives the knob, a model answers, metrics accumulate.

The same model step the rig renders with is integrated here with a fixed step in `lax.scan`
(default 0.1 ms). Parameters, the operating point and the manoeuvre's numbers are JAX arguments: a new
profile of the same kind, a new push force or a new tooth phase reuses the compiled function.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import jaxconfig  # noqa: F401  (float64)
from . import metrics as metrics_mod
from .errors import Problem, ProfileError
from .gears import GEAR_NAMES, gear_code, parse_shift
from .kind import ModelKind
from .lanes import stage
from .maneuvers import ForceManeuver, PositionManeuver, RobotManeuver
from .registry import model_kind

KNOB_COLUMNS = ("time_s", "knob_position_m", "knob_velocity_m_s", "knob_force_N", "mechanism_force_N")


@dataclass(frozen=True)
class ShiftSetup:
    """Numbers that start a shift A-B: the plane's gears, where the sleeve starts, the speeds.

    The shift is simulated on one plane whose backward side (-x) carries the old gear and whose forward
    side (+x) the new one; for gears of different planes this folds the select motion out (the H-gate
    renderer does the select motion for real).
    """

    gear_from: str
    gear_to: str
    gear_a: int
    gear_b: int
    engaged_side: float
    input_speed: float
    vehicle_speed: float
    plane_y: float
    plane_y_old: float
    side_old: float
    side_new: float

    @property
    def name(self) -> str:
        return f"{self.gear_from}-{self.gear_to}"


def jnp_values(values: dict[str, np.ndarray]) -> dict[str, jax.Array]:
    return {k: jnp.asarray(v, jnp.float64) for k, v in values.items()}


@dataclass(frozen=True)
class SimInput:
    """Everything a run needs, as JAX pytrees: model parameters, gate, operating point, setup numbers."""

    kind: str
    params: dict
    gate: dict
    operating: dict
    setup: ShiftSetup
    dt: float


def sim_input(profile, shift: str | None = None, overrides: dict[str, np.ndarray] | None = None) -> SimInput:
    """Build the inputs of a run from a profile (and optionally a shift other than its own)."""
    from .gate_params import GATE_LAYOUTS, LAYOUT_NAMES

    field = "operating.shift" if shift is None else "--shift"
    text = profile.shift if shift is None else shift
    a, b = parse_shift(text, field)
    params = dict(profile.parameters)
    if overrides:
        params.update(overrides)
    operating = dict(profile.operating)
    model = model_kind(profile.kind)
    layout = GATE_LAYOUTS[LAYOUT_NAMES[int(profile.gate["gate.layout"])]]
    home = int(profile.gate["gate.home_plane"])
    _check_gears_in_gate(text, field, (a, b), layout)
    pitch = float(profile.gate["gate.plane_pitch"])

    def place(gear):
        k = next(i for i, plane in enumerate(layout) if gear in plane)
        return (k - home) * pitch, (-1.0 if layout[k][0] == gear else 1.0)

    plane_y, side_new = place(b)
    plane_y_old, side_old = place(a) if a != "N" else (plane_y, 0.0)
    plane_index = next(i for i, plane in enumerate(layout) if b in plane)
    if a == "N":
        partner = [g for g in layout[plane_index] if g and g != b]
        gear_a = gear_code(partner[0]) if partner else 0
        side, w_in = 0.0, float(operating["operating.neutral_input_speed"])
        v_vehicle = float(operating["operating.vehicle_speed"])
    else:
        gear_a, side = gear_code(a), -1.0
        w_in = float(operating["operating.shift_speed"])
        v_vehicle = model.vehicle_speed_in_gear(params, gear_code(a), w_in)
        if v_vehicle is None:
            v_vehicle = float(operating["operating.vehicle_speed"])
    operating["operating.vehicle_speed"] = np.float64(v_vehicle)
    setup = ShiftSetup(a, b, gear_a, gear_code(b), side, w_in, v_vehicle, plane_y, plane_y_old, side_old, side_new)
    return SimInput(
        profile.kind,
        jnp_values(params),
        jnp_values(profile.gate),
        jnp_values(operating),
        setup,
        float(profile.limits["limits.model_step"]),
    )


def _check_gears_in_gate(text: str, field: str, gears: tuple[str, str], layout) -> None:
    """A `ProfileError` naming `field` when a gear of the shift is not in the gate's layout."""
    present = {g for plane in layout for g in plane if g}
    for gear in gears:
        if gear != "N" and gear not in present:
            have = " ".join(["N", *(g for g in GEAR_NAMES if g in present)])
            raise ProfileError([Problem(field, f"{text!r}: the gate has no gear {gear} (it has {have})")])


class SetupArrays(NamedTuple):
    """The numbers of a `ShiftSetup` as float64 JAX scalars: what the model kinds read (`ModelKind.initial_state`,
    `knob_start`, a step that `needs_setup`). Sides are -1 for a gear at -x, +1 at +x, 0 for neutral."""

    gear_a: jax.Array  # gear code of the plane's side at -x (the old gear, or the partner of the target)
    gear_b: jax.Array  # gear code at +x (the target)
    engaged_side: jax.Array  # -1: the shift starts in gear A; 0: in neutral
    input_speed: jax.Array  # rad/s when the clutch opens
    vehicle_speed: jax.Array  # m/s
    plane_y: jax.Array  # select position of the target's plane, m
    plane_y_old: jax.Array  # select position of the old gear's plane, m
    side_old: jax.Array  # side of the old gear in its plane
    side_new: jax.Array  # side of the target in its plane

    @classmethod
    def from_flat(cls, flat: jax.Array) -> SetupArrays:
        """The named numbers of a flat vector (SETUP_SIZE,)."""
        return cls(*(flat[i] for i in range(len(cls._fields))))

    def to_flat(self) -> jax.Array:
        """The flat vector (SETUP_SIZE,) float64 that batches stack along a leading lane axis."""
        return jnp.stack(self).astype(jnp.float64)


SETUP_SIZE = len(SetupArrays._fields)


def setup_arrays(setup: ShiftSetup) -> jax.Array:
    """The set-up numbers of a shift as the flat vector (SETUP_SIZE,) float64 that `run_shift_loop` takes."""
    return SetupArrays(*(getattr(setup, name) for name in SetupArrays._fields)).to_flat()


# Scan unrolling of the simulation loop. XLA compiles the whole loop into one function (physics/jaxconfig.py), so
# unrolling saves no per-step dispatch and only lengthens the body (docs/performance.md, Physics).
UNROLL = 1


@partial(jax.jit, static_argnames=("kind", "n_steps", "record", "position", "unroll"))
def run_shift_loop(kind, params, gate, operating, setup_arr, maneuver, n_steps, dt, record, position, unroll=UNROLL):
    """One shift of `n_steps` model steps in `lax.scan`: `(metrics, rows, final state)`.

    `setup_arr` is `setup_arrays(...)` (SETUP_SIZE,); `maneuver` a Force/RobotManeuver, or with `position` the
    arrays of `position_arrays`; with `record`, `rows` is `(columns (n_steps, 4 + signals), states (n_steps, S))`:
    the knob's position, speed and force, the mechanism's force, then every signal of the kind (`record` True) or
    the signals named in `record` (a tuple of names; the others are not computed where nothing else needs them).
    """
    model: ModelKind = model_kind(kind)
    signals = model.signal_names if record is True else tuple(record or ())
    recording = record is True or isinstance(record, tuple)  # () records the knob and mechanism columns alone
    setup = SetupArrays.from_flat(setup_arr)
    state0 = model.initial_state(params, gate, operating, setup)
    prepared = model.prepare(params)
    knob0 = model.knob_start(params, gate, setup)
    m_outer = model.outer_mass(params)
    acc0 = metrics_mod.init(knob0)

    def body(carry, i):
        state, xk, vk, acc = carry
        t = i * dt
        if position:
            xk, vk, ak = maneuver[0][i], maneuver[1][i], maneuver[2][i]
        lever = jnp.stack([xk, jnp.broadcast_to(setup.plane_y, jnp.shape(xk)), vk, jnp.zeros_like(xk)])
        extra = (setup,) if model.needs_setup else ()
        state_next, hand, sig = model.step(prepared, gate, operating, state, lever, dt, *extra)
        mech = hand[0]
        if position:
            knob_force = mech + m_outer * ak
            xk_next, vk_next = xk, vk
        else:
            knob_force = stage(maneuver.applied_force(t, xk, vk), xk)
            vk_next = vk + (knob_force - mech) / m_outer * dt
            xk_next = xk + vk_next * dt
        acc = metrics_mod.update(
            acc, t, dt, xk, knob_force, sig["phase"], sig["slip_speed_rad_s"], sig["dog_axial_force_N"]
        )
        out = None
        if recording:
            out = (jnp.stack([xk, vk, knob_force, mech] + [sig[name] for name in signals]), state)
        return (state_next, xk_next, vk_next, acc), out

    init = (state0, knob0, jnp.zeros_like(knob0), acc0)
    (state, _, _, acc), rows = jax.lax.scan(body, init, jnp.arange(n_steps), unroll=unroll)
    return metrics_mod.finish(acc), rows, state


@dataclass
class Trace:
    """A recorded run: columns by name (one row per model step) and the metrics."""

    columns: dict[str, np.ndarray]
    metrics: dict[str, float]
    setup: ShiftSetup
    states: np.ndarray | None = None  # (n_steps, state_size): the model state at the start of each step

    def write_csv(self, path) -> None:
        names = list(self.columns)
        data = np.column_stack([self.columns[n] for n in names])
        np.savetxt(path, data, delimiter=",", header=",".join(names), comments="", fmt="%.9g")


def default_maneuver(sim: SimInput, kind: str = "robot", push_force_N: float = 80.0):
    """The manoeuvre of a kind with defaults matched to the profile's travel."""
    model = model_kind(sim.kind)
    start = float(model.knob_start(sim.params, sim.gate, SetupArrays.from_flat(setup_arrays(sim.setup))))
    end = float(model.knob_end(sim.params, sim.gate))
    if kind == "robot":
        return RobotManeuver(start_m=start, target_m=end + 0.02)
    if kind == "force":
        return ForceManeuver(push_force_N=push_force_N)
    raise ValueError(kind)


def simulate(sim: SimInput, maneuver, duration_s: float = 1.0, record: bool = True) -> Trace:
    """Run one shift. `maneuver`: a Force/Robot/PositionManeuver. Returns the trace (if recorded) and metrics."""
    n_steps = int(round(duration_s / sim.dt))
    position = isinstance(maneuver, PositionManeuver)
    man = position_arrays(maneuver, sim.dt, n_steps) if position else maneuver
    if position:
        n_steps = int(man[0].shape[0])
    m, rows, _ = run_shift_loop(
        sim.kind, sim.params, sim.gate, sim.operating, setup_arrays(sim.setup), man, n_steps, sim.dt, record, position
    )
    metrics = {k: float(v) for k, v in m.items()}
    columns: dict[str, np.ndarray] = {}
    states = None
    if record:
        rows, states = np.asarray(rows[0]), np.asarray(rows[1])
        columns["time_s"] = sim.dt * np.arange(n_steps)
        for j, name in enumerate(KNOB_COLUMNS[1:]):
            columns[name] = rows[:, j]
        for j, name in enumerate(model_kind(sim.kind).signal_names):
            columns[name] = rows[:, len(KNOB_COLUMNS) - 1 + j]
    return Trace(columns, metrics, sim.setup, states)


def position_arrays(maneuver: PositionManeuver, dt: float, n_max: int):
    x = np.asarray(maneuver.positions_m, np.float64)
    v = np.asarray(maneuver.velocities_m_s, np.float64)
    a = np.gradient(v, dt) if v.size > 1 else np.zeros_like(v)
    return jnp.asarray(x), jnp.asarray(v), jnp.asarray(a)
