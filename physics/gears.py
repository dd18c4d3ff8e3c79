"""The gear names and their codes: the one list every part of shiftfeel uses.

A gear's code is its index in `GEAR_NAMES`: 0 = N (no gear), 1..6 = the forward gears, 7 = R. Shared memory,
telemetry and the models carry codes; files, messages and the command line carry names.
"""

from __future__ import annotations

GEAR_NAMES = ("N", "1", "2", "3", "4", "5", "6", "R")
GEARS = GEAR_NAMES[1:]
"""The gears that have a ratio (every name but N), in code order 1..7: the per-gear parameters' entries."""
REVERSE = GEAR_NAMES.index("R")


def gear_code(name: str) -> int:
    """The code of a gear name ("" and "N" are 0)."""
    return GEAR_NAMES.index(name) if name else 0
