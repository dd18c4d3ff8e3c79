"""Contracts between the parts of the edge runtime.

Everything that crosses a boundary inside the rig is a fixed-size record of SI floats:

- the actuator link (CAN) produces `Feedback` and consumes `AxisCommand` pairs;
- a compiled renderer (`physics.render`) maps a lever state to an `AxisCommand` pair each tick.

Axis order is always (shift x, select y). Sign convention: positive force pushes the lever towards
positive position. `AxisCommand.force_N` is the force the drive applies to the lever; a hand holding
the lever still feels (and the load cell measures) the opposite.

The drive renders between ticks, at its own rate, the local impedance law

    F(x, v) = force_N - stiffness_N_per_m * (x - ref_position_m) - damping_Ns_per_m * (v - ref_velocity_m_s)
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np

AXES = ("shift", "select")


@dataclass(frozen=True, slots=True)
class AxisCommand:
    """Set-point of one axis: a force plus a local impedance about a reference state."""

    force_N: float = 0.0
    stiffness_N_per_m: float = 0.0
    damping_Ns_per_m: float = 0.0
    ref_position_m: float = 0.0
    ref_velocity_m_s: float = 0.0

    def force_at(self, position_m: float, velocity_m_s: float) -> float:
        """Force of the local impedance law at a lever state, N."""
        return (
            self.force_N
            - self.stiffness_N_per_m * (position_m - self.ref_position_m)
            - self.damping_Ns_per_m * (velocity_m_s - self.ref_velocity_m_s)
        )


class DriveStatus(IntEnum):
    """State the drive reports in its feedback frame."""

    DISABLED = 0
    ENABLED = 1
    FAULT = 2


@dataclass(frozen=True, slots=True)
class Feedback:
    """One decoded feedback sample from the actuator.

    position_m, velocity_m_s, load_cell_N: (2,) per axis (shift, select), at the knob.
    load_cell_N is the force the hand applies to the lever.
    """

    time_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    load_cell_N: np.ndarray
    status: DriveStatus = DriveStatus.DISABLED
    fault_code: int = 0


@dataclass(slots=True)
class BadFrameCounts:
    """Frames received and dropped by the actuator link, by cause."""

    crc: int = 0
    counter: int = 0
    unknown_id: int = 0
    length: int = 0
    decode: int = 0
    extra: dict[str, int] = field(default_factory=dict)

    @property
    def total(self) -> int:
        return self.crc + self.counter + self.unknown_id + self.length + self.decode + sum(self.extra.values())
