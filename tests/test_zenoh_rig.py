"""Rig node and author client over REAL Zenoh sessions on 127.0.0.1 (free ports), with an in-memory backend.

The backend below holds profiles in memory and makes telemetry records at 1 kHz of wall-clock time; the
loop-process backend of the runtime plugs into the same `RigBackend` protocol.
"""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hostile_payloads import (
    HOSTILE,
    PARAMS_PAYLOADS,
    PROFILE_PAYLOADS,
    query_raw,
)
from hypothesis import given, settings

import profiles
from author import cli
from author.rig_client import RigClient, check_updates
from author.setargs import parse_assignments
from physics.errors import ProfileError, UserError
from profiles import Profile, wire
from runtime.zenoh_rig import RigNode

ROOT = Path(__file__).resolve().parents[1]
CONFIG_DIR = ROOT / "runtime" / "config"
RIG = "rig-a"


class MemoryBackend:
    """A `RigBackend` that keeps profiles in memory and makes one telemetry record per ms of wall time."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.estopped = threading.Event()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.active: Profile | None = None
            self.loaded: list[str] = []
            self.state = "RUNNING"
            self.faults: list[str] = []
            self.estopped.clear()
            self._t0 = time.monotonic()
            self._next = 0
            self._gap: tuple[int, int] = (0, 0)

    def lose(self, first_seq: int, count: int) -> None:
        """Leave the records first_seq .. first_seq + count - 1 out (a loss the recorder must count)."""
        with self._lock:
            self._gap = (first_seq, first_seq + count)

    @property
    def next_seq(self) -> int:
        with self._lock:
            return self._next

    def load_profile(self, profile: Profile) -> None:
        if profile.id == "refuse-me":
            raise UserError("this rig has not compiled that kind (restart the rig to add it)")
        with self._lock:
            self.active = profile
            self.loaded.append(profile.content_hash)

    def set_params(self, updates: dict[str, object]) -> Profile:
        with self._lock:
            if self.active is None:
                raise UserError("no active profile to change")
            self.active = self.active.with_values(updates, where="params")
            return self.active

    def active_profile(self) -> Profile | None:
        with self._lock:
            return self.active

    def status(self) -> dict:
        with self._lock:
            active = None if self.active is None else wire.ActiveProfile.of(self.active).to_dict()
            return {"state": self.state, "active": active, "faults": list(self.faults), "loop": {"ticks": self._next}}

    def read_telemetry(self) -> np.ndarray:
        with self._lock:
            end = int((time.monotonic() - self._t0) * 1000.0)
            seq = np.arange(self._next, max(end, self._next), dtype=np.uint64)
            self._next = max(end, self._next)
            seq = seq[(seq < self._gap[0]) | (seq >= self._gap[1])]
        rec = wire.empty_telemetry(len(seq))
        rec["seq"] = seq
        rec["time_s"] = seq * 1e-3
        rec["x_m"] = 0.03 * np.sin(rec["time_s"])
        rec["state"] = wire.RIG_STATES.index("RUNNING")
        return rec

    def estop(self, reason: str) -> None:
        with self._lock:
            self.state = "FAULT"
            self.faults.append(reason)
        self.estopped.set()


# ---------------------------------------------------------------------------------------------------- fixtures


def free_endpoint(proto: str = "tcp") -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"{proto}/127.0.0.1:{s.getsockname()[1]}"


def wait_online(client: RigClient, rig: str, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while rig not in client.online(rig, 0.5):
        assert time.monotonic() < deadline, f"rig {rig} did not come online within {timeout_s} s"


@pytest.fixture(scope="session")
def endpoint() -> str:
    return free_endpoint()


@pytest.fixture(scope="session")
def backend() -> MemoryBackend:
    return MemoryBackend()


@pytest.fixture(scope="session")
def node(endpoint, backend):
    session = wire.open_session(wire.zenoh_config(listen=[endpoint], max_message_bytes=wire.MAX_RIG_MESSAGE_BYTES))
    # A long status period: a late joiner that gets the status at once gets it from the publisher's cache.
    with RigNode(session, RIG, backend, status_period_s=30.0) as n:
        yield n
    session.close()


@pytest.fixture(scope="session")
def client(endpoint, node):
    with RigClient.open(wire.zenoh_config(connect=[endpoint])) as c:
        wait_online(c, RIG)
        yield c


@pytest.fixture
def rig(backend, client, node) -> MemoryBackend:
    """The rig's backend, reset, with its reset state published."""
    backend.reset()
    node.status_changed()
    client.wait_status([RIG], lambda s: s.active is None and s.state == "RUNNING", 2.0)
    return backend


