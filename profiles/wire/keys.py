"""The key space of the rigs: one key expression per thing a rig offers, under a prefix, per rig id.

| key | what |
|---|---|
| `<prefix>/rig/<id>/alive/<zid>` | liveliness token: the rig is online, as the Zenoh node `<zid>` |
| `<prefix>/rig/<id>/profile` | queryable: payload = profile JSON; reply = `Ack` JSON, or `reply_err` with `Rejection` JSON |
| `<prefix>/rig/<id>/params` | queryable: payload = JSON object `{dotted name: value}` applied to the ACTIVE profile; |
| | without a payload and with the parameter `active` (`params?active`), the reply is the active profile's JSON |
| `<prefix>/rig/<id>/reset` | queryable: any payload (not read) clears a latched FAULT; reply = `Ack` or `Rejection` |
| `<prefix>/rig/<id>/status` | advanced publisher with a cache of 1: `Status` JSON; late joiners get the last one |
| `<prefix>/rig/<id>/telemetry` | publisher: batches of fixed-size records (`encode_telemetry`) with sequence numbers |
| `<prefix>/rig/<id>/estop` | subscriber: any sample stops the rig; payload `{"reason": text}` (optional) |
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from physics.errors import UserError

DEFAULT_PREFIX = "shiftfeel"
ACTIVE_PARAMETER = "active"
"""Selector parameter of a payload-less `params` query that asks for the active profile."""

_ID_RE = re.compile(r"^[a-z0-9][a-z0-9._-]{0,63}$")
_ZID_RE = re.compile(r"^[0-9a-f]{1,32}$")
_CHUNK_RE = re.compile(r"^[A-Za-z0-9_.-]+$")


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
