"""The Zenoh contract (profiles/wire/) without a network: keys, replies, payload parsing, status,
telemetry encoding, and the configuration helper."""

from __future__ import annotations

import contextlib
import json
import socket

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import profiles
from physics.errors import Problem, ProfileError, UserError
from profiles import wire

FAST = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
JSON = st.recursive(
    st.none() | st.booleans() | st.integers(-(10**6), 10**6) | st.floats(allow_nan=False) | st.text(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=20), inner, max_size=5),
    max_leaves=20,
)


def _profile() -> profiles.Profile:
    return profiles.parse_profile({"schema_version": 1, "id": "test-a", "name": "Test A", "kind": "physical"})


# ---------------------------------------------------------------------------------------------------- keys


def test_keys_of_one_rig_and_of_all():
    k = wire.Keys("rig-a")
    assert (k.alive, k.profile, k.params) == (
        "shiftfeel/rig/rig-a/alive/*",
        "shiftfeel/rig/rig-a/profile",
        "shiftfeel/rig/rig-a/params",
    )
    assert (k.status, k.telemetry, k.estop) == (
        "shiftfeel/rig/rig-a/status",
        "shiftfeel/rig/rig-a/telemetry",
        "shiftfeel/rig/rig-a/estop",
    )
    assert wire.Keys("*", "lab/b2").profile == "lab/b2/rig/*/profile"
    assert wire.Keys("*", "lab/b2").rig_of("lab/b2/rig/rig-7/status") == "rig-7"
    assert wire.Keys("*").rig_of("other/rig/rig-7/status") is None
    assert wire.Keys("*").rig_of("shiftfeel/rig/UPPER/status") is None


@pytest.mark.parametrize("rig", ["", "Rig", "a/b", "a*", "x" * 65, "**", "$*"])
def test_bad_rig_ids_are_user_errors(rig):
    with pytest.raises(UserError, match="rig id"):
        wire.Keys(rig)


@pytest.mark.parametrize("prefix", ["", "a//b", "a/*", "a/**", "@adv", "a b"])
def test_bad_prefixes_are_user_errors(prefix):
    with pytest.raises(UserError, match="prefix"):
        wire.Keys("rig-a", prefix)


# ---------------------------------------------------------------------------------------------------- replies


def test_ack_round_trip_carries_hash_kind_name():
    p = _profile()
    ack = wire.Ack.of("rig-a", "profile", p)
    back = wire.decode_reply(ack.to_bytes(), ok=True, rig="rig-a")
    assert back == ack and back.hash == p.content_hash and back.kind == "physical" and back.name == "Test A"
    assert str(back).startswith("rig-a: accepted profile test-a (physical")


def test_rejection_names_the_first_field_and_counts_the_rest():
    err = ProfileError([Problem("limits.max_force", "value 5000 N is outside [1, 1000]"), Problem("id", "missing")])
    rej = wire.Rejection.of("rig-a", "profile", err)
    back = wire.decode_reply(rej.to_bytes(), ok=False)
    assert back == rej and back.field == "limits.max_force"
    assert back.reason == "limits.max_force: value 5000 N is outside [1, 1000] (and 1 more)"
    assert [p.field for p in back.problems] == ["limits.max_force", "id"]


def test_refusal_by_the_rig_has_no_field():
    rej = wire.Rejection.of("rig-a", "params", UserError("no active\nprofile"))
    back = wire.decode_reply(rej.to_bytes(), ok=False)
    assert (
        back.field is None and back.reason == "no active profile" and str(back) == "rig-a: rejected: no active profile"
    )


def test_reply_from_another_rig_than_its_key_is_refused():
    ack = wire.Ack.of("rig-a", "profile", _profile())
    with pytest.raises(wire.WireError, match="does not match"):
        wire.decode_reply(ack.to_bytes(), ok=True, rig="rig-b")