def make_profile(**limits: float) -> Profile:
    d = {"schema_version": 1, "id": "test-a", "name": "Test A", "kind": "physical"}
    d["limits"] = {f"limits.{k}": v for k, v in limits.items()}
    return profiles.parse_profile(d)


# ---------------------------------------------------------------------------------------------------- profile


def test_valid_push_is_acknowledged_with_its_hash_and_shows_in_status(client, rig):
    p = make_profile(max_force=200.0)
    result = client.push(p, RIG)
    assert result.exit_code == 0 and result.silent == ()
    (ack,) = result.replies
    assert ack.ok and (ack.rig, ack.op, ack.hash, ack.kind, ack.name) == (
        RIG,
        "profile",
        p.content_hash,
        "physical",
        "Test A",
    )
    assert rig.active_profile().content_hash == p.content_hash
    status = client.wait_status([RIG], lambda s: s.active is not None, 1.0)[RIG]
    assert status.active.hash == p.content_hash and status.state == "RUNNING"


def test_push_to_every_rig_answers_for_each(client, rig, node, endpoint):
    second = MemoryBackend()
    with RigNode(node._session, "rig-b", second):
        wait_online(client, "rig-b")
        result = client.push(make_profile(), "*")
    assert [r.rig for r in result.replies] == [RIG, "rig-b"] and result.exit_code == 0
    assert second.active_profile().content_hash == rig.active_profile().content_hash


def test_invalid_push_names_the_field_and_the_rig_keeps_its_profile(client, rig):
    good = make_profile()
    client.push(good, RIG)
    bad = good.to_dict()
    bad["limits"]["limits.max_force"] = 5000.0
    (rejection,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(bad).encode())
    assert not rejection.ok and rejection.field == "limits.max_force"
    assert rejection.reason == "limits.max_force: value 5000 N is outside [1, 1000]"
    assert rig.active_profile().content_hash == good.content_hash and rig.loaded == [good.content_hash]


def test_refusal_by_the_rig_gives_its_reason(client, rig):
    result = client.push(make_profile().renamed("refuse-me"), RIG)
    assert result.exit_code == 3 and result.replies[0].field is None
    assert "has not compiled that kind" in result.replies[0].reason and rig.active_profile() is None


def test_push_to_an_absent_rig_reports_no_answer(client, rig):
    result = client.push(make_profile(), "nobody", timeout_s=0.3)
    assert result.replies == () and result.silent == ("nobody",) and result.exit_code == 4


# ---------------------------------------------------------------------------------------------------- params


def test_live_params_change_the_active_profile(client, rig):
    client.push(make_profile(), RIG)
    result = client.set_params(RIG, {"limits.max_force": 120.0, "sync.tip_shape": "rounded"})
    expected = make_profile().with_values({"limits.max_force": 120.0, "sync.tip_shape": "rounded"})
    assert result.exit_code == 0 and result.replies[0].hash == expected.content_hash
    assert rig.active_profile().content_hash == expected.content_hash
    status = client.wait_status([RIG], lambda s: s.active is not None and s.active.hash == expected.content_hash, 1.0)
    assert RIG in status


def test_bad_live_params_are_rejected_by_field_and_change_nothing(client, rig):
    client.push(make_profile(), RIG)
    before = rig.active_profile().content_hash
    (rej,) = query_raw(client._session, wire.Keys(RIG).params, b'{"limits.max_force": -3}')
    assert rej.field == "limits.max_force" and "outside [1, 1000]" in rej.reason
    (rej,) = query_raw(client._session, wire.Keys(RIG).params, b'{"linkage.ratoi": 3}')
    assert rej.field == "params linkage.ratoi" and "did you mean linkage.ratio" in rej.reason
    assert rig.active_profile().content_hash == before


def test_params_without_an_active_profile_are_refused(client, rig):
    result = client.set_params(RIG, {"limits.max_force": 100.0})
    assert result.exit_code == 3 and result.replies[0].reason == "no active profile to change"


def test_params_are_checked_locally_before_sending():
    check_updates({"limits.max_force": 100.0, "operating.shift": "2-3", "engaged_gear": "3", "gate.layout": "5+R"})
    with pytest.raises(ProfileError) as e:
        check_updates({"limits.max_force": 5000.0, "linkage.ratoi": 1.0, "shift": "2-N", "engaged_gear": "9"})
    fields = [p.field for p in e.value.problems]
    assert fields == ["limits.max_force", "linkage.ratoi", "operating.shift", "engaged_gear"]
    assert "did you mean linkage.ratio" in str(e.value)
    assert parse_assignments(["a=1", "b=[1, 2]", "c=rounded", "d=2-3", "e=NaN"]) == {
        "a": 1,
        "b": [1, 2],
        "c": "rounded",
        "d": "2-3",
        "e": "NaN",
    }
    with pytest.raises(UserError, match="NAME=VALUE"):
        parse_assignments(["max_force"])


