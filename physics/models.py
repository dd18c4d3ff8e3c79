"""The model kinds behind one interface, so simulation, rendering and fitting treat them alike.

A `ModelKind` bundles a model's step, its initial state for a shift set-up, and where its knob starts and
ends. Shift set-up numbers come as one array `setup = [gear_a, gear_b, engaged_side, input_speed (rad/s),
vehicle_speed (m/s), plane_y (m), plane_y_old (m), side_old, side_new]` (see `simulate.ShiftSetup`; the
sides are -1 for a gear at -x, +1 at +x, 0 for neutral).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import jax.numpy as jnp

from . import (
    jaxconfig,  # noqa: F401  (float64)
    physical,
)


@dataclass(frozen=True)
class ModelKind:
    name: str
    signal_names: tuple[str, ...]
    prepare: Callable  # (params) -> what step reads: params plus derived constants, computed once per run
    step: Callable
    initial_state: Callable  # (params, gate, operating, setup) -> state
    knob_start: Callable  # (params, gate, setup) -> knob position at the start, m
    knob_end: Callable  # (params, gate) -> knob position in the target gear, m
    outer_mass: Callable  # (params) -> mass moved by the hand offline, kg
    vehicle_speed_in_gear: Callable  # (params, gear_code, input_speed) -> m/s, or None (no driveline)
    needs_setup: bool = False  # step takes the set-up array as a last argument (the path along the gate)


def _physical_initial_state(p, gate, operating, setup):
    del gate
    return physical.initial_state(
        p, operating, setup[0], setup[1], setup[2], setup[3], setup[4], operating["operating.tooth_phase"]
    )


def _physical_knob_start(p, gate, setup):
    del gate
    return setup[2] * p["sync.engaged_travel"] * p["linkage.ratio"]


def _physical_knob_end(p, gate):
    del gate
    return p["sync.engaged_travel"] * p["linkage.ratio"]


def _physical_vehicle_speed(p, gear_code, input_speed):
    ratio = float(p["gearbox.ratios"][int(gear_code) - 1])
    return float(input_speed / (ratio * p["driveline.final_drive"]) * p["driveline.wheel_radius"])


PHYSICAL = ModelKind(
    name="physical",
    signal_names=physical.SIGNAL_NAMES,
    prepare=physical.prepare,
    step=physical.step,
    initial_state=_physical_initial_state,
    knob_start=_physical_knob_start,
    knob_end=_physical_knob_end,
    outer_mass=lambda p: p["linkage.outer_mass"] + jnp.zeros(()),
    vehicle_speed_in_gear=_physical_vehicle_speed,
)


def model_kind(kind: str) -> ModelKind:
    """The simulation interface of a kind (`physical` or `behavioural`)."""
    if kind == "physical":
        return PHYSICAL
    if kind == "behavioural":
        from .behavioural_rig import BEHAVIOURAL

        return BEHAVIOURAL
    raise KeyError(kind)
