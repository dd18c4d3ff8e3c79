"""The local check of live-parameter values before they are sent (the rig checks them again)."""

from __future__ import annotations

import json
from collections.abc import Mapping

from physics.errors import Problem, ProfileError
from physics.params import check_value
from physics.registry import MODEL_PARAMS
from profiles import GEAR_NAMES, SECTION_SETS, parse_shift, section_of


def check_updates(updates: Mapping[str, object]) -> None:
    """Check live-parameter values locally: each name exists for some model kind and its value fits its
    range. The rig checks again against its active profile. Raises `ProfileError` listing every problem."""
    problems: list[Problem] = []
    for name, value in updates.items():
        found = [(kind, section) for kind in MODEL_PARAMS if (section := section_of(kind, name)) is not None]
        if not found:
            hints = [pset.suggest(name) for pset in (*MODEL_PARAMS.values(), *SECTION_SETS.values())]
            problems.append(Problem(name, "unknown parameter" + next((h for h in hints if h), "")))
            continue
        kind, section = found[0]
        pset = MODEL_PARAMS[kind] if section == "parameters" else SECTION_SETS[section]
        if name in pset:
            problems.extend(check_value(pset[name], value, name)[1])
        elif name in ("shift", "operating.shift"):
            try:
                parse_shift(value)  # type: ignore[arg-type]
            except ProfileError as e:
                problems.extend(e.problems)
        elif value not in GEAR_NAMES:
            problems.append(Problem(name, f"{json.dumps(value)[:40]} is not one of {' '.join(GEAR_NAMES)}"))
    if problems:
        raise ProfileError(problems)