# ---------------------------------------------------------------------------------------------------- status


def test_late_joiner_gets_the_last_status_from_the_cache(endpoint, client, node, rig):
    p = make_profile(max_force=180.0)
    client.push(p, RIG)
    client.wait_status([RIG], lambda s: s.active is not None and s.active.hash == p.content_hash, 1.0)
    published = node.counters.status_published
    with RigClient.open(wire.zenoh_config(connect=[endpoint])) as late:
        t0 = time.monotonic()
        (info,) = late.rigs(timeout_s=1.0)
        took = time.monotonic() - t0
    assert info.rig == RIG and info.status.active.hash == p.content_hash
    assert info.status.seq == published - 1  # the cached sample, not a new publication (period is 30 s)
    assert took < 0.5


def test_status_is_published_on_change_and_counts(client, rig, node):
    before = node.counters.status_published
    client.push(make_profile(max_force=190.0), RIG)
    got = client.wait_status([RIG], lambda s: s.active is not None and s.active.hash == rig.active.content_hash, 1.0)
    assert got[RIG].node["accepted"] >= 1 and node.counters.status_published > before


# ---------------------------------------------------------------------------------------------------- e-stop


def test_estop_reaches_the_backend_and_the_rig_reports_fault(client, rig):
    confirmed = client.estop(RIG, "hand slipped", timeout_s=1.0)
    assert rig.estopped.is_set() and rig.faults == ["estop over Zenoh: hand slipped"]
    assert confirmed[RIG].state == "FAULT" and confirmed[RIG].faults == ("estop over Zenoh: hand slipped",)


def test_any_sample_on_the_estop_key_stops(client, rig):
    client._session.put(wire.Keys(RIG).estop, b"\x00garbage")
    assert rig.estopped.wait(1.0)
    assert rig.faults[0].startswith("estop over Zenoh (unreadable reason")


# ---------------------------------------------------------------------------------------------------- presence


def test_closed_rig_node_disappears_from_rigs_within_1_s(client, node):
    extra = RigNode(node._session, "rig-tmp", MemoryBackend()).start()
    wait_online(client, "rig-tmp")
    assert "rig-tmp" in [r.rig for r in client.rigs(1.0)]
    t0 = time.monotonic()
    extra.close()
    while "rig-tmp" in client.online("*", 1.0):
        assert time.monotonic() - t0 < 1.0, "closed rig still listed after 1 s"
    assert [r.rig for r in client.rigs(1.0)] == [RIG]


CHILD = """
import sys
from profiles import UserError, wire
from runtime.zenoh_rig import RigNode

class Idle:
    def load_profile(self, profile): pass
    def set_params(self, updates): raise UserError("no active profile to change")
    def active_profile(self): return None
    def status(self): return {"state": "RUNNING", "active": None, "faults": [], "loop": {}}
    def read_telemetry(self): return wire.empty_telemetry(0)
    def estop(self, reason): pass

session = wire.open_session(wire.zenoh_config(listen=[sys.argv[1]]))
with RigNode(session, "rig-proc", Idle(), warm_validator=False):
    print("ready", flush=True)
    sys.stdin.read()
"""


def test_killed_rig_process_disappears_from_rigs_within_1_s():
    ep = free_endpoint()
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, ep], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline().strip() == "ready"
        with RigClient.open(wire.zenoh_config(connect=[ep])) as c:
            wait_online(c, "rig-proc")
            assert [r.rig for r in c.rigs(1.0)] == ["rig-proc"]
            t0 = time.monotonic()
            proc.kill()
            proc.wait(timeout=5)
            while c.online("*", 1.0):
                assert time.monotonic() - t0 < 1.0, "killed rig still listed after 1 s"
    finally:
        proc.kill()
        proc.wait(timeout=5)


# ---------------------------------------------------------------------------------------------------- telemetry


@pytest.mark.parametrize("suffix", [".csv", ".mf4"])
def test_record_1khz_telemetry_without_loss(client, rig, tmp_path, suffix):
    out = tmp_path / f"t{suffix}"
    summary = client.record(RIG, 0.4, out)
    assert summary.lost == 0 and summary.duplicates == 0 and summary.bad_batches == 0
    assert 200 <= summary.records <= 450 and summary.last_seq - summary.first_seq + 1 == summary.records
    if suffix == ".csv":
        data = np.genfromtxt(out, delimiter=",", names=True)
        assert data.dtype.names == wire.TELEMETRY_DTYPE.names and len(data) == summary.records
        assert np.all(np.diff(data["seq"]) == 1)
    else:
        from asammdf import MDF

        with MDF(out) as mdf:
            x = mdf.get("x_m")
            assert x.unit == "m" and len(x.samples) == summary.records
            assert np.allclose(x.timestamps, np.arange(summary.first_seq, summary.last_seq + 1) * 1e-3)
            assert mdf.get("force_x_N").unit == "N"


