"""`shiftfeel params`: every parameter of a profile with value, unit, range and doc."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="list every parameter of a profile", description=__doc__)
    p.add_argument("profile", help="profile file or library name")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value first (repeatable)")
    p.add_argument("--json", action="store_true", help="print a JSON list")


def parameter_rows(profile) -> list[dict[str, object]]:
    """One row per parameter of every section: name, value, unit, min and max (None for a choice), choices
    (None for a number), doc, fittable."""
    from physics import GATE_PARAMS, LIMITS_PARAMS, OPERATING_PARAMS

    rows = []
    for pset, values in (
        (GATE_PARAMS, profile.gate),
        (profile.param_set, profile.parameters),
        (OPERATING_PARAMS, profile.operating),
        (LIMITS_PARAMS, profile.limits),
    ):
        shown = pset.to_jsonable(values)
        for spec in pset:
            rows.append(
                {
                    "name": spec.name,
                    "value": shown[spec.name],
                    "unit": spec.unit,
                    "min": None if spec.choices else spec.lower,
                    "max": None if spec.choices else spec.upper,
                    "choices": list(spec.choices) if spec.choices else None,
                    "doc": spec.doc,
                    "fittable": spec.fittable,
                }
            )
    return rows


def run(args: argparse.Namespace) -> int:
    from author.setargs import load_with_sets

    profile = load_with_sets(args.profile, args.set)
    rows = parameter_rows(profile)
    if args.json:
        json.dump(rows, sys.stdout, indent=1)
        print()
        return 0
    width = max(len(r["name"]) for r in rows)
    for r in rows:
        value = r["value"]
        text = (
            ", ".join(f"{v:g}" for v in value)
            if isinstance(value, list)
            else (value if isinstance(value, str) else f"{value:g}")
        )
        allowed = f"one of {', '.join(r['choices'])}" if r["choices"] else f"[{r['min']:g}, {r['max']:g}]"
        print(f"{r['name']:<{width}}  {text:>14} {r['unit']:<9} {allowed}  {r['doc']}")
    return 0