@FAST
@given(st.binary(max_size=300) | JSON.map(lambda v: json.dumps(v).encode()), st.booleans())
def test_decode_reply_fails_only_with_wire_error(payload, ok):
    try:
        reply = wire.decode_reply(payload, ok=ok)
    except wire.WireError:
        return
    assert reply.ok is ok


def test_decode_reply_refuses_oversize():
    with pytest.raises(wire.WireError, match="larger than the limit"):
        wire.decode_reply(b" " * (wire.MAX_REPLY_BYTES + 1), ok=True)


# ---------------------------------------------------------------------------------------------------- payloads


def test_profile_payload_round_trip():
    p = _profile()
    assert wire.parse_profile_payload(wire.encode_profile(p)).content_hash == p.content_hash


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (None, "profile: empty payload"),
        (b"", "profile: not valid JSON"),
        (b"\xff\xfe", "profile: not UTF-8"),
        (b"[" * 50_000, "nested too deeply"),
        (b" " * (wire.MAX_PROFILE_BYTES + 1), "larger than the limit of 262144"),
        (b"[1, 2]", "expected a JSON object"),
    ],
)
def test_malformed_profile_payloads_name_the_cause(payload, message):
    with pytest.raises(ProfileError, match=message.replace("[", r"\[")):
        wire.parse_profile_payload(payload)


@FAST
@given(st.binary(max_size=500) | JSON.map(lambda v: json.dumps(v).encode()))
def test_profile_payload_fails_only_with_profile_error(payload):
    with pytest.raises(ProfileError):
        wire.parse_profile_payload(payload)


def test_params_payload_round_trip():
    updates = {"limits.max_force": 150.0, "sync.tip_shape": "rounded", "inner.detent_force": [1.0] * 13}
    assert wire.parse_params_payload(wire.encode_params(updates)) == updates


@pytest.mark.parametrize(
    ("payload", "message"),
    [
        (b"{}", "at least one"),
        (b"[]", "expected a JSON object"),
        (json.dumps({f"a{i}": 1 for i in range(wire.MAX_PARAMS + 1)}).encode(), "at most 64"),
        (b'{"a": "' + b"x" * wire.MAX_PARAMS_BYTES + b'"}', "larger than the limit of 4096"),
        (b'{"": 1}', "not a dotted name"),
        (b'{"a": NaN}', "not valid JSON"),
    ],
)
def test_malformed_params_payloads_name_the_cause(payload, message):
    with pytest.raises(ProfileError, match=message):
        wire.parse_params_payload(payload)


@FAST
@given(st.binary(max_size=300) | JSON.map(lambda v: json.dumps(v).encode()))
def test_params_payload_fails_only_with_profile_error(payload):
    try:
        updates = wire.parse_params_payload(payload)
    except ProfileError:
        return
    assert isinstance(updates, dict) and 0 < len(updates) <= wire.MAX_PARAMS


def test_encode_params_refuses_what_a_rig_would_refuse():
    with pytest.raises(ProfileError, match="JSON numbers"):
        wire.encode_params({"limits.max_force": float("nan")})
    with pytest.raises(ProfileError, match="larger than the limit"):
        wire.encode_params({"inner.detent_force": [1.0] * 1000})


@FAST
@given(st.none() | st.binary(max_size=2000))
def test_any_estop_payload_gives_a_reason(payload):
    reason = wire.parse_estop(payload)
    assert reason.startswith("estop over Zenoh") and len(reason) < 400


def test_estop_reason_round_trip():
    assert wire.parse_estop(wire.encode_estop("hand slipped")) == "estop over Zenoh: hand slipped"


# ---------------------------------------------------------------------------------------------------- status


def _status(**over) -> dict:
    d = {
        "rig": "rig-a",
        "seq": 3,
        "time_s": 1.7e9,
        "state": "RUNNING",
        "active": wire.ActiveProfile.of(_profile()).to_dict(),
        "faults": [],
        "loop": {"ticks": 10, "p99_us": 40.0},
        "node": {"accepted": 1},
    }
    d.update(over)
    return d