def test_record_counts_lost_records_from_the_sequence_numbers(client, rig, tmp_path):
    rig.lose(rig.next_seq + 200, 7)
    summary = client.record(RIG, 0.6, tmp_path / "t.csv")
    assert summary.lost == 7 and summary.records == summary.last_seq - summary.first_seq + 1 - 7


def test_record_needs_an_online_rig_and_a_known_suffix(client, tmp_path):
    with pytest.raises(UserError, match="must end in .mf4 or .csv"):
        client.record(RIG, 0.1, tmp_path / "t.txt")
    with pytest.raises(UserError, match="not online") as e:
        client.record("nobody", 0.1, tmp_path / "t.csv", timeout_s=0.2)
    assert e.value.exit_code == 4


# ---------------------------------------------------------------------------------------------------- hostile input


def test_hostile_profile_payloads_each_get_an_error_and_the_rig_keeps_working(client, backend, node):
    backend.reset()
    good = make_profile()
    assert client.push(good, RIG).exit_code == 0
    rejected_before = node.counters.rejected
    count = [0]

    @settings(HOSTILE, max_examples=750)
    @given(PROFILE_PAYLOADS)
    def hostile(case):
        payload, field = case
        replies = query_raw(client._session, wire.Keys(RIG).profile, payload, timeout_s=5.0)
        assert len(replies) == 1 and replies[0] != "timeout" and not replies[0].ok, (payload[:200], replies)
        if field is not None:
            assert field in replies[0].field, (field, replies[0])
        count[0] += 1

    hostile()
    assert count[0] >= 700, f"only {count[0]} examples ran"
    assert node.counters.rejected - rejected_before >= count[0]
    assert backend.active_profile().content_hash == good.content_hash
    assert client.push(make_profile(max_force=99.0), RIG).exit_code == 0


def test_hostile_params_payloads_each_get_an_error_and_the_rig_keeps_working(client, backend, node):
    backend.reset()
    good = make_profile()
    assert client.push(good, RIG).exit_code == 0
    count = [0]

    @settings(HOSTILE, max_examples=350)
    @given(PARAMS_PAYLOADS)
    def hostile(case):
        payload, field = case
        replies = query_raw(client._session, wire.Keys(RIG).params, payload, timeout_s=5.0)
        assert len(replies) == 1 and replies[0] != "timeout" and not replies[0].ok, (payload[:200], replies)
        if field is not None:
            assert replies[0].field == field, replies[0]
        count[0] += 1

    hostile()
    assert count[0] >= 300, f"only {count[0]} examples ran"
    assert backend.active_profile().content_hash == good.content_hash
    assert client.set_params(RIG, {"limits.max_force": 99.0}).exit_code == 0


# ---------------------------------------------------------------------------------------------------- CLI


@pytest.fixture
def run_cli(monkeypatch, capsys, endpoint):
    commands = {name: f"author.commands.{name}" for name in ("push", "rigs", "set", "record", "estop")}
    monkeypatch.setattr(cli, "COMMANDS", commands)

    def run(*argv: str) -> tuple[int, str, str]:
        code = cli.main([*argv, "--connect", endpoint])
        out, err = capsys.readouterr()
        return code, out, err

    return run


def test_cli_push_exit_codes(run_cli, rig, tmp_path):
    good = tmp_path / "good.json"
    good.write_text(make_profile().to_json())
    code, out, _ = run_cli("push", str(good), "--rig", "*")
    assert code == 0 and out.startswith(f'{RIG}: accepted profile test-a (physical, "Test A") hash ')
    bad = tmp_path / "bad.json"
    bad.write_text(make_profile().to_json().replace('"limits.max_force": 250.0', '"limits.max_force": 5000.0'))
    code, out, err = run_cli("push", str(bad), "--rig", RIG)
    assert code == 2 and out == "" and err == "error: limits.max_force: value 5000 N is outside [1, 1000]\n"
    bad.write_text(make_profile().renamed("refuse-me").to_json())
    code, out, _ = run_cli("push", str(bad), "--rig", RIG)
    assert code == 3 and out.startswith(f"{RIG}: rejected: this rig has not compiled")
    code, out, _ = run_cli("push", str(good), "--rig", "nobody", "--timeout", "0.3")
    assert code == 4 and out == "nobody: no answer within 0.3 s\n"


