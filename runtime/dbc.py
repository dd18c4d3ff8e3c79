"""The actuator protocol's DBC (`runtime/actuator.dbc`), loaded once, and the ranges it can carry.

The DBC is the one home of the protocol's facts: its messages and cycle times (`runtime.can_codec`) and the
largest force, stiffness, damping and velocity a frame carries (`protocol_limits`), which bound what the rig
configuration (`runtime.config`) accepts.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from runtime.python_can import cantools

if TYPE_CHECKING:
    from cantools.database.can.database import Database

DEFAULT_DBC_PATH = Path(__file__).with_name("actuator.dbc")


@functools.cache
def _load(path: Path) -> Database:
    return cantools.database.load_file(str(path), strict=True)


def load_dbc(path: str | Path = DEFAULT_DBC_PATH) -> Database:
    """The cantools database of the DBC at `path`, parsed once per process and path (treat it as read-only)."""
    return _load(Path(path).resolve())


@dataclass(frozen=True)
class ProtocolLimits:
    """The largest magnitudes the actuator protocol carries, per axis, from the DBC's signal ranges.

    - `max_force_N`: `Command_*.Force`, N (the smaller bound of the signed range, so that +-max fits).
    - `max_stiffness_N_per_m`: `Command_*.Stiffness`, N/m.
    - `max_damping_Ns_per_m`: `Command_Damping.Damping_*`, N s/m.
    - `max_velocity_m_s`: `Feedback_*.Velocity`, m/s (the fastest lever a feedback frame reports).
    """

    max_force_N: float
    max_stiffness_N_per_m: float
    max_damping_Ns_per_m: float
    max_velocity_m_s: float


def _magnitude(db: Database, signals: tuple[tuple[str, str], ...]) -> float:
    """The largest x such that [-x, x] (or [0, x] for an unsigned range) fits every (message, signal) range."""
    bounds = []
    for message, name in signals:
        signal = db.get_message_by_name(message).get_signal_by_name(name)
        low, high = float(signal.minimum), float(signal.maximum)
        bounds.append(high if low >= 0.0 else min(-low, high))
    return min(bounds)


def protocol_limits(path: str | Path = DEFAULT_DBC_PATH) -> ProtocolLimits:
    """The `ProtocolLimits` of the DBC at `path` (both axes' signals; the smaller where they differ)."""
    db = load_dbc(path)
    return ProtocolLimits(
        max_force_N=_magnitude(db, (("Command_Shift", "Force"), ("Command_Select", "Force"))),
        max_stiffness_N_per_m=_magnitude(db, (("Command_Shift", "Stiffness"), ("Command_Select", "Stiffness"))),
        max_damping_Ns_per_m=_magnitude(
            db, (("Command_Damping", "Damping_Shift"), ("Command_Damping", "Damping_Select"))
        ),
        max_velocity_m_s=_magnitude(db, (("Feedback_Shift", "Velocity"), ("Feedback_Select", "Velocity"))),
    )