def test_status_round_trip():
    s = wire.Status.from_dict(_status(loop={"ticks": 10, "lateness_max_us": float("nan")}))
    back = wire.Status.from_bytes(s.to_bytes())
    assert back.active == wire.ActiveProfile.of(_profile()) and back.loop == {"ticks": 10, "lateness_max_us": None}
    assert (back.rig, back.seq, back.state, back.node) == ("rig-a", 3, "RUNNING", {"accepted": 1})


@pytest.mark.parametrize(
    ("over", "message"),
    [
        ({"state": "DANCING"}, "state"),
        ({"seq": -1}, "seq"),
        ({"active": {"id": "x"}}, "active"),
        ({"faults": "x"}, "faults"),
        ({"loop": {"a": [1]}}, "loop"),
        ({"rig": "A"}, "rig"),
        ({"time_s": None}, "time_s"),
    ],
)
def test_status_names_the_field_that_does_not_fit(over, message):
    with pytest.raises(wire.WireError, match=message):
        wire.Status.from_dict(_status(**over))


@FAST
@given(st.binary(max_size=300) | JSON.map(lambda v: json.dumps(v).encode()))
def test_status_decoder_fails_only_with_wire_error(payload):
    with contextlib.suppress(wire.WireError):
        wire.Status.from_bytes(payload)


# ---------------------------------------------------------------------------------------------------- telemetry


def test_telemetry_record_is_one_packed_definition():
    assert wire.TELEMETRY_DTYPE.names == tuple(f.name for f in wire.TELEMETRY_FIELDS)
    assert wire.TELEMETRY_DTYPE.itemsize == sum(np.dtype(f.dtype).itemsize for f in wire.TELEMETRY_FIELDS)
    for required in (
        "seq",
        "time_s",
        "x_m",
        "y_m",
        "vx_m_s",
        "vy_m_s",
        "force_x_N",
        "force_y_N",
        "load_x_N",
        "load_y_N",
        "compute_us",
        "lateness_us",
        "state",
        "gear",
    ):
        assert required in wire.TELEMETRY_DTYPE.names


@settings(FAST, max_examples=60)
@given(hnp.arrays(wire.TELEMETRY_DTYPE, st.sampled_from([1, 2, 17, wire.MAX_TELEMETRY_RECORDS])))
def test_telemetry_round_trip_is_bit_exact(records):
    back = wire.decode_telemetry(wire.encode_telemetry(records))
    assert back.dtype == wire.TELEMETRY_DTYPE and back.tobytes() == records.tobytes()


@FAST
@given(st.binary(max_size=3000))
def test_telemetry_decoder_fails_only_with_wire_error_on_random_bytes(payload):
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(payload)


@FAST
@given(st.integers(1, 40), st.data())
def test_telemetry_decoder_refuses_truncated_or_altered_batches(n, data):
    good = wire.encode_telemetry(wire.empty_telemetry(n))
    cut = data.draw(st.integers(0, len(good) - 1))
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(good[:cut])
    i = data.draw(st.integers(0, wire.TELEMETRY_HEADER_DTYPE.itemsize - 1))
    altered = bytearray(good)
    altered[i] ^= 0xFF
    with pytest.raises(wire.WireError):
        wire.decode_telemetry(bytes(altered))


def test_telemetry_from_another_layout_is_refused_by_name():
    header = np.array([(b"SFTM", wire.TELEMETRY_SCHEMA ^ 1, 1)], wire.TELEMETRY_HEADER_DTYPE).tobytes()
    with pytest.raises(wire.WireError, match="different versions"):
        wire.decode_telemetry(header + wire.empty_telemetry(1).tobytes())


def test_telemetry_batches_are_bounded():
    with pytest.raises(ValueError, match="1..512"):
        wire.encode_telemetry(wire.empty_telemetry(wire.MAX_TELEMETRY_RECORDS + 1))
    with pytest.raises(ValueError, match="1..512"):
        wire.encode_telemetry(wire.empty_telemetry(0))