def test_cli_rigs_set_estop(run_cli, rig):
    code, out, _ = run_cli("rigs")
    assert code == 0 and out.splitlines()[0].split() == ["RIG", "STATE", "PROFILE", "KIND", "HASH", "FAULTS"]
    assert out.splitlines()[1].split()[:3] == [RIG, "RUNNING", "-"]
    code, out, err = run_cli("set", "--rig", RIG, "limits.max_force=150")
    assert code == 3 and "no active profile" in out
    rig.load_profile(make_profile())
    code, out, _ = run_cli("set", "--rig", RIG, "limits.max_force=150", "sync.tip_shape=flat")
    assert code == 0 and out.startswith(f"{RIG}: accepted parameters of test-a")
    code, out, err = run_cli("set", "--rig", RIG, "limits.max_force=5000")
    assert code == 2 and err.startswith("error: limits.max_force: value 5000 N is outside")
    code, out, _ = run_cli("rigs", "--json")
    (listed,) = json.loads(out)
    assert listed["rig"] == RIG and listed["status"]["active"]["hash"] == rig.active_profile().content_hash
    code, out, _ = run_cli("estop", "--rig", RIG, "--reason", "demo over")
    assert code == 0 and out == f"{RIG}: FAULT (estop over Zenoh: demo over)\n"
    code, out, _ = run_cli("estop", "--rig", "nobody", "--timeout", "0.2")
    assert code == 4 and "no rig nobody is online" in out


def test_cli_record(run_cli, rig, tmp_path):
    code, out, _ = run_cli("record", "--rig", RIG, "--seconds", "0.2", "--out", str(tmp_path / "r.csv"))
    assert code == 0 and out.startswith("recorded ") and out.rstrip().endswith("lost 0")
    code, _, err = run_cli("record", "--rig", RIG, "--seconds", "0.2", "--out", str(tmp_path / "r.txt"))
    assert code == 2 and "must end in .mf4 or .csv" in err


def test_record_holds_the_seconds_asked_of_rig_time(run_cli, rig, tmp_path):
    code, _, _ = run_cli("record", "--rig", RIG, "--seconds", "0.5", "--out", str(tmp_path / "w.csv"))
    assert code == 0
    t = np.loadtxt(tmp_path / "w.csv", delimiter=",", skiprows=1)[:, 1]  # time_s
    assert t[-1] - t[0] == pytest.approx(0.5, abs=2e-3)


def test_cli_bad_endpoint_is_one_line(monkeypatch, capsys):
    monkeypatch.setattr(cli, "COMMANDS", {"rigs": "author.commands.rigs"})
    assert cli.main(["rigs", "--connect", "tcp/127.0.0.1:99999"]) == 2
    assert capsys.readouterr().err == (
        "error: --connect 'tcp/127.0.0.1:99999': not an endpoint like "
        "tcp/192.168.1.20:7447 (port '99999' is not 1-65535)\n"
    )


# ---------------------------------------------------------------------------------------------------- security


def _author_config(endpoint: str, file: Path, **usrpwd: str) -> zenoh.Config:
    config = wire.zenoh_config(connect=[endpoint], config_file=file)
    if usrpwd:
        config.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    return config


@pytest.fixture(scope="module")
def secured_rigs():
    """Two rigs from the shipped example files: user/password only, and user/password with access control."""
    rigs = {}
    sessions = []
    for name, file in (("rig-pw", "zenoh-userpass-rig.json5"), ("rig-acl", "zenoh-acl-rig.json5")):
        ep = free_endpoint()
        session = wire.open_session(wire.zenoh_config(listen=[ep], config_file=CONFIG_DIR / file))
        sessions.append(session)
        backend = MemoryBackend()
        rigs[name] = (ep, backend, RigNode(session, name, backend).start())
    yield rigs
    for _, _, n in rigs.values():
        n.close()
    for s in sessions:
        s.close()


def test_userpass_author_pushes_and_wrong_password_cannot(secured_rigs):
    ep, backend, _ = secured_rigs["rig-pw"]
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-author.json5")) as c:
        wait_online(c, "rig-pw")
        assert c.push(make_profile(), "rig-pw").exit_code == 0
    assert backend.active_profile() is not None
    backend.reset()
    wrong = _author_config(ep, CONFIG_DIR / "zenoh-userpass-author.json5", user="author", password="guess")
    with RigClient.open(wrong) as c:
        result = c.push(make_profile(), "rig-pw", timeout_s=0.3)
        assert result.exit_code == 4 and c.online() == [] and "refused the credentials" in c.unreachable_hint()
    with RigClient.open(wire.zenoh_config(connect=[ep])) as c:  # no credentials at all
        assert c.push(make_profile(), "rig-pw", timeout_s=0.3).exit_code == 4
    assert backend.active_profile() is None


