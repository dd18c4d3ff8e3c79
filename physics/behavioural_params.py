"""Parameters of the behavioural feel model: a shift described in the words engineers use, SI units at the knob.

Positions are knob travel from neutral towards the gear being engaged, for a plane whose travel is
`gate.shift_travel` (planes with another `gate.travel_scale` stretch them); forces are what the hand
feels. Along the travel a shift meets, in order: the neutral detent, free travel, the pre-sync bump,
the blocking wall (synchronization, held until the driver has delivered the sync impulse), the
release, free fly, the second bump at the dog teeth, the in-gear detent and the end stop.

Per shift direction with shared defaults: every value here is shared by all shifts, and three tables
of 7 factors (target gear 1 2 3 4 5 6 R, default 1) scale it for the shift into that gear: the feature
forces (`gear.force_scale`), the sync impulse (`gear.impulse_scale`, e.g. 2 for a first gear with its
large slip) and the virtual slip speed (`gear.slip_scale`). Leaving a gear uses the factors of the gear
being left.
"""

from __future__ import annotations

from .gears import GEARS
from .params import MM, MS, N_PER_MM, RPM, ParamSet, spec

CURVE_KNOTS = 16
_CURVE_X = tuple(round(0.005 * i, 6) for i in range(CURVE_KNOTS))  # 0 .. 75 mm
_ONES = (1.0,) * len(GEARS)


