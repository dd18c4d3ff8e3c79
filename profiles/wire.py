"""The Zenoh contract between author and rig: keys, payloads, replies, status, telemetry, configuration.

The author side (`author/rig_client.py`) and the rig side (`runtime/zenoh_rig.py`) never import each other;
everything both must agree on is defined here, once.

Key space, under a prefix (default `shiftfeel`), per rig id:

| key | what |
|---|---|
| `<prefix>/rig/<id>/alive/<zid>` | liveliness token: the rig is online, as the Zenoh node `<zid>` |
| `<prefix>/rig/<id>/profile` | queryable: payload = profile JSON; reply = `Ack` JSON, or `reply_err` with `Rejection` JSON |
| `<prefix>/rig/<id>/params` | queryable: payload = JSON object `{dotted name: value}` applied to the ACTIVE profile; |
| | without a payload and with the parameter `active` (`params?active`), the reply is the active profile's JSON |
| `<prefix>/rig/<id>/status` | advanced publisher with a cache of 1: `Status` JSON; late joiners get the last one |
| `<prefix>/rig/<id>/telemetry` | publisher: batches of fixed-size records (`encode_telemetry`) with sequence numbers |
| `<prefix>/rig/<id>/estop` | subscriber: any sample stops the rig; payload `{"reason": text}` (optional) |

Payload sizes are checked before anything is parsed (`MAX_*_BYTES`), and a rig's session drops any message
over `MAX_RIG_MESSAGE_BYTES` before a callback sees it (`zenoh_config(max_message_bytes=...)`).

A reply names the Zenoh node that sent it (`replier_id`); the rig's liveliness token carries the id of the
node that runs it, so a client can tell a reply in the rig's name from another node (`check_replier`). Without
authentication (user/password or TLS with access control) any node on the network can do that.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zenoh

from physics.errors import Problem, ProfileError, UserError, WireError
from profiles.rig_state import RIG_STATES

from .model import MAX_PROFILE_BYTES as MAX_PROFILE_BYTES
from .model import Profile, parse_profile

DEFAULT_PREFIX = "shiftfeel"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"

# MAX_PROFILE_BYTES (256 KiB, from profiles.model): largest profile payload a rig parses (a stock one is ~4 KiB).
MAX_PARAMS_BYTES = 4 * 1024
"""Largest live-parameter payload a rig parses."""
MAX_PARAMS = 64
"""Most values one live-parameter change may set."""
MAX_ESTOP_BYTES = 1024
MAX_REPLY_BYTES = 64 * 1024
"""Largest ack or rejection an author parses."""
MAX_STATUS_BYTES = 64 * 1024
MAX_TELEMETRY_RECORDS = 512
"""Most records in one telemetry batch (about 50 KiB)."""
MAX_PROBLEMS = 20
"""Most problems a rejection lists (the count of the rest is in its reason)."""
MAX_TEXT = 300
"""Longest text (reason, problem, fault) a reply or status carries; longer is cut."""

"""States of the rig's state machine; telemetry carries the index."""

OPS = ("profile", "params", "reset")
ACTIVE_PARAMETER = "active"
"""Selector parameter of a payload-less `params` query that asks for the active profile."""
MAX_RIG_MESSAGE_BYTES = 1024 * 1024
"""Largest Zenoh message a rig's session delivers (above every `MAX_*_BYTES`, so an oversized payload up to it
still gets a reply naming its size); larger ones are dropped by Zenoh before any callback sees them."""

_ID_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
_ZID_RE = re.compile(r"^[0-9a-f]{1,32}$")
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


# ---------------------------------------------------------------------------------------------------- keys


def check_rig_id(rig: str, *, wildcard: bool = False) -> str:
    """A rig id is 1-64 lower-case letters, digits, `.`, `_` or `-` (or `*` for every rig where allowed)."""
    if wildcard and rig == "*":
        return rig
    if not isinstance(rig, str) or not _ID_RE.match(rig):
        allowed = " or '*'" if wildcard else ""
        raise UserError(f"rig id {rig!r} must be 1-64 lower-case letters, digits, '.', '_' or '-'{allowed}")
    return rig