def test_access_control_lets_only_the_author_push(secured_rigs):
    ep, backend, _ = secured_rigs["rig-acl"]
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-viewer.json5")) as viewer:
        wait_online(viewer, "rig-acl")
        (info,) = viewer.rigs(1.0)
        assert info.status is not None and info.status.state == "RUNNING"
        result = viewer.push(make_profile(), "rig-acl", timeout_s=0.3)
        assert result.replies == () and result.silent == ("rig-acl",)
        assert backend.active_profile() is None
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-author.json5")) as author:
        wait_online(author, "rig-acl")
        assert author.push(make_profile(), "rig-acl").exit_code == 0
        assert author.set_params("rig-acl", {"limits.max_force": 100.0}).exit_code == 0
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-viewer.json5")) as viewer:
        assert viewer.estop("rig-acl")["rig-acl"].state == "FAULT"  # anyone on the lab network may stop a rig


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl is needed to make test certificates")
def test_tls_with_client_certificates_and_access_control(tmp_path):
    for f in ("zenoh-tls-rig.json5", "zenoh-tls-author.json5"):
        shutil.copy(CONFIG_DIR / f, tmp_path / f)
    subprocess.run(
        [
            "sh",
            str(CONFIG_DIR / "make-lab-certs.sh"),
            "--out",
            str(tmp_path / "certs"),
            "--user",
            "author",
            "--user",
            "guest",
        ],
        check=True,
        capture_output=True,
        timeout=60,
    )
    ep = free_endpoint("tls")
    session = wire.open_session(wire.zenoh_config(listen=[ep], config_file=tmp_path / "zenoh-tls-rig.json5"))
    backend = MemoryBackend()
    try:
        with RigNode(session, "rig-tls", backend):
            with RigClient.open(wire.zenoh_config(connect=[ep], config_file=tmp_path / "zenoh-tls-author.json5")) as c:
                wait_online(c, "rig-tls")
                assert c.push(make_profile(), "rig-tls").exit_code == 0
            guest = wire.zenoh_config(connect=[ep], config_file=tmp_path / "zenoh-tls-author.json5")
            guest.insert_json5("transport/link/tls/connect_certificate", json.dumps(str(tmp_path / "certs/guest.pem")))
            guest.insert_json5("transport/link/tls/connect_private_key", json.dumps(str(tmp_path / "certs/guest.key")))
            with RigClient.open(guest) as c:
                wait_online(c, "rig-tls")
                assert c.push(make_profile(max_force=99.0), "rig-tls", timeout_s=0.3).exit_code == 4
            no_cert = wire.zenoh_config(connect=[ep])
            no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(tmp_path / "certs/ca.pem")))
            with RigClient.open(no_cert) as c:
                assert c.online() == []
    finally:
        session.close()
    assert backend.loaded == [make_profile().content_hash]


# ---------------------------------------------------------------------------------------------------- stability


def unstable_profile() -> dict:
    """In range, valid as a file, but diverging: `shiftfeel validate` says so ("diverges after 187 ms")."""
    d = make_profile().to_dict()
    d["limits"]["limits.model_step"] = 0.001
    return d


def test_the_rig_runs_the_stability_check_before_it_renders(client, rig):
    good = make_profile()
    assert client.push(good, RIG).exit_code == 0
    # a step of its own compiles the check once (seconds on a cold cache): a generous timeout
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(unstable_profile()).encode(), 120.0)
    assert not rej.ok and rej.field == "limits.model_step" and "diverges after" in rej.reason
    (rej,) = query_raw(client._session, wire.Keys(RIG).params, b'{"limits.model_step": 0.001}', 120.0)
    assert not rej.ok and rej.field == "limits.model_step" and "diverges after" in rej.reason
    stiff = good.to_dict()
    stiff["limits"]["limits.max_stiffness"] = 1000.0
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(stiff).encode())
    assert "above limits.max_stiffness" in rej.reason
    assert rig.loaded == [good.content_hash] and rig.active_profile().content_hash == good.content_hash


def test_push_and_set_validate_stability_locally(run_cli, rig, tmp_path):
    path = tmp_path / "unstable.json"
    path.write_text(json.dumps(unstable_profile()))
    code, out, err = run_cli("push", str(path), "--rig", RIG)
    assert code == 2 and out == "" and err.startswith("error: limits.model_step: 0.001 s: the simulation")
    rig.load_profile(make_profile())
    code, out, err = run_cli("set", "--rig", RIG, "limits.model_step=0.001")
    assert code == 2 and out == "" and err.startswith(f"error: {RIG}: limits.model_step: 0.001 s: the simulation")
    assert rig.loaded == [make_profile().content_hash]


