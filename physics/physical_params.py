"""Parameters of the physical shift model (docs/references.md [1] section 3, [2]), SI units.

Defaults describe a mid-size front-wheel-drive car (docs/physics.md section 4). Positions of the
inner mechanism are sleeve travel from neutral; positions of the outer linkage are knob travel.
Gear tables have 7 entries in the order 1, 2, 3, 4, 5, 6, R.
"""

from __future__ import annotations

from .params import DEG, MM, ParamSet, deg, spec

TIP_SHAPES = ("pointed", "flat", "rounded")

# Knots of the detent tables: sleeve travel (inner) and knob travel (outer), symmetric about neutral.
_INNER_X = (-0.0115, -0.0095, -0.0085, -0.0070, -0.0015, -0.0006, 0.0, 0.0006, 0.0015, 0.0070, 0.0085, 0.0095, 0.0115)
# In-gear detent pulls the sleeve into its end position (force on the sleeve, N, +x pushes forward).
_INNER_F = (60.0, 60.0, -70.0, 0.0, 0.0, 35.0, 0.0, -35.0, 0.0, 0.0, 70.0, -60.0, -60.0)
_OUTER_X = (-0.070, -0.055, -0.045, -0.035, -0.006, -0.003, 0.0, 0.003, 0.006, 0.035, 0.045, 0.055, 0.070)
_OUTER_F = (3.0, 3.0, -6.0, 0.0, 0.0, 4.0, 0.0, -4.0, 0.0, 0.0, 6.0, -3.0, -3.0)
# Pre-synchronization strut force over sleeve travel towards the gear (resists the sleeve, presses the ring).
_PRESYNC_X = (0.0, 0.0010, 0.0016, 0.0024, 0.0028, 0.0032, 0.0120)
_PRESYNC_F = (0.0, 0.0, 60.0, 60.0, 15.0, 8.0, 8.0)


