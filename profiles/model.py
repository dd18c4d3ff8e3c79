"""The profile: everything a rig needs to render one feel, as a small JSON file.

```json
{
  "schema_version": 1,
  "id": "fwd-midsize", "name": "...", "description": "...",
  "kind": "physical",
  "gate": {"gate.layout": "5+R", ...},
  "parameters": {"linkage.ratio": 6.0, ...},
  "operating": {"shift": "1-2", "engaged_gear": "N", "operating.shift_speed": 314.159, ...},
  "limits": {"limits.max_force": 250.0, ...}
}
```

Values missing from a section take their defaults; unknown fields are errors. The content hash covers
what the rig renders (kind and the resolved values of every section), not the descriptive fields.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from physics import (
    GATE_LAYOUTS,
    GATE_PARAMS,
    GEAR_NAMES,
    LAYOUT_NAMES,
    LIMITS_PARAMS,
    MODEL_PARAMS,
    OPERATING_PARAMS,
    REGISTRY,
    ParamSet,
)
from physics.errors import FileError, Problem, ProfileError, suggest_names
from physics.gears import parse_shift
from profiles.files import read_regular_file

SCHEMA_VERSION = 1
MAX_PROFILE_BYTES = 256 * 1024
TOP_LEVEL = ("schema_version", "id", "name", "description", "kind", "gate", "parameters", "operating", "limits")
_ID_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
_OPERATING_TEXT = ("shift", "engaged_gear", "operating.shift", "operating.engaged_gear")
SECTION_SETS: dict[str, ParamSet] = {"gate": GATE_PARAMS, "operating": OPERATING_PARAMS, "limits": LIMITS_PARAMS}


@dataclass(frozen=True)
class Profile:
    """A validated profile. Value dictionaries map dotted names to float64 arrays."""

    id: str
    name: str
    description: str
    kind: str
    gate: dict[str, np.ndarray]
    parameters: dict[str, np.ndarray]
    operating: dict[str, np.ndarray]
    limits: dict[str, np.ndarray]
    shift: str = "1-2"
    engaged_gear: str = "N"
    schema_version: int = SCHEMA_VERSION
    content_hash: str = field(default="", compare=False)

    @property
    def param_set(self) -> ParamSet:
        return MODEL_PARAMS[self.kind]

    def all_values(self) -> dict[str, np.ndarray]:
        """Every value of every section in one dictionary (names are unique across sections)."""
        return {**self.gate, **self.parameters, **self.operating, **self.limits}

    def to_dict(self) -> dict[str, object]:
        op = {"shift": self.shift, "engaged_gear": self.engaged_gear, **OPERATING_PARAMS.to_jsonable(self.operating)}
        return {
            "schema_version": self.schema_version,
            "id": self.id,
            "name": self.name,
            "description": self.description,
            "kind": self.kind,
            "gate": GATE_PARAMS.to_jsonable(self.gate),
            "parameters": self.param_set.to_jsonable(self.parameters),
            "operating": op,
            "limits": LIMITS_PARAMS.to_jsonable(self.limits),
        }

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def with_values(self, updates: Mapping[str, object], where: str = "--set") -> Profile:
        """A copy with some values changed (dotted names of any section), checked like a file."""
        data = self.to_dict()
        for name, value in updates.items():
            section = section_of(self.kind, name)
            if section is None:
                raise ProfileError([Problem(f"{where} {name}", f"unknown parameter{_suggest_any(self.kind, name)}")])
            key = name.removeprefix("operating.") if name in _OPERATING_TEXT else name
            data[section][key] = value
        return parse_profile(data)

    def renamed(self, id: str, name: str | None = None, description: str | None = None) -> Profile:
        p = replace(self, id=id, name=name or self.name, description=description or self.description)
        return replace(p, content_hash=_content_hash(p))


def section_of(kind: str, name: str) -> str | None:
    """Which section of a profile of `kind` holds the dotted name, or None."""
    if name in MODEL_PARAMS[kind]:
        return "parameters"
    for section, pset in SECTION_SETS.items():
        if name in pset:
            return section
    if name in _OPERATING_TEXT:
        return "operating"
    return None


def _suggest_any(kind: str, name: str) -> str:
    names = [*MODEL_PARAMS[kind].names, *(n for pset in SECTION_SETS.values() for n in pset.names), *_OPERATING_TEXT]
    return suggest_names(name, names)


def parse_profile(source: bytes | str | Mapping[str, object]) -> Profile:
    """Validate a profile given as JSON bytes, JSON text or an already parsed mapping.

    Raises `ProfileError` listing every problem found, each naming its field.
    """
    data = _decode(source)
    problems: list[Problem] = []
    texts = _check_header(data, problems)
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in MODEL_PARAMS:  # a list or an object is not hashable
        problems.append(Problem("kind", f"{_short(kind)} is not one of {', '.join(MODEL_PARAMS)}"))
        raise ProfileError(problems)
    sections: dict[str, dict[str, np.ndarray]] = {}
    for section, pset in (("gate", GATE_PARAMS), ("parameters", MODEL_PARAMS[kind]), ("limits", LIMITS_PARAMS)):
        raw = data.get(section, {})
        if not isinstance(raw, Mapping):
            problems.append(Problem(section, f"expected an object, got {_short(raw)}"))
            raw = {}
        values, found = pset.resolve(raw, section)
        sections[section] = values
        problems.extend(found)
    raw_op = data.get("operating", {})
    if not isinstance(raw_op, Mapping):
        problems.append(Problem("operating", f"expected an object, got {_short(raw_op)}"))
        raw_op = {}
    raw_op = dict(raw_op)
    shift = raw_op.pop("shift", "1-2")
    engaged = raw_op.pop("engaged_gear", "N")
    sections["operating"], found = OPERATING_PARAMS.resolve(raw_op, "operating")
    problems.extend(found)
    try:
        parse_shift(shift)
    except ProfileError as e:
        problems.extend(e.problems)
    if engaged not in GEAR_NAMES:
        problems.append(Problem("operating.engaged_gear", f"{_short(engaged)} is not one of {' '.join(GEAR_NAMES)}"))
    if not problems:
        problems.extend(_check_gate(sections["gate"], shift, engaged))
    if not problems and REGISTRY[kind].physical_design:
        problems.extend(
            Problem(f"parameters.{name}", why) for name, why in sync_geometry_problems(sections["parameters"])
        )
    if problems:
        raise ProfileError(problems)
    profile = Profile(
        id=texts["id"],
        name=texts["name"],
        description=texts["description"],
        kind=kind,
        gate=sections["gate"],
        parameters=sections["parameters"],
        operating=sections["operating"],
        limits=sections["limits"],
        shift=shift,
        engaged_gear=engaged,
    )
    return replace(profile, content_hash=_content_hash(profile))


def _check_header(data: Mapping[str, object], problems: list[Problem]) -> dict[str, str]:
    """The top-level fields, schema version and texts of a profile (`id`, `name`, `description`: "" where unfit),
    their problems appended to `problems`. Raises `ProfileError` at once for too many unknown fields or another
    schema version."""
    unknown = [key for key in data if key not in TOP_LEVEL]
    if len(unknown) > len(TOP_LEVEL):
        raise ProfileError([Problem("profile", f"{len(unknown)} unknown fields (allowed: {', '.join(TOP_LEVEL)})")])
    for key in unknown:
        problems.append(Problem(str(key)[:60], f"unknown field (allowed: {', '.join(TOP_LEVEL)})"))
    version = data.get("schema_version")
    if version is None:
        problems.append(Problem("schema_version", "missing"))
    elif isinstance(version, bool) or not isinstance(version, int):
        problems.append(Problem("schema_version", f"expected an integer, got {_short(version)}"))
    elif version != SCHEMA_VERSION:
        hint = "upgrade shiftfeel" if version > SCHEMA_VERSION else "no migration exists for it"
        raise ProfileError(
            [
                Problem(
                    "schema_version",
                    f"version {version} is not supported (this shiftfeel reads {SCHEMA_VERSION}; {hint})",
                )
            ]
        )
    texts = {}
    for key, required in (("id", True), ("name", True), ("description", False)):
        value = data.get(key, "")
        if not isinstance(value, str):
            problems.append(Problem(key, f"expected text, got {_short(value)}"))
            value = ""
        elif required and not value:
            problems.append(Problem(key, "missing"))
        elif len(value) > 500:
            problems.append(Problem(key, f"longer than 500 characters ({len(value)})"))
        texts[key] = value
    if texts["id"] and not _ID_RE.match(texts["id"]):
        problems.append(
            Problem("id", f"{_short(texts['id'])} must be 1-64 lower-case letters, digits, '.', '_' or '-'")
        )
    return texts


def sync_geometry_problems(p: Mapping[str, object]) -> list[tuple[str, str]]:
    """(parameter, why) for each way a physical profile's synchronizer cannot shift; values in SI.

    The sleeve meets the blocker chamfers, passes them, then meets the dog teeth, passes their chamfers and
    stops at the end stop, in this order along its travel; each tooth pair (tip-to-side thickness) fits in half a
    tooth pitch (`2 pi r_b / teeth`), the ring's index travel at the pitch radius too, and a flat or rounded tip
    is smaller than its tooth.
    """

    def v(name: str) -> float:
        return float(np.asarray(p[name]))

    out: list[tuple[str, str]] = []
    blocker, dog, engaged = v("sync.blocker_travel"), v("sync.dog_travel"), v("sync.engaged_travel")
    ring_through = blocker + v("sync.tooth_thickness") / math.tan(v("sync.chamfer_angle"))
    dog_through = dog + v("sync.dog_tooth_thickness") / math.tan(v("sync.dog_chamfer_angle"))
    if not blocker < dog:
        out.append(("sync.dog_travel", f"{dog:g} m must be more than sync.blocker_travel {blocker:g} m"))
    elif not ring_through < dog:
        out.append(
            (
                "sync.dog_travel",
                f"{dog:g} m: the sleeve meets the dog teeth before it is past the blocker chamfers "
                f"(at {ring_through:g} m: sync.blocker_travel + sync.tooth_thickness / tan(sync.chamfer_angle))",
            )
        )
    if not dog_through < engaged:
        out.append(
            (
                "sync.engaged_travel",
                f"{engaged:g} m must be more than the end of the dog chamfers at "
                f"{dog_through:g} m (sync.dog_travel + sync.dog_tooth_thickness / tan(sync.dog_chamfer_angle))",
            )
        )
    half_pitch = math.pi * v("sync.blocker_radius") / v("sync.teeth")
    for name in ("sync.tooth_thickness", "sync.dog_tooth_thickness"):
        if not v(name) < half_pitch:
            out.append((name, f"{v(name):g} m does not fit in half a tooth pitch ({half_pitch:g} m)"))
    arc = v("sync.index_travel") * v("sync.blocker_radius")
    if not arc < half_pitch:
        out.append(
            ("sync.index_travel", f"{arc:g} m at the pitch radius is more than half a tooth pitch ({half_pitch:g} m)")
        )
    for tip, tooth in (("sync.tip_size", "sync.tooth_thickness"), ("sync.dog_tip_size", "sync.dog_tooth_thickness")):
        if not v(tip) < v(tooth):
            out.append((tip, f"{v(tip):g} m must be less than {tooth} {v(tooth):g} m"))
    return out


def _check_gate(gate: Mapping[str, np.ndarray], shift: str, engaged: str) -> list[Problem]:
    layout = GATE_LAYOUTS[LAYOUT_NAMES[int(gate["gate.layout"])]]
    gears = {g for plane in layout for g in plane if g}
    problems = []
    if int(gate["gate.home_plane"]) >= len(layout):
        problems.append(
            Problem(
                "gate.home_plane",
                f"plane {int(gate['gate.home_plane'])} does not exist in a "
                f"{len(layout)}-plane layout (0..{len(layout) - 1})",
            )
        )
    for label, gear in (
        ("operating.shift", shift.split("-")[0]),
        ("operating.shift", shift.split("-")[-1]),
        ("operating.engaged_gear", engaged),
    ):
        if gear != "N" and gear not in gears:
            problems.append(
                Problem(label, f"gear {gear} does not exist in layout {LAYOUT_NAMES[int(gate['gate.layout'])]}")
            )
    return problems


def _decode(source: bytes | str | Mapping[str, object]) -> Mapping[str, object]:
    if isinstance(source, Mapping):
        return source
    if isinstance(source, bytes | bytearray | memoryview):
        if len(source) > MAX_PROFILE_BYTES:
            raise ProfileError(
                [Problem("profile", f"{len(source)} bytes is larger than the limit of {MAX_PROFILE_BYTES}")]
            )
        try:
            source = bytes(source).decode("utf-8")
        except UnicodeDecodeError as e:
            raise ProfileError([Problem("profile", f"not UTF-8 text (byte {e.start})")]) from None
    if not isinstance(source, str):
        raise ProfileError([Problem("profile", f"expected JSON text, got {type(source).__name__}")])
    if len(source) > MAX_PROFILE_BYTES:
        raise ProfileError(
            [Problem("profile", f"{len(source)} characters is larger than the limit of {MAX_PROFILE_BYTES}")]
        )
    try:
        data = json.loads(source, parse_constant=_reject_constant)
    except RecursionError:
        raise ProfileError([Problem("profile", "JSON nested too deeply")]) from None
    except ValueError as e:
        raise ProfileError([Problem("profile", f"not valid JSON: {e}")]) from None
    if not isinstance(data, dict):
        raise ProfileError([Problem("profile", f"expected a JSON object, got {type(data).__name__}")])
    return data


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def _content_hash(profile: Profile) -> str:
    d = profile.to_dict()
    body = {k: d[k] for k in ("schema_version", "kind", "gate", "parameters", "operating", "limits")}
    text = json.dumps(body, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def _short(value: object) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


def load_profile(path: str | Path) -> Profile:
    """Read and validate a profile file (a regular file of at most `MAX_PROFILE_BYTES`); a missing,
    oversized or unreadable file, a device or a FIFO is a ProfileError too."""
    try:
        data = read_regular_file(path, MAX_PROFILE_BYTES)
    except FileError as e:
        raise ProfileError([Problem(e.where, e.reason)]) from None
    return parse_profile(data)