@FAST
@given(st.sets(st.integers(0, 500), min_size=1), st.lists(st.integers(0, 500), max_size=10))
def test_lost_and_duplicate_records_are_counted(received, repeats):
    seq = np.array(sorted(received) + [r for r in repeats if r in received], np.uint64)
    lost, dup = wire.count_lost(np.random.default_rng(0).permutation(seq))
    assert lost == max(received) - min(received) + 1 - len(received)
    assert dup == len(seq) - len(received)


# ---------------------------------------------------------------------------------------------------- configuration


def _json(config, key):
    return json.loads(config.get_json(key))


def test_config_is_peer_without_multicast_and_listens_nowhere_by_default():
    c = wire.zenoh_config(connect=["tcp/127.0.0.1:7447"])
    assert _json(c, "mode") == "peer" and _json(c, "scouting/multicast/enabled") is False
    assert _json(c, "connect/endpoints") == ["tcp/127.0.0.1:7447"] and _json(c, "listen/endpoints") == []


def test_roles_have_loopback_defaults():
    import argparse

    parser = argparse.ArgumentParser()
    wire.add_zenoh_arguments(parser)
    args = parser.parse_args([])
    assert _json(wire.config_from_args(args, "author"), "connect/endpoints") == [wire.DEFAULT_ENDPOINT]
    assert _json(wire.config_from_args(args, "rig"), "listen/endpoints") == [wire.DEFAULT_ENDPOINT]
    args = parser.parse_args(["--listen", "tcp/0.0.0.0:7500", "--prefix", "lab"])
    assert _json(wire.config_from_args(args, "rig"), "listen/endpoints") == ["tcp/0.0.0.0:7500"]
    assert args.prefix == "lab"


def test_a_rig_session_maps_no_shared_memory_of_its_peers(tmp_path):
    # a rig keeps every peer's shared-memory segment mapped after the peer leaves (eclipse-zenoh 1.10): it turns
    # the transport off, even against a file that turns it on; an author keeps Zenoh's default
    import argparse

    parser = argparse.ArgumentParser()
    wire.add_zenoh_arguments(parser)
    (tmp_path / "shm.json5").write_text("{transport: {shared_memory: {enabled: true}}}")
    for argv in ([], ["--zenoh-config", str(tmp_path / "shm.json5")]):
        args = parser.parse_args(argv)
        assert _json(wire.config_from_args(args, "rig"), "transport/shared_memory/enabled") is False, argv
        assert _json(wire.config_from_args(args, "author"), "transport/shared_memory/enabled") is True, argv


def test_config_file_paths_are_relative_to_the_file(tmp_path):
    (tmp_path / "users.txt").write_text("author:pw\n")
    f = tmp_path / "rig.json5"
    f.write_text(
        '{ mode: "client", listen: { endpoints: ["tcp/127.0.0.1:0"] },'
        ' transport: { auth: { usrpwd: { dictionary_file: "users.txt" } } } }'
    )
    c = wire.zenoh_config(config_file=f)
    assert _json(c, "transport/auth/usrpwd/dictionary_file") == str(tmp_path / "users.txt")
    assert _json(c, "mode") == "client" and _json(c, "listen/endpoints") == ["tcp/127.0.0.1:0"]
    assert _json(c, "scouting/multicast/enabled") is False


def test_shipped_example_configs_load():
    for f in sorted(wire_config_dir().glob("*.json5")):
        wire.zenoh_config(config_file=f)


def wire_config_dir():
    from pathlib import Path

    return Path(__file__).resolve().parents[1] / "runtime" / "config"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('{ mode: "peer", bogus: 1 }', "unknown field `bogus`"),
        ('{ mode: "peer", ', "line 1"),
        ('{ mode: "pear" }', "unknown variant `pear`"),
    ],
)
def test_bad_config_file_is_one_line_user_error(tmp_path, text, message):
    f = tmp_path / "z.json5"
    f.write_text(text)
    with pytest.raises(UserError, match=message) as e:
        wire.zenoh_config(config_file=f)
    assert "\n" not in str(e.value) and ".rs:" not in str(e.value)