def check_prefix(prefix: str) -> str:
    """A key prefix: one or more `/`-separated chunks of letters, digits, `_`, `.`, `-` (no wildcards)."""
    if not isinstance(prefix, str) or not prefix or not all(_CHUNK_RE.match(c) for c in prefix.split("/")):
        raise UserError(f"key prefix {prefix!r} must be chunks of letters, digits, '_', '.' or '-' separated by '/'")
    return prefix


@dataclass(frozen=True)
class Keys:
    """The key expressions of one rig (or of every rig with `rig="*"`)."""

    rig: str
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        check_rig_id(self.rig, wildcard=True)
        check_prefix(self.prefix)

    def _key(self, leaf: str) -> str:
        return f"{self.prefix}/rig/{self.rig}/{leaf}"

    @property
    def alive(self) -> str:
        """Liveliness tokens of the rig(s), whatever node announces them (`alive/<zid>`)."""
        return self._key("alive/*")

    def alive_of(self, zid: str) -> str:
        """The liveliness token of this rig run by the Zenoh node `zid`."""
        if not _ZID_RE.match(zid):
            raise ValueError(f"{zid!r} is not a Zenoh id")
        return self._key(f"alive/{zid}")

    def announcer_of(self, key_expr: object) -> str | None:
        """The Zenoh id in a liveliness token's key `<prefix>/rig/<id>/alive/<zid>`, or None (no or bad id)."""
        parts = str(key_expr).split("/")
        head = len(self.prefix.split("/"))
        if len(parts) != head + 4 or parts[head + 2] != "alive" or not _ZID_RE.match(parts[head + 3]):
            return None
        return parts[head + 3]

    @property
    def profile(self) -> str:
        return self._key("profile")

    @property
    def params(self) -> str:
        return self._key("params")

    @property
    def status(self) -> str:
        return self._key("status")

    @property
    def telemetry(self) -> str:
        return self._key("telemetry")

    @property
    def estop(self) -> str:
        return self._key("estop")

    @property
    def reset(self) -> str:
        return self._key("reset")

    def rig_of(self, key_expr: object) -> str | None:
        """The rig id in a concrete key of this prefix (`<prefix>/rig/<id>/...`), or None."""
        parts = str(key_expr).split("/")
        head = self.prefix.split("/")
        if len(parts) < len(head) + 3 or parts[: len(head)] != head or parts[len(head)] != "rig":
            return None
        rig = parts[len(head) + 1]
        return rig if _ID_RE.match(rig) else None


# ---------------------------------------------------------------------------------------------------- replies


def printable(text: object, limit: int = MAX_TEXT) -> str:
    """Text from the network for a terminal or a log: every character Python does not call printable (ESC,
    BEL, CR, bidi overrides, ...) escaped as `\\xNN` / `\\uNNNN`, at most `limit` characters."""
    s = str(text)
    if not s.isprintable():
        s = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return _cut(s, limit)


def check_replier(rig: str, replier: str | None, announcers: Mapping[str, set[str]]) -> str | None:
    """A warning when a reply in `rig`'s name came from a Zenoh node other than the one(s) whose liveliness
    token announces it (`announcers`: rig id -> Zenoh ids), or when several nodes announce it; None otherwise."""
    known = announcers.get(rig, set())
    if len(known) > 1:
        return (
            f"warning: {rig} is announced by {len(known)} Zenoh nodes ({', '.join(sorted(known))}): one of them "
            "pretends to be it (use user/password or TLS with access control, see README)"
        )
    if replier is not None and known and replier not in known:
        return (
            f"warning: the answer in {rig}'s name came from Zenoh node {replier}, not from {next(iter(known))} "
            "that announces it: another node pretends to be it (use user/password or TLS with access control)"
        )
    return None


def _cut(text: object, limit: int = MAX_TEXT) -> str:
    s = str(text)
    return s if len(s) <= limit else s[: limit - 3] + "..."


