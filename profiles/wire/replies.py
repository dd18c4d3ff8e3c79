"""What a rig answers a query: an `Ack` or a `Rejection`, and the check of who sent it.

A reply names the Zenoh node that sent it (`replier_id`); the rig's liveliness token carries the id of the
node that runs it, so a client can tell a reply in the rig's name from another node (`check_replier`). Without
authentication (user/password or TLS with access control) any node on the network can do that.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass

from physics.errors import Problem, ProfileError, UserError, WireError

from ..model import Profile
from .keys import _ID_RE
from .payload import _cut, _json_object, printable

MAX_REPLY_BYTES = 64 * 1024
"""Largest ack or rejection an author parses."""
MAX_PROBLEMS = 20
"""Most problems a rejection lists (the count of the rest is in its reason)."""
OPS = ("profile", "params", "reset")
"""The queries a rig answers with an `Ack` or a `Rejection`."""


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