@pytest.mark.parametrize(
    ("payload", "field", "message"),
    [
        (b'{"schema_version": 1, "id": "a", "name": "A", "kind": []}', "kind", "[] is not one of"),
        (b'{"schema_version": 1, "id": "a", "name": "A", "kind": {}}', "kind", "{} is not one of"),
        (
            b'{"schema_version": 1, "id": "a", "name": "A", "kind": "physical", "limits": {"limits.max_force": 1'
            + b"0" * 400
            + b"}}",
            "limits.max_force",
            "expected a number",
        ),
    ],
)
def test_payloads_that_raised_get_a_reply_naming_the_field(client, rig, payload, field, message):
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, payload)
    assert not rej.ok and rej.field == field and message in rej.reason, rej


def test_the_did_you_mean_search_is_bounded(client, rig, monkeypatch):
    import difflib

    calls = [0]
    real = difflib.get_close_matches

    def counted(*args, **kwargs):
        calls[0] += 1
        return real(*args, **kwargs)

    monkeypatch.setattr(difflib, "get_close_matches", counted)
    near_misses = {f"linkage.ratio{i}": 1.0 for i in range(8000)}  # ~200 KB: a search per key cost 4.3 s
    d = {**make_profile().to_dict(), "parameters": near_misses}
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(d).encode())
    assert rej.field == "parameters" and "8000 unknown parameters, more than the" in rej.reason
    d["parameters"] = {f"linkage.ratio{i}": 1.0 for i in range(20)}
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(d).encode())
    assert "did you mean linkage.ratio" in rej.reason and "(and 19 more)" in rej.reason
    top = {**make_profile().to_dict(), **{f"x{i}": 1 for i in range(50)}}
    (rej,) = query_raw(client._session, wire.Keys(RIG).profile, json.dumps(top).encode())
    assert rej.field == "profile" and "50 unknown fields" in rej.reason
    assert calls[0] <= 3


def test_a_zenoh_timeout_is_no_answer_exit_4_even_with_a_replier_id(client, run_cli, node, rig):
    held: list = []
    s = node._session
    # Zenoh's own timeout is an error reply "Timeout" (zenoh/string); eclipse-zenoh 1.10 can give it a replier id.
    q1 = s.declare_queryable(wire.Keys("rig-slow").profile, held.append)
    q2 = s.declare_queryable(wire.Keys("rig-tmo").profile, lambda q: q.reply_err(b"Timeout"))
    try:
        result = client.push(make_profile(), "rig-slow", timeout_s=0.3)
        assert result.replies == () and result.silent == ("rig-slow",) and result.exit_code == 4
        result = client.push(make_profile(), "rig-tmo", timeout_s=0.3)
        assert result.replies == () and result.exit_code == 4
        code, out, _ = run_cli("push", "crisp-sport", "--rig", "rig-tmo", "--timeout", "0.3")
        assert code == 4 and out == "rig-tmo: no answer within 0.3 s\n"
    finally:
        q1.undeclare()
        q2.undeclare()
        held.clear()


def test_network_text_is_printed_with_control_characters_escaped(run_cli, rig, tmp_path):
    d = make_profile().to_dict()
    d["name"] = "evil\x1b[2J\x07name"
    path = tmp_path / "evil.json"
    path.write_text(json.dumps(d))
    code, out, _ = run_cli("push", str(path), "--rig", RIG)
    assert code == 0 and "\x1b" not in out and "\x07" not in out and "evil\\x1b[2J\\x07name" in out
    code, out, _ = run_cli("rigs")
    assert code == 0 and "\x1b" not in out and "evil\\x1b[2J\\x07name" in out
    code, out, _ = run_cli("estop", "--rig", RIG, "--reason", "bye\x1b]0;owned\x07")
    assert code == 0 and "\x1b" not in out and "bye\\x1b]0;owned\\x07" in out


def test_an_estop_flood_writes_a_counted_line_not_one_each(client, rig, node, caplog):
    import logging

    caplog.set_level(logging.WARNING, logger="runtime.zenoh_rig")
    before = node.counters.estops
    for _ in range(300):
        client._session.put(wire.Keys(RIG).estop, wire.encode_estop("flood"))
    deadline = time.monotonic() + 10.0
    while node.counters.estops < before + 300:
        assert time.monotonic() < deadline, f"{node.counters.estops - before} of 300 e-stops arrived"
        time.sleep(0.01)  # polling a counter, bounded above
    lines = [r for r in caplog.records if "estop over Zenoh: flood" in r.getMessage()]
    assert 1 <= len(lines) <= 3, len(lines)