@dataclass(frozen=True)
class Ack:
    """A rig accepted a profile or a parameter change; `hash` is the content hash now active.

    JSON: `{"ok": true, "rig", "op", "id", "name", "kind", "hash"}`.
    """

    rig: str
    op: str
    id: str
    name: str
    kind: str
    hash: str

    ok = True

    @classmethod
    def of(cls, rig: str, op: str, profile: Profile) -> Ack:
        return cls(rig, op, profile.id, profile.name, profile.kind, profile.content_hash)

    def to_bytes(self) -> bytes:
        d = {
            "ok": True,
            "rig": self.rig,
            "op": self.op,
            "id": self.id,
            "name": self.name,
            "kind": self.kind,
            "hash": self.hash,
        }
        return json.dumps(d).encode()

    def __str__(self) -> str:
        if self.op == "reset":
            return f"{self.rig}: reset: FAULT cleared, ramping in {self.id} (hash {self.hash[:12]})"
        what = "profile" if self.op == "profile" else "parameters of"
        return printable(
            f'{self.rig}: accepted {what} {self.id} ({self.kind}, "{self.name}") hash {self.hash[:12]}', 1000
        )


@dataclass(frozen=True)
class Rejection:
    """A rig refused a profile or a parameter change; `field` names the culprit (None: the rig as a whole).

    JSON: `{"ok": false, "rig", "op", "field", "reason", "problems": [{"field", "message"}, ...]}`;
    `reason` is one line, the first problem and how many more.
    """

    rig: str
    op: str
    field: str | None
    reason: str
    problems: tuple[Problem, ...] = ()

    ok = False

    @classmethod
    def of(cls, rig: str, op: str, error: UserError) -> Rejection:
        """From a `ProfileError` (problems naming fields) or another `UserError` (a refusal by the rig)."""
        if isinstance(error, ProfileError):
            problems = tuple(Problem(_cut(p.field, 120), _cut(p.message)) for p in error.problems[:MAX_PROBLEMS])
            more = len(error.problems) - 1
            reason = str(problems[0]) + (f" (and {more} more)" if more else "")
            return cls(rig, op, problems[0].field, _cut(reason), problems)
        return cls(rig, op, None, _cut(" ".join(str(error).split()) or type(error).__name__))

    def to_bytes(self) -> bytes:
        d = {
            "ok": False,
            "rig": self.rig,
            "op": self.op,
            "field": self.field,
            "reason": self.reason,
            "problems": [{"field": p.field, "message": p.message} for p in self.problems],
        }
        return json.dumps(d).encode()

    def __str__(self) -> str:
        return printable(f"{self.rig}: rejected: {self.reason}", 1000)


def decode_reply(payload: bytes, *, ok: bool, rig: str | None = None) -> Ack | Rejection:
    """An `Ack` (from `reply`) or a `Rejection` (from `reply_err`) from its JSON bytes.

    `rig` is the id known from the reply's key (an ack's key names the rig; an error has no key).
    Raises `WireError` when the payload does not follow the contract.
    """
    d = _json_object(payload, MAX_REPLY_BYTES, "reply")
    claimed = d.get("rig")
    if not isinstance(claimed, str) or not _ID_RE.match(claimed) or (rig is not None and claimed != rig):
        raise WireError(f"reply: rig {_cut(claimed, 70)!r} does not match the key's rig {rig!r}")
    op = d.get("op")
    if op not in OPS:
        raise WireError(f"reply from {claimed}: op {_cut(op, 40)!r} is not one of {', '.join(OPS)}")
    if ok:
        texts = [d.get(k) for k in ("id", "name", "kind", "hash")]
        if d.get("ok") is not True or not all(isinstance(t, str) for t in texts):
            raise WireError(f"reply from {claimed}: not an ack (needs ok, id, name, kind and hash)")
        return Ack(claimed, op, *(_cut(t) for t in texts))
    reason, fld, raw = d.get("reason"), d.get("field"), d.get("problems", [])
    if d.get("ok") is not False or not isinstance(reason, str) or not (fld is None or isinstance(fld, str)):
        raise WireError(f"reply from {claimed}: not a rejection (needs ok, field and reason)")
    if not isinstance(raw, list) or not all(
        isinstance(p, dict) and isinstance(p.get("field"), str) and isinstance(p.get("message"), str) for p in raw
    ):
        raise WireError(f"reply from {claimed}: problems must be a list of {{field, message}}")
    problems = tuple(Problem(_cut(p["field"], 120), _cut(p["message"])) for p in raw[:MAX_PROBLEMS])
    return Rejection(claimed, op, None if fld is None else _cut(fld, 120), _cut(reason), problems)


