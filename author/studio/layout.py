"""Which parameter goes where, and how it is shown: the ControlDesk layouts of docs/references.md [1] as folders.

docs/references.md [1] section 4.1: one layout per subsystem (the synchronizer's layout holds the locking and selector
teeth geometry, the cone parameters and the pre-synchronization characteristic). Here each model kind has
its folders, in order; a folder lists parameters by dotted name and curves as (position, force) table
pairs. Every parameter of a kind appears in exactly one folder (`tests/test_studio.py` checks it).

Controls work in display units (`ParamSpec.display`: mm, deg, N/mm, rpm); `Control.to_si` and
`Control.to_display` convert.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from physics import GATE_PARAMS, LIMITS_PARAMS, MODEL_PARAMS, OPERATING_PARAMS, ParamSet, ParamSpec


@dataclass(frozen=True)
class Folder:
    """One layout: a title, scalar parameters and short tables by name, curves as (positions, forces)."""

    title: str
    names: tuple[str, ...] = ()
    curves: tuple[tuple[str, str], ...] = ()
    expanded: bool = False


_OPERATING = Folder(
    "Operating point",
    ("shift", "engaged_gear", *OPERATING_PARAMS.names),
)
_GATE = Folder("Gate (select axis)", GATE_PARAMS.names)
_LIMITS = Folder("Rendering limits", LIMITS_PARAMS.names)

PHYSICAL_LAYOUT: tuple[Folder, ...] = (
    Folder(
        "Linkage and detents",
        (
            "linkage.ratio",
            "linkage.efficiency",
            "linkage.outer_mass",
            "linkage.outer_damping",
            "linkage.outer_friction",
            "linkage.stiffness",
            "linkage.damping",
            "linkage.backlash",
            "inner.mass",
            "inner.damping",
            "inner.friction",
            "inner.end_stop_stiffness",
        ),
        (
            ("linkage.outer_detent_position", "linkage.outer_detent_force"),
            ("inner.detent_position", "inner.detent_force"),
        ),
        expanded=True,
    ),
    Folder(
        "Synchronizer geometry",
        (
            "sync.blocker_travel",
            "sync.chamfer_angle",
            "sync.flank_mu",
            "sync.blocker_radius",
            "sync.teeth",
            "sync.tooth_thickness",
            "sync.tip_shape",
            "sync.tip_size",
            "sync.index_travel",
            "sync.ring_inertia",
            "sync.ring_damping",
            "sync.contact_stiffness",
            "sync.contact_damping",
            "sync.dog_travel",
            "sync.dog_chamfer_angle",
            "sync.dog_tooth_thickness",
            "sync.dog_tip_shape",
            "sync.dog_tip_size",
            "sync.engaged_travel",
        ),
    ),
    Folder(
        "Cones",
        (
            "sync.cone_half_angle",
            "sync.cone_radius",
            "sync.cone_mu",
            "sync.cone_mu_static_ratio",
            "sync.cone_stick_speed",
            "sync.cones",
        ),
    ),
    Folder("Pre-sync curve", curves=(("sync.presync_position", "sync.presync_force"),)),
    Folder(
        "Powertrain",
        (
            "gearbox.ratios",
            "gearbox.constant_mesh_ratio",
            "gearbox.primary_inertia",
            "gearbox.drag_torque",
            "gearbox.drag_viscous",
            "driveline.final_drive",
            "driveline.output_inertia",
            "driveline.propshaft_stiffness",
            "driveline.propshaft_inertia",
            "driveline.halfshaft_stiffness",
            "driveline.halfshaft_damping",
            "driveline.wheel_inertia",
            "driveline.tyre_stiffness",
            "driveline.tyre_damping",
            "driveline.vehicle_mass",
            "driveline.wheel_radius",
            "driveline.resistance_force",
            "driveline.hold_torque",
            "driveline.hold_slip_speed",
        ),
    ),
    _OPERATING,
    _GATE,
    _LIMITS,
)

BEHAVIOURAL_LAYOUT: tuple[Folder, ...] = (
    Folder(
        "Detents",
        (
            "detent.neutral_force",
            "detent.neutral_width",
            "detent.in_gear_force",
            "detent.in_gear_width",
            "latch.force",
            "latch.width",
        ),
        expanded=True,
    ),
    Folder(
        "Sync",
        (
            "travel.free",
            "presync.force",
            "presync.width",
            "sync.position",
            "sync.impulse",
            "sync.slip_speed",
            "sync.wall_stiffness",
            "sync.wall_damping",
            "sync.release_fraction",
            "release.force",
            "release.width",
            "free_fly.drag",
        ),
    ),
    Folder(
        "Second bump",
        ("second_bump.force", "second_bump.width", "second_bump.position", "second_bump.gap_fraction"),
    ),
    Folder(
        "End stop and knob",
        ("end_stop.position", "end_stop.stiffness", "end_stop.damping", "knob.mass", "knob.damping", "knob.friction"),
    ),
    Folder("Force-travel curve", curves=(("curve.position", "curve.force"),)),
    Folder(
        "Effects",
        (
            "grind.force",
            "grind.teeth",
            "engine.vibration_force",
            "engine.order",
            "click.force",
            "click.frequency",
            "click.decay_time",
            "effects.max_frequency",
        ),
    ),
    Folder("Per target gear", ("gear.force_scale", "gear.impulse_scale", "gear.slip_scale")),
    _OPERATING,
    _GATE,
    _LIMITS,
)

LAYOUTS: dict[str, tuple[Folder, ...]] = {"physical": PHYSICAL_LAYOUT, "behavioural": BEHAVIOURAL_LAYOUT}
TEXT_FIELDS = ("shift", "engaged_gear")
"""Operating-point values that are text (a shift `A-B`, a gear name), not parameters."""
TABLE_LABELS = {7: ("1", "2", "3", "4", "5", "6", "R"), 4: ("plane 0", "plane 1", "plane 2", "plane 3")}


def spec_of(kind: str, name: str) -> ParamSpec:
    """The definition of a dotted name of a profile of `kind` (model, gate, operating or limits)."""
    for pset in (MODEL_PARAMS[kind], GATE_PARAMS, OPERATING_PARAMS, LIMITS_PARAMS):
        if name in pset:
            return pset[name]
    raise KeyError(name)


def all_names(kind: str) -> list[str]:
    """Every dotted name a profile of `kind` holds, text fields included."""
    sets: tuple[ParamSet, ...] = (MODEL_PARAMS[kind], GATE_PARAMS, OPERATING_PARAMS, LIMITS_PARAMS)
    return [*TEXT_FIELDS, *(n for pset in sets for n in pset.names)]


def laid_out(kind: str) -> list[str]:
    """Names placed by the layout of `kind`, in order, each once per placement."""
    out: list[str] = []
    for folder in LAYOUTS[kind]:
        out.extend(folder.names)
        for pos, force in folder.curves:
            out.extend((pos, force))
    return out


def _nice_step(span: float) -> float:
    """A 1-2-5 step giving at least 200 slider positions over `span`."""
    raw = span / 200.0
    exp = math.floor(math.log10(raw))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * 10**exp >= raw:
            return m * 10**exp
    return 10 ** (exp + 1)


@dataclass(frozen=True)
class Control:
    """How one scalar (or one element of a table) is shown: slider or number box, in display units.

    A number box replaces the slider for ranges that span more than three decades (a slider there has no
    resolution where the values are); choices become a dropdown.
    """

    spec: ParamSpec
    label: str
    unit: str
    scale: float
    lower: float
    upper: float
    step: float
    widget: str  # "slider", "number" or "dropdown"

    def to_display(self, si: float) -> float:
        return float(si) * self.scale

    def to_si(self, shown: float) -> float:
        return float(shown) / self.scale

    @property
    def hint(self) -> str:
        s = self.spec
        unit = "" if s.unit == "1" else f" {s.unit}"
        return f"{s.name}: {s.doc}. SI{unit or ' (ratio)'}, range [{s.lower:.6g}, {s.upper:.6g}]{unit}"


def control_for(spec: ParamSpec, label: str | None = None) -> Control:
    """The control of a scalar parameter (or of one element of a table, with its own `label`)."""
    unit, scale = spec.display_unit()
    if spec.choices is not None:
        return Control(spec, label or _label(spec), "", 1.0, 0.0, float(len(spec.choices) - 1), 1.0, "dropdown")
    lo, hi = spec.lower * scale, spec.upper * scale
    if scale < 0:
        lo, hi = hi, lo
    step = 1.0 if spec.integer else _nice_step(hi - lo)
    wide = spec.lower > 0 and spec.upper / spec.lower > 1.0e3
    shown_unit = "" if unit == "1" else unit
    text = label or _label(spec)
    return Control(
        spec,
        text + (f" [{shown_unit}]" if shown_unit else ""),
        shown_unit,
        scale,
        lo,
        hi,
        step,
        "number" if wide else "slider",
    )


def _label(spec: ParamSpec) -> str:
    return spec.name.split(".", 1)[1].replace("_", " ")


def format_table(values: np.ndarray, scale: float) -> str:
    """A table row as text in display units: `"-70, -55, -45"`."""
    return ", ".join(f"{v * scale:.6g}" for v in np.asarray(values, np.float64))


def parse_table(text: str, scale: float) -> list[float] | str:
    """Text of a table row in display units to SI values; the text itself when it is not numbers (the
    validator then names the field and what it expected)."""
    parts = [p for p in text.replace(";", ",").replace(" ", ",").split(",") if p]
    try:
        return [float(p) / scale for p in parts]
    except ValueError:
        return text
