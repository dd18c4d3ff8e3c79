"""A rig's status message: its state, active profile, faults and counters, as JSON."""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from physics.errors import WireError

from ..model import Profile
from ..rig_state import RIG_STATES
from .keys import _ID_RE
from .payload import _cut, _json_object
from .replies import MAX_PROBLEMS

MAX_STATUS_BYTES = 64 * 1024


@dataclass(frozen=True)
class ActiveProfile:
    """What a rig renders: the profile's id, name, kind and content hash."""

    id: str
    name: str
    kind: str
    hash: str

    @classmethod
    def of(cls, profile: Profile) -> ActiveProfile:
        return cls(profile.id, profile.name, profile.kind, profile.content_hash)

    def to_dict(self) -> dict[str, str]:
        return {"id": self.id, "name": self.name, "kind": self.kind, "hash": self.hash}


@dataclass(frozen=True)
class Status:
    """A rig's status message.

    JSON: `{"rig", "seq", "time_s", "state", "active": {"id", "name", "kind", "hash"} | null,
    "faults": [text], "loop": {name: number | text | bool | null}, "node": {name: number}}`.

    - `seq`: +1 per status published by this node (restarts at 0 with the node).
    - `time_s`: the rig's wall-clock time (Unix s) when it was made.
    - `state`: one of `RIG_STATES`; `faults`: the active fault reasons, newest last.
    - `loop`: loop statistics from the runtime (ticks, overruns, lateness, ...), free-form flat numbers.
    - `node`: counters of the Zenoh side (accepted, rejected, telemetry records and batches published).
    """

    rig: str
    seq: int
    time_s: float
    state: str
    active: ActiveProfile | None
    faults: tuple[str, ...] = ()
    loop: dict[str, object] = field(default_factory=dict)
    node: dict[str, int] = field(default_factory=dict)

    def to_bytes(self) -> bytes:
        d = {
            "rig": self.rig,
            "seq": self.seq,
            "time_s": self.time_s,
            "state": self.state,
            "active": None if self.active is None else self.active.to_dict(),
            "faults": list(self.faults),
            "loop": {k: _finite_or_none(v) for k, v in self.loop.items()},
            "node": dict(self.node),
        }
        return json.dumps(d, allow_nan=False).encode()

    @classmethod
    def from_dict(cls, d: Mapping[str, object]) -> Status:
        """Check a status mapping (from JSON, or `rig`/`seq`/`time_s` plus a rig backend's `status()`).

        Raises `WireError` naming the first field that does not fit.
        """
        rig = d.get("rig")
        if not isinstance(rig, str) or not _ID_RE.match(rig):
            raise WireError(f"status: rig {_cut(rig, 70)!r} is not a rig id")
        seq, time_s, state = d.get("seq"), d.get("time_s"), d.get("state")
        if isinstance(seq, bool) or not isinstance(seq, int) or seq < 0:
            raise WireError(f"status of {rig}: seq {_cut(seq, 40)!r} is not a count")
        if isinstance(time_s, bool) or not isinstance(time_s, int | float) or not math.isfinite(time_s):
            raise WireError(f"status of {rig}: time_s {_cut(time_s, 40)!r} is not a time")
        if state not in RIG_STATES:
            raise WireError(f"status of {rig}: state {_cut(state, 40)!r} is not one of {', '.join(RIG_STATES)}")
        active = d.get("active")
        if active is not None:
            if not isinstance(active, Mapping) or not all(
                isinstance(active.get(k), str) for k in ("id", "name", "kind", "hash")
            ):
                raise WireError(f"status of {rig}: active must be null or {{id, name, kind, hash}}")
            active = ActiveProfile(*(_cut(active[k]) for k in ("id", "name", "kind", "hash")))
        faults = d.get("faults", [])
        if not isinstance(faults, list | tuple) or not all(isinstance(f, str) for f in faults):
            raise WireError(f"status of {rig}: faults must be a list of text")
        sections: list[dict] = []
        for name, allowed in (("loop", (int, float, str, bool, type(None))), ("node", (int,))):
            raw = d.get(name, {})
            if not isinstance(raw, Mapping) or not all(
                isinstance(k, str) and isinstance(v, allowed) for k, v in raw.items()
            ):
                raise WireError(f"status of {rig}: {name} must be an object of flat values")
            sections.append({_cut(k, 80): (_cut(v) if isinstance(v, str) else v) for k, v in list(raw.items())[:64]})
        return cls(
            rig,
            seq,
            float(time_s),
            state,
            active,
            tuple(_cut(f) for f in faults[:MAX_PROBLEMS]),
            sections[0],
            sections[1],
        )

    @classmethod
    def from_bytes(cls, payload: object) -> Status:
        return cls.from_dict(_json_object(payload, MAX_STATUS_BYTES, "status"))


def _finite_or_none(v: object) -> object:
    return None if isinstance(v, float) and not math.isfinite(v) else v