# ---------------------------------------------------------------------------------------------------- payloads


def _payload_bytes(payload: object, limit: int, what: str, error: type[UserError]) -> bytes:
    """Bytes of a Zenoh payload (ZBytes, bytes or None), its size checked before it is copied."""
    if payload is None:
        raise _error(error, what, "empty payload")
    size = len(payload)  # type: ignore[arg-type]
    if size > limit:
        raise _error(error, what, f"{size} bytes is larger than the limit of {limit}")
    return payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else bytes(payload)  # type: ignore[arg-type]


def _error(error: type[UserError], what: str, message: str) -> UserError:
    return ProfileError([Problem(what, message)]) if error is ProfileError else error(f"{what}: {message}")


def _json_object(payload: object, limit: int, what: str, error: type[UserError] = WireError) -> dict:
    raw = _payload_bytes(payload, limit, what, error)
    try:
        data = json.loads(raw.decode("utf-8"), parse_constant=_reject_constant)
    except UnicodeDecodeError as e:
        raise _error(error, what, f"not UTF-8 text (byte {e.start})") from None
    except RecursionError:
        raise _error(error, what, "JSON nested too deeply") from None
    except ValueError as e:
        raise _error(error, what, f"not valid JSON: {_cut(e, 120)}") from None
    if not isinstance(data, dict):
        raise _error(error, what, f"expected a JSON object, got {type(data).__name__}")
    return data


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def parse_profile_payload(payload: object) -> Profile:
    """Validate a profile query payload: size first, then `profiles.parse_profile`. Raises `ProfileError`."""
    return parse_profile(_payload_bytes(payload, MAX_PROFILE_BYTES, "profile", ProfileError))


def encode_profile(profile: Profile) -> bytes:
    """A profile as a query payload; raises `ProfileError` when it is over the rigs' size limit."""
    data = profile.to_json().encode()
    if len(data) > MAX_PROFILE_BYTES:
        raise ProfileError([Problem("profile", f"{len(data)} bytes is larger than the limit of {MAX_PROFILE_BYTES}")])
    return data


def encode_params(updates: Mapping[str, object]) -> bytes:
    """Live parameter values `{dotted name: value}` as a query payload. Raises `ProfileError` when unfit to send."""
    _check_params(updates)
    try:
        data = json.dumps(dict(updates), allow_nan=False).encode()
    except (TypeError, ValueError) as e:
        raise ProfileError([Problem("params", f"values must be JSON numbers, lists or text: {e}")]) from None
    if len(data) > MAX_PARAMS_BYTES:
        raise ProfileError([Problem("params", f"{len(data)} bytes is larger than the limit of {MAX_PARAMS_BYTES}")])
    return data


def parse_params_payload(payload: object) -> dict[str, object]:
    """A live-parameter payload: a JSON object of 1..MAX_PARAMS dotted names to values. Raises `ProfileError`.

    The values are checked by the rig against its active profile (`Profile.with_values`).
    """
    data = _json_object(payload, MAX_PARAMS_BYTES, "params", ProfileError)
    _check_params(data)
    return data


def _check_params(updates: Mapping[str, object]) -> None:
    if not isinstance(updates, Mapping) or not updates:
        raise ProfileError([Problem("params", "expected at least one NAME=VALUE")])
    if len(updates) > MAX_PARAMS:
        raise ProfileError([Problem("params", f"{len(updates)} values; at most {MAX_PARAMS} per change")])
    for name in updates:
        if not isinstance(name, str) or not name:
            raise ProfileError([Problem("params", f"parameter name {_cut(name, 60)!r} is not a dotted name")])


