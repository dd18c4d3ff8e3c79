"""Operating point and rendering limits of a profile, SI units.

Both are parameter sets like the model's, so the validator, `--set` and the UI treat them alike
(`operating.shift_speed=400`, `limits.max_force=150`).
"""

from __future__ import annotations

from .params import RPM, ParamSet, spec

OPERATING_PARAMS = ParamSet(
    "operating",
    (
        spec(
            "operating.shift_speed",
            "rad/s",
            314.159,
            0.0,
            900.0,
            "input shaft speed when the clutch opens for a shift from a gear",
            display=RPM,
        ),
        spec(
            "operating.neutral_input_speed",
            "rad/s",
            83.8,
            0.0,
            900.0,
            "input shaft speed for a shift from neutral (idle)",
            display=RPM,
        ),
        spec(
            "operating.vehicle_speed",
            "m/s",
            10.0,
            0.0,
            70.0,
            "preset vehicle speed for shifts from neutral and on the rig",
            display=("km/h", 3.6),
        ),
        spec(
            "operating.tooth_phase",
            "1",
            0.3,
            0.0,
            1.0,
            "initial angle of the sleeve against the dog teeth, fraction of a pitch",
        ),
    ),
)

LIMITS_PARAMS = ParamSet(
    "limits",
    (
        spec("limits.max_force", "N", 250.0, 1.0, 1000.0, "largest force the profile may command on either axis"),
        spec(
            "limits.max_stiffness",
            "N/m",
            6.0e4,
            0.0,
            5.0e5,
            "largest local stiffness the profile may command",
            display=("N/mm", 1e-3),
        ),
        spec(
            "limits.model_step",
            "s",
            1.0e-4,
            1.0e-5,
            1.0e-3,
            "fixed integration step of the model (sub-steps of a rig tick)",
            display=("ms", 1e3),
        ),
    ),
)