def test_missing_config_file_is_user_error(tmp_path):
    with pytest.raises(UserError, match="no such file"):
        wire.zenoh_config(config_file=tmp_path / "nope.json5")


@pytest.mark.parametrize(
    ("endpoint", "message"),
    [
        ("garbage", "protocol"),
        ("foo/bar", "protocol 'foo'"),
        ("tcp/127.0.0.1:99999", "port '99999'"),
        ("tcp/127.0.0.1", "port"),
        ("tcp/999.1.1.1:7447", "host '999.1.1.1'"),
        ("tcp/:7447", "host ''"),
        ("tcp/127.0.0.1:0", "port '0' is not 1-65535"),
    ],
)
def test_bad_endpoint_is_one_line_user_error(endpoint, message):
    with pytest.raises(UserError, match=message) as e:
        wire.zenoh_config(connect=[endpoint])
    assert "\n" not in str(e.value) and str(e.value).startswith("--connect")


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/192.168.1.20:7447",
        "tcp/[::1]:7447",
        "tls/rig-3.lab:7447",
        "udp/10.0.0.1:7447",
        "tcp/localhost:7447#iface=eth0",
    ],
)
def test_good_endpoints_pass(endpoint):
    assert _json(wire.zenoh_config(connect=[endpoint]), "connect/endpoints") == [endpoint]


def test_listening_on_a_busy_port_is_user_error():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        config = wire.zenoh_config(listen=[f"tcp/127.0.0.1:{port}"])
        with pytest.raises(UserError, match="cannot open a Zenoh session") as e:
            wire.open_session(config)
    assert "\n" not in str(e.value)


# ---------------------------------------------------------------------------------------------------- files


def _hostile_files(tmp_path, suffix: str) -> list[tuple[object, str]]:
    import os

    fifo = tmp_path / f"fifo{suffix}"
    os.mkfifo(fifo)
    zero = tmp_path / f"zero{suffix}"
    zero.symlink_to("/dev/zero")
    sparse = tmp_path / f"sparse{suffix}"
    with open(sparse, "wb") as f:
        f.truncate(2 * 1024**3)  # 2 GiB without blocks on disk: refused by its size, nothing read
    return [
        (fifo, "a FIFO, not a regular file"),
        (zero, "a character device, not a regular file"),
        (sparse, "2147483648 bytes is larger than the limit of"),
        (tmp_path / f"none{suffix}", "no such file"),
    ]


def test_profile_files_are_regular_files_read_with_a_cap(tmp_path):
    for path, message in _hostile_files(tmp_path, ".json"):
        with pytest.raises(ProfileError) as e:
            profiles.resolve_profile(str(path))
        assert str(e.value).startswith(f"{path}: {message}")
    (tmp_path / "dir.json").mkdir()
    with pytest.raises(ProfileError, match="a directory, not a regular file"):
        profiles.load_profile(tmp_path / "dir.json")


def test_trace_files_are_regular_files_read_with_a_cap(tmp_path):
    from author.traces import read_csv_trace, read_mdf_trace
    from physics.errors import TraceError

    for path, message in _hostile_files(tmp_path, ".csv"):
        with pytest.raises(TraceError, match=message):
            read_csv_trace(path)
    (tmp_path / "mdf").mkdir()
    for path, message in _hostile_files(tmp_path / "mdf", ".mf4"):
        with pytest.raises(TraceError, match=message):
            read_mdf_trace(path, {"knob_position_m": "x"})


@settings(FAST, max_examples=50)
@given(
    st.binary(max_size=300)
    | st.integers(0, 10**600).map(lambda n: f'{{"limits": {{"limits.max_force": {n}}}}}'.encode())
)
def test_printable_escapes_every_control_character(raw):
    text = raw.decode("utf-8", errors="replace") if isinstance(raw, bytes) else raw
    out = wire.printable("\x1b[31m" + text + "\x07", 10_000)
    assert out.isprintable() and out.startswith("\\x1b[31m"), repr(out)