def encode_estop(reason: str) -> bytes:
    return json.dumps({"reason": _cut(reason, 200)}).encode()


def parse_estop(payload: object) -> str:
    """The reason carried by an e-stop sample. Never fails: any sample on the key is an e-stop."""
    try:
        d = _json_object(payload, MAX_ESTOP_BYTES, "estop")
    except WireError as e:
        return f"estop over Zenoh (unreadable reason: {_cut(e, 100)})"
    reason = d.get("reason")
    return f"estop over Zenoh: {_cut(reason, 200)}" if isinstance(reason, str) and reason else "estop over Zenoh"


# ---------------------------------------------------------------------------------------------------- status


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


# ---------------------------------------------------------------------------------------------------- telemetry


@dataclass(frozen=True)
class TelemetryField:
    """One field of a telemetry record: numpy dtype (little-endian), SI unit, what it is."""

    name: str
    dtype: str
    unit: str
    doc: str


TELEMETRY_FIELDS: tuple[TelemetryField, ...] = (
    TelemetryField("seq", "<u8", "1", "record sequence number, +1 per tick; a gap is a lost record"),
    TelemetryField("time_s", "<f8", "s", "rig monotonic time of the tick"),
    TelemetryField("x_m", "<f8", "m", "lever position, shift axis, at the knob"),
    TelemetryField("y_m", "<f8", "m", "lever position, select axis, at the knob"),
    TelemetryField("vx_m_s", "<f8", "m/s", "lever velocity, shift axis"),
    TelemetryField("vy_m_s", "<f8", "m/s", "lever velocity, select axis"),
    TelemetryField("force_x_N", "<f8", "N", "commanded force, shift axis"),
    TelemetryField("force_y_N", "<f8", "N", "commanded force, select axis"),
    TelemetryField("load_x_N", "<f8", "N", "load cell (force of the hand), shift axis"),
    TelemetryField("load_y_N", "<f8", "N", "load cell (force of the hand), select axis"),
    TelemetryField("compute_us", "<f4", "us", "compute time of the tick"),
    TelemetryField("lateness_us", "<f4", "us", "start of the tick after its deadline"),
    TelemetryField("state", "u1", "1", "rig state, index into RIG_STATES"),
    TelemetryField("gear", "u1", "1", "engaged gear, index into GEAR_NAMES"),
    TelemetryField("sleeve_m", "<f8", "m", "model signal: sleeve position (NaN where the kind has none)"),
    TelemetryField("slip_rad_s", "<f8", "rad/s", "model signal: synchronizer slip speed (NaN where none)"),
    TelemetryField("cone_torque_Nm", "<f8", "N m", "model signal: synchronizer cone torque (NaN where none)"),
    TelemetryField("phase", "u1", "1", "model signal: shift phase code of the model (0 where none)"),
    TelemetryField("model_ticks", "u1", "1", "model ticks run in this tick: 1, 0 when held, more in catch-up"),
)
"""The telemetry record, field by field: the one definition used by the rig, the wire and the recorder."""

TELEMETRY_DTYPE = np.dtype([(f.name, f.dtype) for f in TELEMETRY_FIELDS])
"""Packed structured dtype of one record (no padding)."""
TELEMETRY_SCHEMA = zlib.crc32(json.dumps(TELEMETRY_DTYPE.descr).encode())
"""Fingerprint of the record layout: a batch from a rig with another field list is refused, not misread."""
_TELEMETRY_MAGIC = b"SFTM"
TELEMETRY_HEADER_DTYPE = np.dtype([("magic", "S4"), ("schema", "<u4"), ("count", "<u4")])
"""Header of a batch: magic `SFTM`, `TELEMETRY_SCHEMA`, record count; the records follow it."""


