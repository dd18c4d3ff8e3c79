"""Reading payloads from the network: the size checked before anything is copied or parsed, JSON objects only,
and text made safe for a terminal."""

from __future__ import annotations

import json

import zenoh

from physics.errors import Problem, ProfileError, UserError, WireError

MAX_TEXT = 300
"""Longest text (reason, problem, fault) a reply or status carries; longer is cut."""


def printable(text: object, limit: int = MAX_TEXT) -> str:
    """Text from the network for a terminal or a log: every character Python does not call printable (ESC,
    BEL, CR, bidi overrides, ...) escaped as `\\xNN` / `\\uNNNN`, at most `limit` characters."""
    s = str(text)
    if not s.isprintable():
        s = "".join(c if c.isprintable() else c.encode("unicode_escape").decode("ascii") for c in s)
    return _cut(s, limit)


def _cut(text: object, limit: int = MAX_TEXT) -> str:
    s = str(text)
    return s if len(s) <= limit else s[: limit - 3] + "..."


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
