"""`--set NAME=VALUE` parsing shared by the commands that edit a profile on the way."""

from __future__ import annotations

import json
from collections.abc import Sequence

from profiles import Profile
from profiles.errors import UserError


def parse_assignments(items: Sequence[str] | None, option: str = "--set") -> dict[str, object]:
    """`["linkage.ratio=6.5", "sync.cones=[1,2,1,1,1,1,1]", "sync.tip_shape=flat"]` -> dict of values.

    A value is JSON (number or list) when it parses as JSON, else taken as text (for choices and shifts).
    """
    out: dict[str, object] = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise UserError(f"{option} {item!r}: expected NAME=VALUE")
        text = text.strip()
        try:
            value = json.loads(text)
        except ValueError:
            value = text
        out[name.strip()] = value
    return out


def apply_assignments(profile: Profile, items: Sequence[str] | None, option: str = "--set") -> Profile:
    updates = parse_assignments(items, option)
    return profile.with_values(updates, option) if updates else profile


def load_with_sets(ref: str, items: Sequence[str] | None) -> Profile:
    """A profile by path or library name, with `--set` edits applied (validated like a file)."""
    from profiles import resolve_profile

    return apply_assignments(resolve_profile(ref), items)
