"""The manoeuvre spec of the command line and the studio: `robot`, `force` or `position:FILE.csv`, and its knob
force, turned into a `physics.maneuvers` manoeuvre matched to a profile."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from physics.errors import UsageError

if TYPE_CHECKING:
    from physics.maneuvers import ForceManeuver, PositionManeuver, RobotManeuver
    from physics.simulate import SimInput

MANEUVER_HELP = (
    "robot (a shift robot pushing the knob through a spring along a velocity profile, default), "
    "force (a knob force ramped up in 20 ms and held), or position:FILE.csv (a recorded knob trace: "
    "time_s, knob_position_m)"
)
DEFAULT_PUSH_FORCE_N = 80.0


def push_force_arg(maneuver: str | None, push_force: float | None) -> float:
    """The knob force of `--maneuver force` (N): `push_force`, or the default when not given. `--push-force`
    with another manoeuvre is a usage error (the robot pushes through its spring, a trace replays positions)."""
    if push_force is None:
        return DEFAULT_PUSH_FORCE_N
    if maneuver != "force":
        raise UsageError(
            f"--push-force applies to --maneuver force only (the manoeuvre here is {maneuver or 'the default'})"
        )
    if not (push_force > 0 and math.isfinite(push_force)):
        raise UsageError(f"--push-force {push_force:g}: must be a positive number of newtons")
    return float(push_force)


def build_maneuver(sim: SimInput, spec: str, push_force: float) -> RobotManeuver | ForceManeuver | PositionManeuver:
    """The manoeuvre named by `spec` (see `MANEUVER_HELP`), with defaults matched to the profile; `push_force`
    is the knob force of `force`, N."""
    from physics.maneuvers import PositionManeuver
    from physics.simulate import default_maneuver

    if spec in ("robot", "force"):
        if not (push_force > 0 and math.isfinite(push_force)):
            raise UsageError(f"--push-force {push_force:g}: must be a positive number of newtons")
        return default_maneuver(sim, spec, push_force)
    if spec.startswith("position:"):
        from author.traces import read_csv_trace

        cols = read_csv_trace(spec.removeprefix("position:"))
        return PositionManeuver.from_samples(cols["time_s"] - cols["time_s"][0], cols["knob_position_m"], sim.dt)
    raise UsageError(f"--maneuver {spec!r}: expected {MANEUVER_HELP}")
