"""Command-line arguments shared by the commands: `--set NAME=VALUE` edits, profile references, output paths."""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from physics.errors import Problem, ProfileError, UsageError, UserError
from profiles import Profile


def parse_assignments(items: Iterable[str] | None, option: str = "--set") -> dict[str, object]:
    """`["linkage.ratio=6.5", "sync.cones=[1,2,1,1,1,1,1]", "sync.tip_shape=flat"]` -> dict of values.

    A value is JSON (number or list) when it parses as JSON, else taken as text (choices, shifts, and `NaN` or
    `Infinity`, which the validators then refuse by name). Raises `UsageError` for an item without `=`.
    """
    out: dict[str, object] = {}
    for item in items or ():
        name, sep, text = item.partition("=")
        if not sep or not name.strip():
            raise UsageError(f"{option} {item!r}: expected NAME=VALUE (e.g. limits.max_force=150)")
        text = text.strip()
        try:
            value = json.loads(text, parse_constant=_reject_constant)
        except ValueError:
            value = text
        out[name.strip()] = value
    return out


def _reject_constant(name: str) -> float:
    raise ValueError(name)


def apply_assignments(profile: Profile, items: Sequence[str] | None, option: str = "--set") -> Profile:
    updates = parse_assignments(items, option)
    return profile.with_values(updates, option) if updates else profile


def load_profile_arg(ref: str) -> Profile:
    """A profile by path or library name; the problems of a file name the file (`bad.json: parameters.x: ...`)."""
    from profiles import resolve_profile

    try:
        return resolve_profile(ref)
    except ProfileError as e:
        raise ProfileError(
            p if p.field.startswith(ref) else Problem(f"{ref}: {p.field}", p.message) for p in e.problems
        ) from None


def load_with_sets(ref: str, items: Sequence[str] | None) -> Profile:
    """A profile by path or library name, with `--set` edits applied (validated like a file)."""
    return apply_assignments(load_profile_arg(ref), items)


def check_output_path(path: str, option: str, suffixes: Sequence[str] = ()) -> Path:
    """`path` as a file the command can write: its folder exists and, with `suffixes`, it ends in one of them.

    Checked before any work, so a typo in `--out` does not cost a simulation. Raises `UsageError`."""
    p = Path(path)
    if suffixes and p.suffix.lower() not in suffixes:
        raise UsageError(f"{option} {path}: the file must end in {' or '.join(suffixes)}")
    if p.is_dir():
        raise UsageError(f"{option} {path}: is a folder; give a file name")
    if not p.parent.is_dir():
        raise UsageError(f"{option} {path}: no such directory {p.parent}")
    return p


def write_error(path: Path, option: str, e: OSError) -> UserError:
    """An `OSError` while writing `path` as the user's error naming the option and the cause."""
    return UserError(f"{option} {path}: cannot write ({e.strerror or e})")