def test_repeated_log_lines_are_counted():
    import logging

    from runtime.zenoh_rig import RepeatFilter

    now = [0.0]
    records: list[str] = []

    class Capture(logging.Handler):
        def emit(self, record):
            records.append(record.getMessage())

    logger = logging.getLogger("test-repeat-filter")
    logger.addHandler(Capture())
    logger.setLevel(logging.INFO)
    f = RepeatFilter(5.0, clock=lambda: now[0])
    for i in range(1000):
        now[0] = i * 0.01
        f(logger, logging.WARNING, "same")
    f(logger, logging.WARNING, "other")
    now[0] = 20.0
    f(logger, logging.WARNING, "same")
    assert records == ["same", "same (and 499 more like it in 5 s)", "other", "same (and 499 more like it in 5 s)"]


def test_a_reply_in_the_rigs_name_from_another_node_is_reported():
    # A peer that listens can answer in the rig's name (no authentication): its id differs from the token's.
    # Its own rig, client and spoof: the shared sessions never meet the spoof (a departed peer they once
    # connected to made their later queries hang past the timeout in eclipse-zenoh 1.10).
    ep = free_endpoint()
    rig_session = wire.open_session(wire.zenoh_config(listen=[ep]))
    spoof = wire.open_session(wire.zenoh_config(connect=[ep], listen=[free_endpoint()]))
    backend, keys = MemoryBackend(), wire.Keys("rig-s")
    forged = wire.Ack.of("rig-s", "profile", make_profile(max_force=1.0)).to_bytes()
    try:
        with (
            RigNode(rig_session, "rig-s", backend, warm_validator=False),
            RigClient.open(wire.zenoh_config(connect=[ep])) as client,
        ):
            wait_online(client, "rig-s")
            q = spoof.declare_queryable(keys.profile, lambda query: query.reply(keys.profile, forged))
            deadline = time.monotonic() + 5.0
            while len(query_raw(client._session, keys.profile, forged, 1.0)) < 2:  # the spoof's declaration
                assert time.monotonic() < deadline, "the spoofing queryable did not show"
            result = client.push(make_profile(), "rig-s")
            (warning,) = result.warnings
            assert f"came from Zenoh node {spoof.zid()}" in warning and "pretends to be it" in warning
            assert result.replies[0].hash == make_profile().content_hash  # the announcing node's answer wins
            q.undeclare()
            token = spoof.liveliness().declare_token(keys.alive_of(str(spoof.zid())))
            deadline = time.monotonic() + 5.0
            while len(client.announcers("rig-s", 0.5).get("rig-s", ())) < 2:
                assert time.monotonic() < deadline, "the second token did not show"
            (info,) = client.rigs(1.0)
            assert info.warnings and "announced by 2 Zenoh nodes" in info.warnings[0]
            token.undeclare()
    finally:
        spoof.close()
        rig_session.close()


def test_an_honest_rig_gives_no_warning(client, rig, node):
    assert client.push(make_profile(), RIG).warnings == ()
    (info,) = client.rigs(1.0)
    assert info.warnings == () and client.announcers(RIG)[RIG] == {str(node._session.zid())}


def test_a_rig_without_authentication_says_so():
    assert "without authentication" in wire.open_rig_warning(wire.zenoh_config(listen=[free_endpoint()]))
    for name in ("zenoh-userpass-rig.json5", "zenoh-acl-rig.json5", "zenoh-tls-rig.json5"):
        assert wire.open_rig_warning(wire.zenoh_config(config_file=CONFIG_DIR / name)) is None, name


def test_messages_over_the_rigs_limit_never_reach_its_callbacks(client, rig, node):
    keys = wire.Keys(RIG)
    before = (node.counters.estops, node.counters.rejected, node.counters.accepted)
    big = b"{" + b" " * (2 * wire.MAX_RIG_MESSAGE_BYTES) + b"}"
    client._session.put(keys.estop, big)
    assert set(query_raw(client._session, keys.profile, big, timeout_s=0.5)) <= {"timeout"}  # no rig answer
    # dropped on arrival: Zenoh ends the query, at times with "Timeout" carrying the rig's id (eclipse-zenoh 1.10)
    result = client._query("profile", RIG, big, 0.5)
    assert result.replies == () and result.silent == (RIG,) and result.exit_code == 4
    client._session.put(keys.estop, wire.encode_estop("small"))  # after the large one on the same session
    assert rig.estopped.wait(5.0) and rig.faults == ["estop over Zenoh: small"]
    assert (node.counters.estops, node.counters.rejected, node.counters.accepted) == (before[0] + 1, *before[1:])
