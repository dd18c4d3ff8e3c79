"""The virtual drive's mechanics, per axis at the knob: the plant, its force loop and the sub-step integration.

Per axis (shift x, select y; SI at the knob): lever mass, viscous and Coulomb friction, a motor with a force
limit and a first-order force bandwidth, the rig's mechanical end stops, and a load cell that measures the
hand force. The drive renders its latest command with the impedance law

    F = force - stiffness (x - ref_position) - damping (v - ref_velocity)      (mode IMPEDANCE; FORCE: F = force)

at every sub-step, integrated semi-implicitly with exact Coulomb stiction (`integrate`). Its load-cell force
loop (`AxisPlant.force_loop_gain`) sets the motor to F + gain (load cell + F), so that the hand feels -F with
the lever's own mass and friction divided by 1 + gain, as on a rig whose drive renders the mass; the gain is
set from the knob mass the host asks for (`force_loop_gain`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from physics.errors import UserError
from runtime.interfaces import AxisCommand


@dataclass(frozen=True)
class AxisPlant:
    """Mechanics of one axis at the knob.

    - `mass_kg`: lever and drive inertia reflected to the knob.
    - `viscous_Ns_per_m`, `coulomb_N`: friction of the mechanism.
    - `force_limit_N`: most force the motor delivers (keep within the DBC's `Command_*.Force`).
    - `bandwidth_Hz`: first-order force bandwidth of the motor (current loop and gearbox).
    - `stop_low_m`, `stop_high_m`: the rig's mechanical end stops, outside the gate's travel.
    - `load_cell_noise_N`: standard deviation of the load-cell noise per sample.
    - `force_loop_gain`: gain of the drive's load-cell force loop, which drives the error between the measured
      hand force and the rendered force to zero: the lever's own mass and friction appear divided by
      1 + gain (0: open-loop force control, the hand also feels the mechanism). Like the drive of
      `docs/references.md [1] section 2.1`, which renders a mass of its own choosing; 5-10 is a stiff loop for
      a 0.5 kg lever. This is the loop's highest gain: the `Control` frame's `RenderedMass_*` (the profile's
      knob mass) sets the gain to `mass_kg / rendered - 1`, within [`MIN_FORCE_LOOP_GAIN`, `force_loop_gain`];
      0 there keeps the highest.
    """

    mass_kg: float = 0.5
    viscous_Ns_per_m: float = 2.0
    coulomb_N: float = 1.0
    force_limit_N: float = 300.0
    bandwidth_Hz: float = 1000.0
    stop_low_m: float = -0.075
    stop_high_m: float = 0.075
    load_cell_noise_N: float = 0.05
    force_loop_gain: float = 9.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "force_limit_N", "bandwidth_Hz"):
            if not getattr(self, name) > 0.0:
                raise UserError(f"virtual actuator {name}: {getattr(self, name)} must be > 0")
        for name in ("viscous_Ns_per_m", "coulomb_N", "load_cell_noise_N", "force_loop_gain"):
            if not getattr(self, name) >= 0.0:
                raise UserError(f"virtual actuator {name}: {getattr(self, name)} must be >= 0")
        if not self.stop_low_m < 0.0 < self.stop_high_m:
            raise UserError(f"virtual actuator end stops {self.stop_low_m} .. {self.stop_high_m} m must bracket 0")


# A force loop of negative gain renders more mass than the lever has (it lets the measured hand force act
# only partly); at -0.6 the hand feels 2.5 times the lever's mass, the heaviest knob of the stock library.
MIN_FORCE_LOOP_GAIN = -0.6


def force_loop_gain(plant: AxisPlant, rendered_mass_kg: float) -> float:
    """The force-loop gain at which the hand feels `rendered_mass_kg` at the knob (<= 0: the lightest)."""
    if not rendered_mass_kg > 0.0:
        return plant.force_loop_gain
    return min(plant.force_loop_gain, max(MIN_FORCE_LOOP_GAIN, plant.mass_kg / rendered_mass_kg - 1.0))


SHIFT_PLANT = AxisPlant()
SELECT_PLANT = AxisPlant(mass_kg=0.4, stop_low_m=-0.05, stop_high_m=0.05)


class PlantAxis:
    """State and constants of one axis for a sub-step of `dt` s, kept as plain floats for the sub-step loop.

    State: `x` (m), `v` (m/s), `motor` (motor force, N), `load_cell` (the latest reading: hand force + noise, N),
    `command` (the drive's latest command) and `gain` (the force loop's gain, set by the host's rendered mass).
    """

    __slots__ = (
        "x", "v", "motor", "dt_m", "friction_dv", "viscous", "force_limit", "alpha", "low", "high",
        "noise", "gain", "load_cell", "command",
    )  # fmt: skip

    def __init__(self, plant: AxisPlant, dt: float, position: float):
        self.x = position
        self.v = 0.0
        self.motor = 0.0
        self.dt_m = dt / plant.mass_kg
        self.friction_dv = plant.coulomb_N * dt / plant.mass_kg
        self.viscous = plant.viscous_Ns_per_m
        self.force_limit = plant.force_limit_N
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * plant.bandwidth_Hz * dt)
        self.low = plant.stop_low_m
        self.high = plant.stop_high_m
        self.noise = plant.load_cell_noise_N
        self.gain = plant.force_loop_gain
        self.load_cell = 0.0
        self.command = AxisCommand()


@dataclass(frozen=True)
class EndStops:
    """The rig's mechanical end stops as a one-sided spring-damper: `stiffness_N_per_m`, `damping_Ns_per_m`."""

    stiffness_N_per_m: float
    damping_Ns_per_m: float


def integrate(axis: PlantAxis, n: int, dt: float, hand: float, stops: EndStops, enabled: bool, impedance: bool) -> None:
    """Advance `axis` by `n` sub-steps of `dt` s with the hand force `hand` (N) held; the motor follows the
    impedance law (`impedance`, else the force alone) while `enabled`, and fades to zero otherwise."""
    ks, cs = stops.stiffness_N_per_m, stops.damping_Ns_per_m
    x, v, motor = axis.x, axis.v, axis.motor
    dt_m, friction_dv, viscous = axis.dt_m, axis.friction_dv, axis.viscous
    limit, alpha, low, high = axis.force_limit, axis.alpha, axis.low, axis.high
    gain, load_cell = axis.gain, axis.load_cell
    cmd = axis.command
    force, stiffness, damping = cmd.force_N, cmd.stiffness_N_per_m, cmd.damping_Ns_per_m
    x_ref, v_ref = cmd.ref_position_m, cmd.ref_velocity_m_s
    for _ in range(n):
        if enabled:
            law = force - stiffness * (x - x_ref) - damping * (v - v_ref) if impedance else force
            target = law + gain * (load_cell + law)  # the hand should feel -law
            if target > limit:
                target = limit
            elif target < -limit:
                target = -limit
        else:
            target = 0.0
        motor += alpha * (target - motor)
        total = motor + hand - viscous * v
        if x > high:
            stop = ks * (x - high) + cs * v
            if stop > 0.0:
                total -= stop
        elif x < low:
            stop = ks * (low - x) - cs * v
            if stop > 0.0:
                total += stop
        v += total * dt_m
        if v > friction_dv:
            v -= friction_dv
        elif v < -friction_dv:
            v += friction_dv
        else:
            v = 0.0
        x += v * dt
    axis.x, axis.v, axis.motor = x, v, motor