def empty_telemetry(n: int = 0) -> np.ndarray:
    """(n,) zeroed telemetry records (model signals NaN)."""
    rec = np.zeros(n, TELEMETRY_DTYPE)
    for name in ("sleeve_m", "slip_rad_s", "cone_torque_Nm"):
        rec[name] = np.nan
    return rec


def encode_telemetry(records: np.ndarray) -> bytes:
    """One batch: header + (n,) records of `TELEMETRY_DTYPE`, 0 < n <= MAX_TELEMETRY_RECORDS."""
    if records.dtype != TELEMETRY_DTYPE or records.ndim != 1:
        raise ValueError(f"telemetry records must be a 1-d array of TELEMETRY_DTYPE, got {records.dtype}")
    if not 0 < len(records) <= MAX_TELEMETRY_RECORDS:
        raise ValueError(f"a telemetry batch holds 1..{MAX_TELEMETRY_RECORDS} records, got {len(records)}")
    header = np.array([(_TELEMETRY_MAGIC, TELEMETRY_SCHEMA, len(records))], TELEMETRY_HEADER_DTYPE)
    return header.tobytes() + np.ascontiguousarray(records).tobytes()


def decode_telemetry(payload: object) -> np.ndarray:
    """(n,) records of `TELEMETRY_DTYPE` from one batch. Raises `WireError` on anything that is not one."""
    size = 0 if payload is None else len(payload)  # type: ignore[arg-type]
    hsize, rsize = TELEMETRY_HEADER_DTYPE.itemsize, TELEMETRY_DTYPE.itemsize
    if size < hsize or size > hsize + MAX_TELEMETRY_RECORDS * rsize:
        raise WireError(f"telemetry: batch of {size} bytes is outside {hsize}..{hsize + MAX_TELEMETRY_RECORDS * rsize}")
    raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else bytes(payload)  # type: ignore[arg-type]
    header = np.frombuffer(raw, TELEMETRY_HEADER_DTYPE, count=1)[0]
    if header["magic"] != _TELEMETRY_MAGIC:
        raise WireError("telemetry: not a telemetry batch (bad magic)")
    if int(header["schema"]) != TELEMETRY_SCHEMA:
        raise WireError(
            f"telemetry: record layout {int(header['schema']):#010x} differs from this shiftfeel's "
            f"{TELEMETRY_SCHEMA:#010x} (author and rig run different versions)"
        )
    count = int(header["count"])
    if count < 1 or size != hsize + count * rsize:
        raise WireError(f"telemetry: header says {count} records but the batch holds {(size - hsize) / rsize:g}")
    return np.frombuffer(raw, TELEMETRY_DTYPE, count=count, offset=hsize).copy()


def count_lost(seq: np.ndarray) -> tuple[int, int]:
    """`(lost, duplicates)` in received sequence numbers: lost are the numbers missing between the first and
    the last received; duplicates are numbers received more than once."""
    if len(seq) == 0:
        return 0, 0
    unique = np.unique(seq)
    return int(unique[-1] - unique[0] + 1 - len(unique)), int(len(seq) - len(unique))


# ---------------------------------------------------------------------------------------------------- configuration

_IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
_KNOWN_PROTOCOLS = (*_IP_PROTOCOLS, "unixsock-stream", "unixpipe", "serial", "vsock")
_HOST_RE = re.compile(r"^(\[[0-9A-Fa-f:.%a-z]+\]|[A-Za-z0-9]([A-Za-z0-9.-]{0,251}[A-Za-z0-9])?)$")
_PATH_KEYS = (
    "transport/auth/usrpwd/dictionary_file",
    "transport/link/tls/root_ca_certificate",
    "transport/link/tls/listen_private_key",
    "transport/link/tls/listen_certificate",
    "transport/link/tls/connect_private_key",
    "transport/link/tls/connect_certificate",
)


