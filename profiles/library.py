"""The stock library of profiles shipped in `profiles/library/`."""

from __future__ import annotations

from pathlib import Path

from physics.errors import Problem, ProfileError

from .model import Profile, load_profile

LIBRARY_DIR = Path(__file__).with_name("library")
DEFAULT_PROFILE = "fwd-midsize"


def library_names() -> list[str]:
    """Ids of the shipped profiles, sorted."""
    return sorted(p.stem for p in LIBRARY_DIR.glob("*.json"))


def library_path(name: str) -> Path:
    return LIBRARY_DIR / f"{name}.json"


def resolve_profile(ref: str) -> Profile:
    """A profile by file path, or by library name when no such file exists."""
    path = Path(ref)
    if path.suffix == ".json" or path.exists():
        return load_profile(path)
    if library_path(ref).exists():
        return load_profile(library_path(ref))
    raise ProfileError(
        [Problem(ref, f"no such file and no library profile of that name (library: {', '.join(library_names())})")]
    )