# One row per parameter, a table kept out of the formatter (it would spread each row over seven lines).
# fmt: off
BEHAVIOURAL_PARAMS = ParamSet(
    "behavioural",
    (
        # --- detents ---------------------------------------------------------------------------------
        spec("detent.neutral_force", "N", 12.0, 0.0, 80.0, "peak force to push the knob out of neutral"),
        spec("detent.neutral_width", "m", 0.008, 0.002, 0.03, "travel from neutral over which the neutral detent holds "
           "(its peak a third of the way)", display=MM),
        spec("detent.in_gear_force", "N", 15.0, 0.0, 80.0, "peak force to pull the knob out of gear (and the pull into it)"),
        spec("detent.in_gear_width", "m", 0.008, 0.002, 0.03, "travel before the end stop over which the in-gear detent "
           "pulls the knob in and holds it (peak a third of the way out); the gear counts as engaged inside it", display=MM),
        # --- towards the synchronizer -------------------------------------------------------------------
        spec("travel.free", "m", 0.008, 0.0, 0.04, "free travel: knob travel from neutral to the start of the pre-sync bump; "
           "back inside it the synchronizer re-arms for the next shift", display=MM),
        spec("presync.force", "N", 15.0, 0.0, 100.0, "peak of the pre-sync bump (struts pressing the ring onto the cone)"),
        spec("presync.width", "m", 0.008, 0.001, 0.03, "travel of the pre-sync bump", display=MM),
        # --- synchronization ------------------------------------------------------------------------------
        spec("sync.position", "m", 0.018, 0.005, 0.06, "knob travel where the blocking wall stands (chamfers meet)", display=MM),
        spec("sync.impulse", "N s", 14.0, 0.5, 60.0, "impulse the hand must deliver against the blocking wall before it "
           "releases; sync time = impulse / push force (14 N s: 140 ms at 100 N)"),
        spec("sync.slip_speed", "rad/s", 70.0, 0.0, 400.0, "virtual slip speed at the start of a sync; falls to zero with "
           "the impulse delivered; sets the grind frequency", display=RPM),
        spec("sync.wall_stiffness", "N/m", 4.0e4, 1.0e3, 2.0e5, "stiffness of the blocking wall (rendered through local "
           "impedance)", display=N_PER_MM),
        spec("sync.wall_damping", "N s/m", 100.0, 0.0, 2000.0, "damping of the blocking wall while pressed"),
        spec("sync.release_fraction", "1", 1.0, 0.5, 1.0, "fraction of the sync impulse at which the blocker lets go; "
           "below 1 the rest of the slip is left for the dog teeth: the shift clashes and grinds (a worn synchro)"),
        # --- release and free fly ---------------------------------------------------------------------------
        spec("release.force", "N", 8.0, 0.0, 60.0, "force left when the blocker releases (ring turning back), falling to "
           "zero over release.width"),
        spec("release.width", "m", 0.003, 0.0005, 0.02, "travel after the blocking wall over which the release force fades",
           display=MM),
        spec("free_fly.drag", "N", 1.5, 0.0, 30.0, "Coulomb drag in free fly, from the blocking wall to the in-gear detent"),
        # --- second bump ------------------------------------------------------------------------------------
        spec("second_bump.force", "N", 25.0, 0.0, 150.0, "peak of the second bump at the worst tooth phase (tip to tip); "
           "a design target is at most a third of the sync force"),
        spec("second_bump.width", "m", 0.004, 0.0005, 0.02, "travel of the second bump at the worst tooth phase; glancing "
           "phases start later and end at the same place", display=MM),
        spec("second_bump.position", "m", 0.036, 0.01, 0.09, "knob travel of the middle of the second bump (the dog teeth "
           "tips sit half a width before it)", display=MM),
        spec("second_bump.gap_fraction", "1", 0.25, 0.0, 0.9, "share of the tooth phase range where the sleeve teeth "
           "slide into the gaps without a second bump"),
        # --- end of travel ------------------------------------------------------------------------------------
        spec("end_stop.position", "m", 0.055, 0.02, 0.1, "knob travel of the end stop in gear; keep it at gate.shift_travel",
           display=MM),
        spec("end_stop.stiffness", "N/m", 5.0e4, 1.0e3, 2.0e5, "end stop stiffness (rendered through local impedance)",
           display=N_PER_MM),
        spec("end_stop.damping", "N s/m", 150.0, 0.0, 2000.0, "damping of the end stop while pressed (takes the knob's impact)"),
        # --- knob ---------------------------------------------------------------------------------------------
        spec("knob.mass", "kg", 0.4, 0.05, 5.0, "knob mass rendered by the drive on both axes (offline: the knob's mass)"),
        spec("knob.damping", "N s/m", 3.0, 0.0, 200.0, "viscous damping of the shift axis"),
        spec("knob.friction", "N", 1.5, 0.0, 30.0, "Coulomb friction of the shift axis"),
        # --- escape hatch -----------------------------------------------------------------------------------
        spec("curve.position", "m", _CURVE_X, 0.0, 0.12, "knots of the extra force-travel curve, travel towards the gear",
           display=MM, increasing=True, fittable=False),
        spec("curve.force", "N", (0.0,) * CURVE_KNOTS, -300.0, 300.0, "extra force at each knot, added to the features "
           "(+ resists the shift); with the feature forces at zero it describes the whole shift"),
        # --- effects -------------------------------------------------------------------------------------------
        spec("grind.force", "N", 6.0, 0.0, 40.0, "grind amplitude when a shift clashes at full slip; falls with the slip"),
        spec("grind.teeth", "1", 32.0, 12.0, 60.0, "dog teeth: grind frequency = slip speed x teeth / 2 pi", integer=True,
           fittable=False),
        spec("engine.vibration_force", "N", 0.15, 0.0, 5.0, "engine-order vibration amplitude at the knob, shift axis"),
        spec("engine.order", "1", 2.0, 0.5, 12.0, "engine order of the vibration (2 for a four-cylinder four-stroke); the "
           "engine runs at operating.shift_speed in gear, at operating.neutral_input_speed in neutral"),
        spec("latch.force", "N", 3.0, 0.0, 30.0, "gate-entry latch: peak force of the notch where the knob enters a slot"),
        spec("latch.width", "m", 0.003, 0.0005, 0.015, "travel of the gate-entry latch, centred on gate.lane_width", display=MM),
        spec("click.force", "N", 4.0, 0.0, 30.0, "end-of-slot click: amplitude of the decaying buzz when the knob reaches the "
           "end stop"),
        spec("click.frequency", "Hz", 250.0, 20.0, 1000.0, "frequency of the end-of-slot click"),
        spec("click.decay_time", "s", 0.006, 0.0005, 0.05, "time constant of the click's decay", display=MS),
        spec("effects.max_frequency", "Hz", 400.0, 20.0, 1000.0, "ceiling of every vibration frequency; keep it below half "
           "the rig's loop rate"),
        # --- per target gear ----------------------------------------------------------------------------------
        spec("gear.force_scale", "1", _ONES, 0.2, 5.0, "factor on the feature forces of shifts into 1 2 3 4 5 6 R"),
        spec("gear.impulse_scale", "1", _ONES, 0.2, 5.0, "factor on sync.impulse for shifts into 1 2 3 4 5 6 R"),
        spec("gear.slip_scale", "1", _ONES, 0.0, 5.0, "factor on sync.slip_speed for shifts into 1 2 3 4 5 6 R"),
    ),
)
# fmt: on
