"""Parameters of the H-gate (the select axis), shared by both model kinds, SI units at the knob.

The gate places shift planes side by side along the select axis y; the neutral lane runs along
y at shift travel x = 0. Plane 0 is the leftmost; y = 0 is the home plane, so plane k sits at
`y = (k - gate.home_plane) * gate.plane_pitch`. The layout names the gears of each plane as
(backward, forward) pairs, i.e. the gear at -x and the gear at +x; `gate.layout` picks one of
`GATE_LAYOUTS`. `physics.gate` turns the layouts into a constant table, so a new layout is one new
entry here and new data for a compiled model, never a new shape.
"""

from __future__ import annotations

from .params import MM, N_PER_MM, ParamSet, spec

# Each layout: planes left to right, each plane (gear at -x, gear at +x); "" = no gear on that side.
GATE_LAYOUTS: dict[str, tuple[tuple[str, str], ...]] = {
    "5+R": (("1", "2"), ("3", "4"), ("5", "R")),
    "5+R-left": (("R", ""), ("1", "2"), ("3", "4"), ("5", "")),
    "6+R": (("1", "2"), ("3", "4"), ("5", "6"), ("R", "")),
    "6+R-left": (("R", ""), ("1", "2"), ("3", "4"), ("5", "6")),
}
LAYOUT_NAMES = tuple(GATE_LAYOUTS)
MAX_PLANES = 4


# One row per parameter, a table kept out of the formatter (it would spread each row over seven lines).
# fmt: off
GATE_PARAMS = ParamSet(
    "gate",
    (
        spec("gate.layout", "1", 0.0, 0.0, float(len(LAYOUT_NAMES) - 1), "planes and gears of the gate", choices=LAYOUT_NAMES,
           fittable=False),
        spec("gate.home_plane", "1", 1.0, 0.0, float(MAX_PLANES - 1), "plane the neutral-lane spring returns to (0 = leftmost)",
           integer=True, fittable=False),
        spec("gate.plane_pitch", "m", 0.022, 0.01, 0.05, "select travel between neighbouring planes, at the knob", display=MM),
        spec("gate.shift_travel", "m", 0.055, 0.02, 0.1, "knob travel from neutral to a gear (scaled per plane by "
           "gate.travel_scale)", display=MM),
        spec("gate.lane_stiffness", "N/m", 900.0, 0.0, 1.0e4, "neutral-lane spring towards the home plane", display=N_PER_MM),
        spec("gate.lane_preload", "N", 6.0, 0.0, 50.0, "preload of the neutral-lane spring (force to start leaving the home plane)"),
        spec("gate.plane_detent_force", "N", 4.0, 0.0, 30.0, "peak force of the detent that marks each plane in the neutral lane"),
        spec("gate.reverse_lockout_force", "N", 25.0, 0.0, 100.0, "extra force needed to enter reverse: on the select axis "
           "when reverse has a plane of its own, on the shift axis when it shares one"),
        spec("gate.wall_stiffness", "N/m", 4.0e4, 1.0e3, 2.0e5, "stiffness of gate walls and the interlock (rendered through local impedance)",
           display=N_PER_MM),
        spec("gate.wall_damping", "N s/m", 60.0, 0.0, 1000.0, "damping of gate walls and the interlock while pressed"),
        spec("gate.slot_width", "m", 0.004, 0.001, 0.015, "free select play inside a plane's slot, at the knob", display=MM),
        spec("gate.select_damping", "N s/m", 3.0, 0.0, 100.0, "viscous damping of the select axis"),
        spec("gate.lane_width", "m", 0.006, 0.002, 0.02, "shift travel either side of the neutral lane before the knob is in a "
           "plane's slot: where the interlock wall stands between planes and where a slot begins", display=MM),
        spec("gate.plane_detent_width", "m", 0.008, 0.002, 0.025, "select travel either side of a plane over which its detent acts "
           "(peak at a third of it; keep it below half the pitch)", display=MM),
        spec("gate.reverse_lockout_width", "m", 0.004, 0.001, 0.015, "travel over which the reverse lock-out force builds "
           "before it gives way (over half that travel)", display=MM),
        spec("gate.select_friction", "N", 1.0, 0.0, 20.0, "Coulomb friction of the select axis"),
        spec("gate.travel_scale", "1", (1.0, 1.0, 1.0, 1.0), 0.6, 1.5, "knob travel of each plane (0 = leftmost) relative to "
           "gate.shift_travel; a shift model's positions stretch with it (a reverse plane often throws further)"),
    ),
)
# fmt: on
