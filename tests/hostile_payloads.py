"""Hostile payloads for a rig's Zenoh side, shared by the in-memory node's tests (tests/test_zenoh_rig.py) and the
real rig's (tests/test_rig_hostile.py): hypothesis strategies of `(payload, field)`, where `field` is what the
rejection must name (None: any rejection), and `query_raw`, which returns every reply to a raw query."""

from __future__ import annotations

import copy
import json
import math

import zenoh
from hypothesis import HealthCheck, settings
from hypothesis import strategies as st

import profiles
from author.rig_client import is_zenoh_timeout
from physics import MODEL_PARAMS
from profiles import wire
from profiles.model import SECTION_SETS

HOSTILE = settings(deadline=None, database=None, suppress_health_check=list(HealthCheck))
"""Hypothesis settings of the fuzz tests: no deadline (a loaded machine), no example database (a run does not
depend on the last one)."""


def query_raw(session: zenoh.Session, key: str, payload: bytes, timeout_s: float = 2.0) -> list:
    """Every reply to a raw query: decoded acks and rejections, "timeout" for Zenoh's timeout."""
    out: list = []
    for reply in session.get(
        key,
        payload=payload,
        target=zenoh.QueryTarget.ALL,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout_s,
    ):
        if reply.ok is not None:
            out.append(wire.decode_reply(reply.ok.payload, ok=True, rig=wire.Keys("*").rig_of(reply.ok.key_expr)))
        elif is_zenoh_timeout(reply):
            out.append("timeout")
        else:
            out.append(wire.decode_reply(reply.err.payload, ok=False))
    return out


VALID = profiles.parse_profile({"schema_version": 1, "id": "test-a", "name": "Test A", "kind": "physical"}).to_dict()
SPECS = (
    [("gate", s) for s in SECTION_SETS["gate"]]
    + [("limits", s) for s in SECTION_SETS["limits"]]
    + [("operating", s) for s in SECTION_SETS["operating"]]
    + [("parameters", s) for s in MODEL_PARAMS["physical"]]
)
JSON = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(max_size=10),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=10), inner, max_size=4),
    max_leaves=15,
)
WORD = st.text("abcdefghijklmnopqrstuvwxyz_", min_size=1, max_size=8)


def bad_values(spec) -> st.SearchStrategy:
    """Values that `spec` never accepts."""
    options = [
        st.none(),
        st.booleans(),
        st.just({}),
        WORD.filter(lambda w: w not in (spec.choices or ()) and w not in ("nan", "inf", "infinity")),
    ]
    size = spec.shape[0] if spec.shape else 1
    options.append(st.just([spec.default_value().reshape(-1)[0]] * (size + 1)))
    for edge in (spec.upper + abs(spec.upper) + 1.0, spec.lower - abs(spec.lower) - 1.0):
        if math.isfinite(edge):
            options.append(st.just(edge if not spec.shape else [edge] * size))
    if spec.integer and spec.lower + 0.5 < spec.upper:
        options.append(st.just(spec.lower + 0.5 if not spec.shape else [spec.lower + 0.5] * size))
    return st.one_of(options)


@st.composite
def one_bad_field(draw) -> tuple[bytes, str]:
    """A stock-looking profile with one field wrong; returns (payload, the field the error must name)."""
    d = copy.deepcopy(VALID)
    if draw(st.booleans()):
        section, spec = draw(st.sampled_from(SPECS))
        d[section][spec.name] = draw(bad_values(spec))
        return json.dumps(d).encode(), spec.name
    name, bad = draw(
        st.sampled_from(
            [
                ("schema_version", st.sampled_from(["1", None, 1.5, True, [1]])),
                ("id", st.sampled_from(["", "Upper", "a b", 5, None, "x" * 70])),
                ("name", st.sampled_from(["", 7, ["x"], "y" * 501])),
                ("kind", st.sampled_from(["quantum", 3, None, ""])),
                ("gate", st.sampled_from([[1], "x", 2])),
                ("operating", st.sampled_from([[], "x"])),
                ("operating.shift", st.sampled_from(["1-1", "2-N", "x", 5, None])),
                ("operating.engaged_gear", st.sampled_from(["9", 0, None])),
                ("colour", JSON),
            ]
        )
    )
    value = draw(bad)
    if name.startswith("operating."):
        d["operating"][name.split(".")[1]] = value
    else:
        d[name] = value
    return json.dumps(d).encode(), name