PHYSICAL_PARAMS = ParamSet(
    "physical",
    (
        # --- outer linkage and knob -----------------------------------------------------------------
        spec("linkage.ratio", "1", 6.0, 3.0, 10.0, "knob travel per sleeve travel; longer throw, lighter push"),
        spec(
            "linkage.efficiency",
            "1",
            0.85,
            0.5,
            1.0,
            "linkage efficiency; knob force = sleeve force / (ratio * efficiency)",
        ),
        spec(
            "linkage.outer_mass",
            "kg",
            0.4,
            0.05,
            5.0,
            "knob and outer linkage mass at the knob (offline; the rig renders it)",
        ),
        spec("linkage.outer_damping", "N s/m", 2.0, 0.0, 200.0, "viscous damping of the outer linkage at the knob"),
        spec("linkage.outer_friction", "N", 1.5, 0.0, 30.0, "Coulomb friction of the outer linkage at the knob"),
        spec(
            "linkage.outer_detent_position",
            "m",
            _OUTER_X,
            -0.12,
            0.12,
            "knob travel knots of the outer detent table",
            display=MM,
            increasing=True,
            fittable=False,
        ),
        spec(
            "linkage.outer_detent_force",
            "N",
            _OUTER_F,
            -100.0,
            100.0,
            "outer detent force on the knob at each knot (+ pushes forward)",
        ),
        spec(
            "linkage.stiffness",
            "N/m",
            4.0e5,
            1.0e4,
            2.0e6,
            "selector shaft and fork-to-sleeve stiffness in series, at the sleeve; "
            "a control cable lowers it (second load, double bump)",
            display=("N/mm", 1e-3),
        ),
        spec(
            "linkage.damping",
            "N s/m",
            60.0,
            0.0,
            2000.0,
            "damping of the spring-damper-backlash element, at the sleeve",
        ),
        spec(
            "linkage.backlash",
            "m",
            0.0004,
            0.0,
            0.005,
            "sum of all backlashes of the shift mechanism, at the sleeve",
            display=MM,
        ),
        # --- inner mass ---------------------------------------------------------------------------------
        spec("inner.mass", "kg", 0.15, 0.03, 1.0, "selector rail, fork and sleeve"),
        spec("inner.damping", "N s/m", 5.0, 0.0, 500.0, "viscous drag of the inner mechanism (oil)"),
        spec("inner.friction", "N", 4.0, 0.0, 100.0, "Coulomb friction of the selector rail"),
        spec(
            "inner.detent_position",
            "m",
            _INNER_X,
            -0.02,
            0.02,
            "sleeve travel knots of the inner detent table",
            display=MM,
            increasing=True,
            fittable=False,
        ),
        spec(
            "inner.detent_force",
            "N",
            _INNER_F,
            -500.0,
            500.0,
            "inner (rail) detent force on the sleeve at each knot (+ pushes forward)",
        ),
        spec(
            "inner.end_stop_stiffness",
            "N/m",
            1.0e6,
            1.0e4,
            5.0e6,
            "stiffness of the sleeve end stop beyond the engaged travel",
        ),
        # --- synchronizer geometry and friction (shared by every synchronizer) -------------------------
        spec(
            "sync.cone_half_angle", "rad", deg(6.5), deg(4.0), deg(12.0), "friction cone half-angle alpha", display=DEG
        ),
        spec("sync.cone_radius", "m", 0.035, 0.015, 0.08, "mean friction cone radius R_c", display=MM),
        spec(
            "sync.cones",
            "1",
            (1.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0),
            1.0,
            3.0,
            "friction cones per gear (1 2 3 4 5 6 R)",
            integer=True,
            fittable=False,
        ),
        spec("sync.cone_mu", "1", 0.10, 0.02, 0.25, "dynamic cone friction coefficient (brass in oil about 0.10)"),
        spec(
            "sync.cone_mu_static_ratio", "1", 1.2, 0.8, 2.0, "static over dynamic cone friction; below 1 releases early"
        ),
        spec(
            "sync.cone_stick_speed",
            "rad/s",
            0.5,
            0.05,
            10.0,
            "slip speed below which cone friction turns static (regularisation)",
        ),
        spec(
            "sync.chamfer_angle",
            "rad",
            deg(57.5),
            deg(40.0),
            deg(75.0),
            "blocker chamfer flank angle from the shaft axis (roof = 2x)",
            display=DEG,
        ),
        spec("sync.flank_mu", "1", 0.08, 0.0, 0.3, "friction of the chamfer flanks"),
        spec(
            "sync.blocker_radius", "m", 0.038, 0.015, 0.09, "pitch radius of the blocker and sleeve teeth", display=MM
        ),
        spec(
            "sync.teeth", "1", 32.0, 12.0, 60.0, "sleeve (and blocker, dog) tooth count", integer=True, fittable=False
        ),
        spec(
            "sync.tooth_thickness",
            "m",
            0.0030,
            0.0005,
            0.006,
            "sleeve plus blocker tooth half-thicknesses (tip-to-side), at pitch radius",
            display=MM,
        ),
        spec("sync.tip_shape", "1", 0.0, 0.0, 2.0, "blocker tooth tip shape", choices=TIP_SHAPES, fittable=False),
        spec(
            "sync.tip_size", "m", 0.0003, 0.0, 0.002, "flat land half-width (flat) or tip radius (rounded)", display=MM
        ),
        spec(
            "sync.index_travel",
            "rad",
            0.049,
            0.01,
            0.1,
            "blocker ring rotation from centred to its index stop (a quarter pitch)",
            display=DEG,
        ),
        spec("sync.ring_inertia", "kg m^2", 1.2e-4, 1.0e-5, 1.0e-3, "blocker ring inertia"),
        spec("sync.ring_damping", "N m s/rad", 2.0e-3, 0.0, 0.1, "viscous drag of the ring in oil"),
        spec(
            "sync.contact_stiffness",
            "N/m",
            5.0e6,
            1.0e4,
            2.0e7,
            "normal stiffness of a tooth contact (kept below the stability bound)",
        ),
        spec("sync.contact_damping", "N s/m", 200.0, 0.0, 2000.0, "normal damping of a tooth contact"),
        spec(
            "sync.blocker_travel",
            "m",
            0.0030,
            0.001,
            0.008,
            "sleeve travel from neutral to first chamfer contact x1",
            display=MM,
        ),
        spec(
            "sync.presync_position",
            "m",
            _PRESYNC_X,
            0.0,
            0.02,
            "sleeve travel knots of the pre-synchronization curve",
            display=MM,
            increasing=True,
            fittable=False,
        ),
        spec(
            "sync.presync_force",
            "N",
            _PRESYNC_F,
            0.0,
            400.0,
            "strut force at each knot: resists the sleeve, presses the ring on the cone",
        ),
        spec(
            "sync.dog_travel", "m", 0.0061, 0.003, 0.012, "sleeve travel from neutral to the dog teeth tips", display=MM
        ),
        spec(
            "sync.dog_chamfer_angle",
            "rad",
            deg(60.0),
            deg(35.0),
            deg(80.0),
            "engagement tooth flank angle from the shaft axis",
            display=DEG,
        ),
        spec(
            "sync.dog_tooth_thickness",
            "m",
            0.0028,
            0.0005,
            0.006,
            "sleeve plus dog tooth half-thicknesses, at pitch radius",
            display=MM,
        ),
        spec(
            "sync.dog_tip_shape", "1", 0.0, 0.0, 2.0, "engagement tooth tip shape", choices=TIP_SHAPES, fittable=False
        ),
        spec(
            "sync.dog_tip_size",
            "m",
            0.0003,
            0.0,
            0.002,
            "flat land half-width (flat) or tip radius (rounded), dog teeth",
            display=MM,
        ),
        spec(
            "sync.engaged_travel",
            "m",
            0.0090,
            0.005,
            0.015,
            "sleeve travel from neutral to the end stop in gear",
            display=MM,
        ),
        # --- primary side ------------------------------------------------------------------------------
        spec(
            "gearbox.ratios",
            "1",
            (3.6, 2.0, 1.4, 1.05, 0.85, 0.70, -3.4),
            -6.0,
            6.0,
            "gear ratios 1 2 3 4 5 6 R (input over output)",
        ),
        spec(
            "gearbox.constant_mesh_ratio",
            "1",
            1.0,
            0.2,
            5.0,
            "input shaft over countershaft speed (1 for a two-shaft gearbox)",
        ),
        spec(
            "gearbox.primary_inertia",
            "kg m^2",
            0.008,
            0.001,
            0.05,
            "clutch disc, input shaft and gear cluster, at the input shaft",
        ),
        spec("gearbox.drag_torque", "N m", 0.5, 0.0, 5.0, "constant drag at the input shaft (cold oil higher)"),
        spec("gearbox.drag_viscous", "N m s/rad", 0.001, 0.0, 0.05, "speed-proportional drag at the input shaft"),
        # --- output side: three-mass torsional oscillator, at the wheels --------------------------------
        spec("driveline.final_drive", "1", 4.0, 2.0, 8.0, "final drive ratio (output shaft over wheels)"),
        spec(
            "driveline.output_inertia",
            "kg m^2",
            1.0,
            0.05,
            20.0,
            "gearbox output, final drive and differential, at the wheels",
        ),
        spec(
            "driveline.propshaft_stiffness",
            "N m/rad",
            1.0e9,
            1.0e3,
            1.0e9,
            "propeller shaft stiffness at the gearbox output (rear-wheel drive; 1e9 means no propeller shaft)",
        ),
        spec(
            "driveline.propshaft_inertia",
            "kg m^2",
            0.0,
            0.0,
            0.2,
            "propeller shaft inertia at the gearbox output (0 without one)",
        ),
        spec("driveline.halfshaft_stiffness", "N m/rad", 3.2e4, 1.0e3, 2.0e5, "both half shafts, at the wheels"),
        spec("driveline.halfshaft_damping", "N m s/rad", 60.0, 0.0, 2000.0, "half shaft damping"),
        spec("driveline.wheel_inertia", "kg m^2", 2.0, 0.2, 20.0, "driven wheels and brakes"),
        spec(
            "driveline.tyre_stiffness",
            "N m/rad",
            1.5e4,
            1.0e3,
            2.0e5,
            "tyre torsional (longitudinal slip) stiffness, at the wheels",
        ),
        spec("driveline.tyre_damping", "N m s/rad", 300.0, 0.0, 5000.0, "tyre damping"),
        spec("driveline.vehicle_mass", "kg", 1400.0, 300.0, 40000.0, "vehicle mass (J3 = m r^2)"),
        spec("driveline.wheel_radius", "m", 0.31, 0.2, 0.6, "dynamic rolling radius", display=MM),
        spec(
            "driveline.resistance_force",
            "N",
            250.0,
            0.0,
            10000.0,
            "driving resistance at the contact patch (rolling and air)",
        ),
        spec(
            "driveline.hold_torque",
            "N m",
            5.0e4,
            0.0,
            1.0e6,
            "switchable friction holding the preset vehicle speed (0 = off, free rolling)",
        ),
        spec(
            "driveline.hold_slip_speed", "rad/s", 0.05, 0.001, 1.0, "slip speed at which the holding friction saturates"
        ),
    ),
)
