"""The working state of one browser client: its profile, its edits, its simulation settings.

Every browser tab is its own client with its own `EditorState`; viser callbacks of one client run on a
thread pool, so every method takes the state's lock. Edits go through `Profile.with_values`, the same
validation as a file: an invalid edit raises `ProfileError` naming the field and changes nothing.

Each change bumps `revision`; opening another profile also bumps `epoch`. A simulation is asked for with
a `Snapshot` and its result is shown only when `accept_result` says it is newer than what is shown and
of the same epoch (stale results are dropped).
"""

from __future__ import annotations

import threading
from collections.abc import Mapping
from dataclasses import dataclass, replace

from profiles import Profile

from .simulation import SimSettings


@dataclass(frozen=True)
class Snapshot:
    """A consistent view of a state: what to simulate and which revision it is."""

    profile: Profile
    settings: SimSettings
    revision: int
    epoch: int


def flat_values(profile: Profile) -> dict[str, object]:
    """Every value of a profile as JSON-able data by the dotted name `Profile.with_values` takes."""
    d = profile.to_dict()
    out: dict[str, object] = {}
    for section in ("gate", "parameters", "limits"):
        out.update(d[section])  # type: ignore[arg-type]
    operating = dict(d["operating"])  # type: ignore[arg-type]
    out["shift"] = operating.pop("shift")
    out["engaged_gear"] = operating.pop("engaged_gear")
    out.update(operating)
    return out


def changed_values(old: Profile, new: Profile) -> dict[str, object]:
    """Values of `new` that differ from `old` (same kind), as `flat_values` gives them."""
    a, b = flat_values(old), flat_values(new)
    return {k: v for k, v in b.items() if a.get(k) != v}


class EditorState:
    """One client's profile and settings. Thread-safe.

    **Arguments:**

    - `profile`: the profile to start from.
    - `source`: where it came from, for the UI (`"library fwd-midsize"`, `"file my.json"`).
    """

    def __init__(self, profile: Profile, source: str):
        self._lock = threading.RLock()
        self._origin = profile
        self._profile = profile
        self._source = source
        self._settings = SimSettings()
        self._revision = 0
        self._epoch = 0
        self._shown_revision = -1
        self._rig_base: Profile | None = None

    # ------------------------------------------------------------------ reading

    @property
    def profile(self) -> Profile:
        with self._lock:
            return self._profile

    @property
    def origin(self) -> Profile:
        """The profile as opened, before this client's edits."""
        with self._lock:
            return self._origin

    @property
    def source(self) -> str:
        with self._lock:
            return self._source

    @property
    def settings(self) -> SimSettings:
        with self._lock:
            return self._settings

    @property
    def revision(self) -> int:
        with self._lock:
            return self._revision

    @property
    def shown_revision(self) -> int:
        """Revision of the simulation result shown (-1: none yet)."""
        with self._lock:
            return self._shown_revision

    def snapshot(self) -> Snapshot:
        with self._lock:
            return Snapshot(self._profile, self._settings, self._revision, self._epoch)

    def edited(self) -> dict[str, object]:
        """Values changed since the profile was opened."""
        with self._lock:
            return changed_values(self._origin, self._profile)

    # ------------------------------------------------------------------ changing

    def edit(self, updates: Mapping[str, object]) -> Profile:
        """Apply `{dotted name: value}` (SI); raises `ProfileError` naming the field and changes nothing."""
        with self._lock:
            profile = self._profile.with_values(updates, where="edit")
            self._profile = profile
            self._revision += 1
            return profile

    def replace_profile(self, profile: Profile, source: str | None = None, *, as_origin: bool = True) -> None:
        """Work on another profile from now on (opened, created, or a fit accepted)."""
        with self._lock:
            self._profile = profile
            if as_origin:
                self._origin = profile
                self._epoch += 1
                self._rig_base = None
            if source is not None:
                self._source = source
            self._revision += 1

    def set_settings(self, **changes: object) -> SimSettings:
        """Change simulation settings (`SimSettings` fields); raises `UserError` for a value out of range."""
        with self._lock:
            settings = replace(self._settings, **changes).check()  # type: ignore[arg-type]
            self._settings = settings
            self._revision += 1
            return settings

    def accept_result(self, revision: int, epoch: int) -> bool:
        """True (and remembered) when a result of (`revision`, `epoch`) is newer than the one shown."""
        with self._lock:
            if epoch != self._epoch or revision <= self._shown_revision:
                return False
            self._shown_revision = revision
            return True

    # ------------------------------------------------------------------ the rig's copy

    def rig_pushed(self, profile: Profile) -> None:
        """A rig acknowledged `profile`: live tweaks send what changes from here on."""
        with self._lock:
            self._rig_base = profile

    def rig_updates(self) -> tuple[dict[str, object], Profile | None]:
        """Values to send to the rig to make its profile this one, and the profile they make (None: never
        pushed, or another kind)."""
        with self._lock:
            base, now = self._rig_base, self._profile
        if base is None or base.kind != now.kind:
            return {}, None
        return changed_values(base, now), now