def check_endpoint(endpoint: str, option: str = "--connect") -> str:
    """Check a Zenoh endpoint `PROTOCOL/HOST:PORT` (e.g. `tcp/192.168.1.20:7447`). Raises `UserError`."""
    example = f"{option} {endpoint!r}: not an endpoint like tcp/192.168.1.20:7447"
    proto, _, rest = endpoint.partition("/")
    if not rest or proto not in _KNOWN_PROTOCOLS:
        raise UserError(f"{example} (protocol {proto!r} is not one of {', '.join(_KNOWN_PROTOCOLS)})")
    if proto in _IP_PROTOCOLS:
        address = re.split(r"[?#]", rest, maxsplit=1)[0]
        host, sep, port = address.rpartition(":")
        lowest = 1 if option == "--connect" else 0
        if not sep or not port.isdigit() or not lowest <= int(port) <= 65535:
            raise UserError(f"{example} (port {port!r} is not {lowest}-65535)")
        if not _HOST_RE.match(host) or (re.fullmatch(r"[0-9.]+", host) and not _is_ipv4(host)):
            raise UserError(f"{example} (host {host!r} is not an IP address or host name)")
    return endpoint


def _is_ipv4(host: str) -> bool:
    parts = host.split(".")
    return len(parts) == 4 and all(p.isdigit() and int(p) <= 255 for p in parts)


def _zenoh_message(error: Exception) -> str:
    """Zenoh's error text as one line, without its Rust source location."""
    text = re.sub(r"\s+at /\S+\.rs:\d+\.?", "", str(error))
    msg = re.search(r'msg: "((?:[^"\\]|\\.)*)"', text)
    where = re.search(r"line: (\d+), column: (\d+)", text)
    if msg:
        return msg.group(1) + (f" (line {where.group(1)}, column {where.group(2)})" if where else "")
    pest = re.search(r"-->\s*(\d+):(\d+).*?=\s*(.+)", text, re.S)
    if pest:
        return f"{' '.join(pest.group(3).split())} (line {pest.group(1)}, column {pest.group(2)})"
    return " ".join(text.split())


def _get(config: zenoh.Config, key: str) -> object:
    return json.loads(config.get_json(key))


def zenoh_config(
    connect: Sequence[str] = (),
    listen: Sequence[str] = (),
    config_file: str | Path | None = None,
    *,
    default_connect: Sequence[str] = (),
    default_listen: Sequence[str] = (),
    max_message_bytes: int | None = None,
) -> zenoh.Config:
    """A Zenoh configuration for shiftfeel: peer mode, multicast scouting off, explicit endpoints.

    **Arguments:**

    - `connect`, `listen`: endpoints from the command line; they replace the file's lists.
    - `config_file`: a Zenoh JSON5 file (user/password, TLS, access control: see `runtime/config/`).
      Relative paths of its password dictionary and certificates are taken relative to the file.
      The file may set `mode` (e.g. `client` to go through a router); multicast scouting is always off.
    - `default_connect`, `default_listen`: used when neither the command line nor the file gives endpoints.
      Without them a node listens nowhere (Zenoh's default would be every interface).
    - `max_message_bytes`: largest message the session delivers; larger ones are dropped on arrival
      (a rig: `MAX_RIG_MESSAGE_BYTES`). None keeps Zenoh's (or the file's) limit, 1 GiB by default.

    Raises `UserError` (one line) for a missing or malformed file or endpoint.
    """
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise UserError(f"--zenoh-config {config_file}: no such file")
        try:
            config = zenoh.Config.from_file(str(path))
        except zenoh.ZError as e:
            raise UserError(f"--zenoh-config {config_file}: {_zenoh_message(e)}") from None
        for key in _PATH_KEYS:
            value = _get(config, key)
            if isinstance(value, str) and value and not Path(value).is_absolute():
                config.insert_json5(key, json.dumps(str((path.parent / value).resolve())))
    else:
        config = zenoh.Config()
    pristine = zenoh.Config()
    try:
        if _get(config, "mode") is None:
            config.insert_json5("mode", json.dumps("peer"))
        config.insert_json5("scouting/multicast/enabled", "false")
        config.insert_json5("timestamping/enabled", "true")  # the status cache (advanced publisher) needs it
        if max_message_bytes is not None:
            # Zenoh's own bound on a reassembled message; it lets some through, so the filter below as well.
            config.insert_json5("transport/link/rx/max_message_size", str(int(max_message_bytes)))
            # and no larger payload on any key (e-stop included) reaches a callback of this session
            big = {"id": "shiftfeel-size-limit", "flows": ["ingress"], "messages": ["put", "delete", "query", "reply"],
                   "key_exprs": ["**"], "size_limit": int(max_message_bytes)}  # fmt: skip
            filters = _get(config, "low_pass_filter")
            config.insert_json5("low_pass_filter", json.dumps([*(filters if isinstance(filters, list) else []), big]))
        for option, given, default, key in (
            ("--connect", connect, default_connect, "connect/endpoints"),
            ("--listen", listen, default_listen, "listen/endpoints"),
        ):
            for endpoint in given:
                check_endpoint(endpoint, option)
            current = _get(config, key)
            if given:
                config.insert_json5(key, json.dumps(list(given)))
            elif current == _get(pristine, key) or not current:
                config.insert_json5(key, json.dumps(list(default)))
    except zenoh.ZError as e:
        raise UserError(f"Zenoh configuration: {_zenoh_message(e)}") from None
    return config


