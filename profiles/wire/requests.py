"""What an author sends a rig: profile, live-parameter and e-stop payloads, encoded and checked.

A rig checks a payload's size before it parses it (`MAX_*_BYTES`; `MAX_PROFILE_BYTES` is the profile format's own
limit, in `profiles.model`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping

from physics.errors import Problem, ProfileError, WireError

from ..model import MAX_PROFILE_BYTES, Profile, parse_profile
from .payload import _cut, _json_object, _payload_bytes

MAX_PARAMS_BYTES = 4 * 1024
"""Largest live-parameter payload a rig parses."""
MAX_PARAMS = 64
"""Most values one live-parameter change may set."""
MAX_ESTOP_BYTES = 1024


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
