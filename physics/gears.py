"""The gear names and their codes: the one list every part of shiftfeel uses.

A gear's code is its index in `GEAR_NAMES`: 0 = N (no gear), 1..6 = the forward gears, 7 = R. Shared memory,
telemetry and the models carry codes; files, messages and the command line carry names.
"""

from __future__ import annotations

from .errors import Problem, ProfileError

GEAR_NAMES = ("N", "1", "2", "3", "4", "5", "6", "R")
GEARS = GEAR_NAMES[1:]
"""The gears that have a ratio (every name but N), in code order 1..7: the per-gear parameters' entries."""
REVERSE = GEAR_NAMES.index("R")


def gear_code(name: str) -> int:
    """The code of a gear name ("" and "N" are 0)."""
    return GEAR_NAMES.index(name) if name else 0


GOLDEN = 0.6180339887498949
"""The golden-ratio step between successive dog-tooth phases (fraction of a pitch): the phases of a plane's gears,
and of successive shifts into one gear, follow `phase + k * GOLDEN (mod 1)`, a low-discrepancy sequence."""


def parse_shift(text: str, field_name: str = "operating.shift") -> tuple[str, str]:
    """`"1-2"` to `("1", "2")`; the gears are from GEAR_NAMES and differ; the target is not N.

    Raises `ProfileError` naming `field_name` for anything else.
    """
    parts = text.split("-") if isinstance(text, str) else []
    if len(parts) != 2 or parts[0] not in GEAR_NAMES or parts[1] not in GEAR_NAMES or parts[0] == parts[1]:
        raise ProfileError(
            [Problem(field_name, f"{text!r} is not a shift like 1-2, 4-5 or N-2 (gears {' '.join(GEAR_NAMES)})")]
        )
    if parts[1] == "N":
        raise ProfileError([Problem(field_name, f"{text!r} ends in neutral; a shift ends in a gear")])
    return parts[0], parts[1]