def authentication_of(config: zenoh.Config) -> str | None:
    """How peers are authenticated by this configuration (`"user/password"`, `"TLS client certificates"`), or
    None when anyone who reaches the endpoints may open a session."""
    if _get(config, "transport/auth/usrpwd/dictionary_file"):
        return "user/password"
    if _get(config, "transport/link/tls/enable_mtls") is True:
        return "TLS client certificates"
    return None


def open_rig_warning(config: zenoh.Config) -> str | None:
    """What a rig without authentication says once at start (None when its configuration authenticates peers)."""
    if authentication_of(config) is not None:
        return None
    return (
        "this rig runs Zenoh without authentication: anyone who reaches its endpoints can push profiles to it, "
        "stop it, and answer in its name; use --zenoh-config with user/password or TLS and access control "
        "(runtime/config/, see the README)"
    )


def configured_endpoints(config: zenoh.Config) -> list[str]:
    """The connect endpoints of a configuration (for messages like "nothing answered at ...")."""
    value = _get(config, "connect/endpoints")
    return [str(v) for v in value] if isinstance(value, list) else []


def open_session(config: zenoh.Config) -> zenoh.Session:
    """Open a Zenoh session; a failure (port in use, bad certificate, ...) is a one-line `UserError`."""
    try:
        return zenoh.open(config)
    except zenoh.ZError as e:
        raise UserError(f"cannot open a Zenoh session: {_zenoh_message(e)}") from None


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """The Zenoh options shared by every command that talks to rigs (and by `shiftfeel rig`)."""
    group = parser.add_argument_group("zenoh")
    group.add_argument(
        "--connect",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to connect to, e.g. tcp/192.168.1.20:{DEFAULT_PORT} (repeatable)",
    )
    group.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help=f"endpoint to listen on, e.g. tcp/0.0.0.0:{DEFAULT_PORT} (repeatable)",
    )
    group.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="Zenoh JSON5 configuration (user/password, TLS, access control; see runtime/config/)",
    )
    group.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix of the rigs (default {DEFAULT_PREFIX})")


def config_from_args(args: argparse.Namespace, role: str) -> zenoh.Config:
    """The configuration from `add_zenoh_arguments` options; `role` `"author"` connects to
    `DEFAULT_ENDPOINT` by default, `"rig"` listens on it by default."""
    if role not in ("author", "rig"):
        raise ValueError(f"role must be 'author' or 'rig', got {role!r}")
    default = [DEFAULT_ENDPOINT]
    return zenoh_config(
        args.connect,
        args.listen,
        args.zenoh_config,
        default_connect=default if role == "author" else (),
        default_listen=default if role == "rig" else (),
        max_message_bytes=MAX_RIG_MESSAGE_BYTES if role == "rig" else None,
    )
