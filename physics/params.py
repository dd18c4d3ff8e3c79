"""One definition of every parameter: name, SI unit, default, range, doc.

A `ParamSpec` is used by the model (as the key of its parameter dictionary), the profile file format,
the validator, the UI sliders and the CLI `--set`. Values are float64 numpy arrays: scalars have shape
`()`, tables a fixed shape (the knot count is part of the model's structure, so a new profile of the
same kind never changes a shape and never recompiles).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

import numpy as np

from physics.errors import Problem, suggest_names


@dataclass(frozen=True)
class ParamSpec:
    """Definition of one model parameter.

    **Arguments:**

    - `name`: dotted name, `group.item` (`sync.cone_half_angle`).
    - `unit`: SI unit of the stored value (`m`, `rad`, `N`, `kg m^2`, `1` for a ratio).
    - `default`: value for a mid-size front-wheel-drive car; a tuple for a table.
    - `lower`, `upper`: closed range of every element.
    - `doc`: one line; says what the value means and how to choose it.
    - `display`: `(unit, scale)` shown in the UI and in report tables (`("mm", 1e3)`).
    - `fittable`: False for discrete values (tooth counts, shape codes), which a fit never frees.
    - `integer`: every element must be a whole number.
    - `choices`: names of the codes 0, 1, 2, ... of an enumerated parameter.
    - `increasing`: a table whose elements must strictly increase (knot positions).
    """

    name: str
    unit: str
    default: float | tuple[float, ...]
    lower: float
    upper: float
    doc: str
    display: tuple[str, float] | None = None
    fittable: bool = True
    integer: bool = False
    choices: tuple[str, ...] | None = None
    increasing: bool = False

    @property
    def shape(self) -> tuple[int, ...]:
        return (len(self.default),) if isinstance(self.default, tuple) else ()

    @property
    def group(self) -> str:
        return self.name.split(".", 1)[0]

    def default_value(self) -> np.ndarray:
        return np.asarray(self.default, dtype=np.float64)

    def display_unit(self) -> tuple[str, float]:
        return self.display if self.display is not None else (self.unit, 1.0)


def spec(name: str, unit: str, default, lower: float, upper: float, doc: str, **kw) -> ParamSpec:
    """A `ParamSpec` written as one row: name, unit, default, range, doc, then the optional fields by keyword."""
    return ParamSpec(name=name, unit=unit, default=default, lower=lower, upper=upper, doc=doc, **kw)


# Display units `(unit, scale)` of `ParamSpec.display`: the stored SI value times the scale is shown in the unit.
MM = ("mm", 1e3)
N_PER_MM = ("N/mm", 1e-3)
MS = ("ms", 1e3)
DEG = ("deg", 180.0 / math.pi)
RPM = ("rpm", 60.0 / (2.0 * math.pi))


def _fmt(value: float) -> str:
    return f"{value:.6g}"


def check_value(spec: ParamSpec, raw: object, field_name: str | None = None) -> tuple[np.ndarray | None, list[Problem]]:
    """Convert a raw value (number, list, or choice name) to the spec's array and check it.

    Returns the array (None when it cannot be converted) and the problems found.
    """
    where = field_name or spec.name
    if spec.choices is not None and isinstance(raw, str):
        if raw not in spec.choices:
            return None, [Problem(where, f"{raw!r} is not one of {', '.join(spec.choices)}")]
        raw = float(spec.choices.index(raw))
    if isinstance(raw, bool) or raw is None or isinstance(raw, str | bytes):
        return None, [Problem(where, f"expected {_expected(spec)}, got {_short(raw)}")]
    if isinstance(raw, list | tuple) and any(isinstance(v, bool | str | bytes) or v is None for v in raw):
        return None, [Problem(where, f"expected {_expected(spec)}, got {_short(raw)}")]
    try:
        value = np.asarray(raw, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer too large for a float
        return None, [Problem(where, f"expected {_expected(spec)}, got {_short(raw)}")]
    if value.shape != spec.shape:
        got = "a number" if value.shape == () else f"{value.size} values"
        return None, [Problem(where, f"expected {_expected(spec)}, got {got}")]
    problems: list[Problem] = []
    flat = value.reshape(-1)
    for i, v in enumerate(flat):
        label = where if value.shape == () else f"{where}[{i}]"
        if not math.isfinite(v):
            problems.append(Problem(label, f"value {v} is not finite"))
        elif v < spec.lower or v > spec.upper:
            problems.append(
                Problem(label, f"value {_fmt(v)}{_unit(spec)} is outside [{_fmt(spec.lower)}, {_fmt(spec.upper)}]")
            )
        elif spec.integer and v != round(v):
            problems.append(Problem(label, f"value {_fmt(v)} must be a whole number"))
    if spec.increasing and not problems and np.any(np.diff(flat) <= 0):
        i = int(np.argmax(np.diff(flat) <= 0))
        problems.append(
            Problem(
                where,
                f"knots must strictly increase; element {i + 1} ({_fmt(flat[i + 1])}) "
                f"does not exceed element {i} ({_fmt(flat[i])})",
            )
        )
    return (value if not problems else None), problems


def _unit(spec: ParamSpec) -> str:
    return "" if spec.unit == "1" else f" {spec.unit}"


def _expected(spec: ParamSpec) -> str:
    if spec.shape == ():
        return "a number" if spec.choices is None else f"one of {', '.join(spec.choices)}"
    return f"a list of {spec.shape[0]} numbers"


def _short(raw: object) -> str:
    text = repr(raw)
    return text if len(text) <= 40 else text[:37] + "..."


@dataclass(frozen=True)
class ParamSet:
    """The parameter definitions of one model kind, in a fixed order."""

    kind: str
    specs: tuple[ParamSpec, ...]
    _index: Mapping[str, ParamSpec] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        index = {s.name: s for s in self.specs}
        if len(index) != len(self.specs):
            raise ValueError(f"duplicate parameter names in {self.kind}")
        object.__setattr__(self, "_index", index)

    def __getitem__(self, name: str) -> ParamSpec:
        return self._index[name]

    def __contains__(self, name: object) -> bool:
        return name in self._index

    def __iter__(self):
        return iter(self.specs)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(s.name for s in self.specs)

    def defaults(self) -> dict[str, np.ndarray]:
        return {s.name: s.default_value() for s in self.specs}

    def unknown(self, names: Iterable[str]) -> list[str]:
        return [n for n in names if n not in self._index]

    def suggest(self, name: str) -> str:
        """A hint for a misspelt name: the closest known names ('' for a name too long to be a typo)."""
        return suggest_names(name, self.names)

    def resolve(
        self, raw: Mapping[str, object], where: str = "parameters"
    ) -> tuple[dict[str, np.ndarray], list[Problem]]:
        """Defaults overridden by `raw`, every override checked. Unknown names are problems."""
        values = self.defaults()
        problems: list[Problem] = []
        unknown = sum(1 for name in raw if name not in self._index)
        if unknown > len(self.specs):
            # Refused at once: a did-you-mean search per key would cost more than the section is worth.
            return values, [Problem(where, f"{unknown} unknown parameters, more than the {len(self.specs)} it has")]
        hints = MAX_SUGGESTIONS
        for name, item in raw.items():
            label = str(name)[:80] if str(name).startswith(where + ".") else f"{where}.{str(name)[:80]}"
            if name not in self._index:
                hint = self.suggest(str(name)) if hints > 0 else ""
                hints -= 1
                problems.append(Problem(label, f"unknown parameter{hint}"))
                continue
            value, found = check_value(self._index[name], item, label)
            problems.extend(found)
            if value is not None:
                values[name] = value
        return values, problems

    def to_jsonable(self, values: Mapping[str, np.ndarray]) -> dict[str, object]:
        """Values as JSON numbers, lists, or choice names."""
        out: dict[str, object] = {}
        for spec in self.specs:
            v = np.asarray(values[spec.name])
            if spec.choices is not None:
                out[spec.name] = spec.choices[int(v)]
            elif v.shape == ():
                out[spec.name] = int(v) if spec.integer else float(v)
            else:
                out[spec.name] = [int(x) if spec.integer else float(x) for x in v]
        return out

    def pack(self, values: Mapping[str, np.ndarray]) -> np.ndarray:
        """All values in spec order as one flat float64 vector (for shared memory and the rig)."""
        return np.concatenate([np.asarray(values[s.name], np.float64).reshape(-1) for s in self.specs])

    def unpack(self, flat: np.ndarray) -> dict[str, np.ndarray]:
        """Inverse of `pack`; works on numpy and JAX arrays."""
        out = {}
        i = 0
        for s in self.specs:
            n = int(np.prod(s.shape)) if s.shape else 1
            out[s.name] = flat[i] if not s.shape else flat[i : i + n]
            i += n
        return out

    @property
    def packed_size(self) -> int:
        return sum(int(np.prod(s.shape)) if s.shape else 1 for s in self.specs)


MAX_SUGGESTIONS = 3
"""Unknown names of one section that get a did-you-mean search; the rest are only named."""


def deg(x: float) -> float:
    """Degrees to radians, for writing defaults readably."""
    return math.radians(x)