def truncated(draw_cut: int) -> bytes:
    text = json.dumps(VALID).encode()
    return text[: draw_cut % len(text)]


PROFILE_PAYLOADS = st.one_of(
    st.binary(max_size=600).map(lambda b: (b, None)),
    st.integers(0, 10**6).map(lambda n: (truncated(n), None)),
    st.integers(800, 120_000).map(lambda n: (b'{"a":' * n + b"1" + b"}" * n, None)),
    st.integers(2000, 200_000).map(lambda n: (b"[" * n + b"]" * n, None)),
    st.integers(1, 3000).map(lambda n: (b" " * (wire.MAX_PROFILE_BYTES + n) + b"{}", "profile")),
    JSON.map(lambda v: (json.dumps(v).encode(), None)),
    one_bad_field(),
)


PARAM_NAMES = [spec.name for _, spec in SPECS]


@st.composite
def bad_update(draw) -> tuple[bytes, str | None]:
    section, spec = draw(st.sampled_from(SPECS))
    updates = {spec.name: draw(bad_values(spec))}
    if draw(st.booleans()):
        updates[draw(st.sampled_from(PARAM_NAMES).filter(lambda n: n != spec.name))] = draw(JSON)
    return json.dumps(updates).encode(), None


PARAMS_PAYLOADS = st.one_of(
    st.binary(max_size=300).map(lambda b: (b, None)),
    st.dictionaries(WORD.filter(lambda w: w not in PARAM_NAMES), JSON, min_size=1, max_size=5).map(
        lambda d: (json.dumps(d).encode(), None)
    ),
    JSON.filter(lambda v: not isinstance(v, dict) or not v).map(lambda v: (json.dumps(v).encode(), "params")),
    st.integers(1, 3000).map(
        lambda n: (b'{"limits.max_force": ' + b"1" * (wire.MAX_PARAMS_BYTES + n) + b"}", "params")
    ),
    st.integers(500, 5000).map(lambda n: (b'{"limits.max_force":' + b"[" * n + b"]" * n + b"}", None)),
    bad_update(),
)


NEAR_MISS = st.integers(1, 300).map(
    lambda n: (json.dumps({**VALID, "parameters": {f"linkage.ratio{i}": 1 for i in range(n)}}).encode(), None)
)
RAISED = st.sampled_from(
    [
        (json.dumps({**VALID, "kind": []}).encode(), "kind"),
        (json.dumps({**VALID, "kind": {}}).encode(), "kind"),
        (json.dumps({**VALID, "kind": ["physical"]}).encode(), "kind"),
        (json.dumps({**VALID, "limits": {"limits.max_force": 10**400}}).encode(), "limits.max_force"),
        (json.dumps({**VALID, "gate": {"gate.layout": [10**500]}}).encode(), "gate.layout"),
        (json.dumps({**VALID, "operating": {"shift": {}}}).encode(), "operating.shift"),
        (json.dumps({**VALID, "operating": {"engaged_gear": []}}).encode(), "operating.engaged_gear"),
    ]
)
OVERSIZED = st.integers(1, 200_000).map(lambda n: (b"{" + b" " * (wire.MAX_PROFILE_BYTES + n) + b"}", "profile"))
ALL_PROFILE_PAYLOADS = st.one_of(PROFILE_PAYLOADS, NEAR_MISS, RAISED, OVERSIZED)
ESTOP_PAYLOADS = st.one_of(
    st.binary(max_size=64),
    st.integers(1, 100_000).map(lambda n: b'{"reason": "' + b"x" * (wire.MAX_ESTOP_BYTES + n) + b'"}'),
    st.text(max_size=40).map(lambda t: wire.encode_estop(t)),
)
