"""Hostile payloads and client sessions against the REAL rig: `shiftfeel rig --virtual` as a process of its own
(its supervisor with the Zenoh node, the 1 kHz loop process, the hub and the virtual actuator), over real Zenoh on
127.0.0.1 (a free port). Memory is the supervisor's, read from /proc/PID/status.

The rig runs on a machine shared with other real-time loops: a stall longer than the virtual rig's feedback
watchdog (or the virtual drive's command watchdog) latches FAULT on its own. Such a fault is the machine's, not
the payloads': the tests name it, clear it over Zenoh as a user would (`reset`) and go on; any other fault fails
them.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh
from hostile_payloads import ALL_PROFILE_PAYLOADS, ESTOP_PAYLOADS, HOSTILE, PARAMS_PAYLOADS, query_raw
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from test_zenoh_rig import free_endpoint

from author.rig_client import RigClient
from profiles import Profile, resolve_profile, wire

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
RIG = "hostile"
START_TIMEOUT_S = 300.0  # the rig's start: 12 s with a warm cache on a quiet machine, minutes on a loaded one
ANSWER_TIMEOUT_S = 10.0  # one query's answer on a loaded machine
STOP_TIMEOUT_S = 30.0
# faults of this machine's stalls (see the module docstring): the loop's feedback watchdog, the drive's command one
MACHINE_FAULTS = ("no valid feedback", "drive reports FAULT (COMMAND_TIMEOUT)")
# a failure is reported as drawn: shrinking it would cost queries and their timeouts against a live rig
LIVE = settings(HOSTILE, phases=[Phase.generate])
MAX_GROWTH_MB = 20.0
SESSIONS = 40
BIG = 10 * 1024 * 1024  # above the rig's message limit: Zenoh drops it on arrival
BELOW = wire.MAX_RIG_MESSAGE_BYTES - 64 * 1024  # delivered, then refused by its size before it is decoded


@dataclass
class RigProcess:
    proc: subprocess.Popen
    endpoint: str
    client: RigClient
    stderr: Path

    def rss_mb(self) -> dict[str, float]:
        """The supervisor's resident memory: VmRSS and its anonymous and shared parts, MB."""
        with open(f"/proc/{self.proc.pid}/status") as f:
            fields = dict(line.split(":", 1) for line in f)
        return {k: int(fields[k].split()[0]) / 1024.0 for k in ("VmRSS", "RssAnon", "RssShmem")}

    def log_tail(self) -> str:
        return "\n".join(self.stderr.read_text(errors="replace").splitlines()[-15:])

    def status(self, until=lambda s: True, timeout_s: float = ANSWER_TIMEOUT_S) -> wire.Status:
        got = self.client.wait_status([RIG], until, timeout_s)
        assert RIG in got, f"no status as asked within {timeout_s} s (rig alive: {self.proc.poll() is None})"
        return got[RIG]


def _connect_config(endpoint: str) -> zenoh.Config:
    config = wire.zenoh_config(connect=[endpoint])
    # the rig listens only once its loop runs: retry often (Zenoh's default backs off to 4 s between tries)
    config.insert_json5("connect/retry", json.dumps({"period_init_ms": 100, "period_max_ms": 500}))
    return config


# as `shiftfeel estop` sends them: a put that may be dropped under congestion (Zenoh's default) is lost on a
# loaded machine, and the test counts every e-stop
ESTOP_PUT = {"congestion_control": zenoh.CongestionControl.BLOCK, "priority": zenoh.Priority.REAL_TIME, "express": True}


@pytest.fixture(scope="module")
def rig(tmp_path_factory) -> Iterator[RigProcess]:
    """`shiftfeel rig --virtual` on a free port, RUNNING; SIGINT at the end, and its summary checked."""
    out_dir = tmp_path_factory.mktemp("hostile-rig")
    endpoint = free_endpoint()
    # --duration bounds a rig this test could not stop; the test ends it with SIGINT long before
    cmd = [sys.executable, "-m", "author.cli", "rig", "--virtual", "--json", "--duration", "1800"]
    cmd += ["--rig-id", RIG, "--listen", endpoint]
    with open(out_dir / "stdout", "wb") as out, open(out_dir / "stderr", "wb") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=out, stderr=err, stdin=subprocess.DEVNULL)
    client = RigClient.open(_connect_config(endpoint))
    rig = RigProcess(proc, endpoint, client, out_dir / "stderr")
    try:
        deadline = time.monotonic() + START_TIMEOUT_S
        while RIG not in client.wait_status([RIG], lambda s: s.state == "RUNNING", 2.0):
            assert proc.poll() is None, f"the rig exited with {proc.returncode}:\n{rig.log_tail()}"
            assert time.monotonic() < deadline, f"the rig was not RUNNING within {START_TIMEOUT_S} s"
        yield rig
    finally:
        client.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(STOP_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5.0)
            raise AssertionError(f"the rig did not stop within {STOP_TIMEOUT_S} s of SIGINT") from None
    summary = json.loads((out_dir / "stdout").read_text().strip().splitlines()[-1])
    assert proc.returncode == 3 and summary["faults"] >= 1, (proc.returncode, summary)  # the e-stops' FAULT


def machine_fault(texts) -> bool:
    """Whether a fault text is one of this machine's stalls (`MACHINE_FAULTS`)."""
    return any(m in text for text in texts for m in MACHINE_FAULTS)


def node_counters(rig: RigProcess) -> dict:
    return dict(rig.status().node)


def reset_and_push(rig: RigProcess, profile: Profile, timeout_s: float = 60.0) -> None:
    """Clear a latched FAULT over Zenoh (an e-stop's, or this machine's stall), then push `profile`: accepted,
    RUNNING with it active. A stall that faults the rig again between the two is cleared again."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert time.monotonic() < deadline, f"no accepted push within {timeout_s} s:\n{rig.log_tail()}"
        status = rig.status()
        if status.state == "FAULT":
            assert status.faults and status.faults[0].startswith(("estop over Zenoh", *MACHINE_FAULTS)), status.faults
            done = rig.client.reset(RIG, timeout_s=ANSWER_TIMEOUT_S)
            assert done.exit_code == 0 or "not in FAULT" in str(done.replies[0]), done.replies
        rig.status(lambda s: s.state == "RUNNING" or (s.state == "FAULT" and machine_fault(s.faults)))
        result = rig.client.push(profile, RIG, timeout_s=ANSWER_TIMEOUT_S)
        if result.exit_code == 0:
            break
        (reply,) = result.replies
        assert "in FAULT" in reply.reason and machine_fault([reply.reason]), reply  # a stall between reset and push
    (ack,) = result.replies
    assert ack.ok and ack.hash == profile.content_hash
    # the loop took it (the ack waits for that) and crossfades; the status shows it active, the rig rendering
    status = rig.status(lambda s: s.active is not None and s.active.hash == profile.content_hash)
    assert status.state == "RUNNING" or machine_fault(status.faults), status


def assert_rendering(rig: RigProcess, path: Path) -> None:
    """Telemetry flows from the loop: records of ticks in RUNNING."""
    summary = rig.client.record(RIG, 0.3, path)
    assert summary.records > 0, summary
    state = np.genfromtxt(path, delimiter=",", names=True)["state"]
    assert np.any(state == wire.RIG_STATES.index("RUNNING")), np.unique(state)


@pytest.mark.timeout(900)  # the module's rig starts in the first test's time: minutes on a loaded machine
def test_2000_hostile_payloads_and_estops_on_the_real_rig_each_get_an_answer_and_cost_no_memory(rig, tmp_path):
    keys = wire.Keys(RIG)
    session = rig.client._session
    before = node_counters(rig)
    counts = {"profile": 0, "params": 0}
    rss: list[dict[str, float]] = []

    @settings(LIVE, max_examples=2000)
    @given(st.one_of(ALL_PROFILE_PAYLOADS.map(lambda c: ("profile", c)), PARAMS_PAYLOADS.map(lambda c: ("params", c))))
    def hostile(case):
        op, (payload, field) = case
        replies = query_raw(session, getattr(keys, op), payload, timeout_s=ANSWER_TIMEOUT_S)
        # one answer; on a loaded machine Zenoh's own end of the query may come late, after the answer
        answers = [r for r in replies if r != "timeout"]
        assert len(answers) == 1 and not answers[0].ok, (op, payload[:200], replies)
        if field is not None:
            assert field in (answers[0].field or ""), (field, answers[0])
        counts[op] += 1
        if sum(counts.values()) in (300, 1990):  # after the first allocations, and at the end
            rss.append(rig.rss_mb())

    hostile()
    assert sum(counts.values()) >= 2000 and min(counts.values()) >= 300, counts
    assert len(rss) == 2 and rss[1]["VmRSS"] - rss[0]["VmRSS"] <= MAX_GROWTH_MB, f"supervisor memory {rss}"

    # e-stops latch FAULT on a real rig: their own phase, oversized and malformed reasons among them
    estops: list[bytes] = []

    @settings(LIVE, max_examples=300)
    @given(ESTOP_PAYLOADS)
    def estop(payload):
        session.put(keys.estop, payload, **ESTOP_PUT)
        estops.append(payload)

    estop()
    for reason in ("bell\x07esc\x1b[2Jend", "x" * (wire.MAX_ESTOP_BYTES + 1)):
        session.put(keys.estop, wire.encode_estop(reason), **ESTOP_PUT)
        estops.append(reason.encode())
    arrived = before["estops"] + len(estops)  # every one: all are within the rig's message limit
    status = rig.status(lambda s: s.node["estops"] >= arrived, 120.0)  # a starved supervisor counts them late
    assert status.state == "FAULT" and status.faults[0].startswith(("estop over Zenoh", *MACHINE_FAULTS)), status
    assert status.node["internal_errors"] == before["internal_errors"] == 0, status.node
    assert status.node["rejected"] - before["rejected"] >= sum(counts.values()), status.node

    reset_and_push(rig, resolve_profile("fwd-midsize").with_values({"limits.max_force": 150.0}))
    assert_rendering(rig, tmp_path / "after.csv")


@pytest.mark.timeout(900)  # the module's rig starts in the first test's time: minutes on a loaded machine
def test_40_client_sessions_with_large_payloads_leave_no_memory_in_the_rig(rig, tmp_path):
    keys = wire.Keys(RIG)
    big, below = b"x" * BIG, b"{" + b" " * BELOW + b"}"
    rss: dict[int, dict[str, float]] = {}
    for i in range(1, SESSIONS + 1):
        with zenoh.open(wire.zenoh_config(connect=[rig.endpoint])) as session:
            deadline = time.monotonic() + ANSWER_TIMEOUT_S
            while not list(session.liveliness().get(keys.alive, timeout=1.0)):  # the rig's routes are known
                assert time.monotonic() < deadline, f"session {i} did not see the rig"
            # what a `viewer` may send: samples on the e-stop key, one dropped on arrival, one refused unread
            session.put(keys.estop, big)
            session.put(keys.estop, b'{"reason": "' + b"y" * BELOW + b'"}')
            session.get(keys.profile, payload=big, timeout=1.0)  # dropped on arrival: no answer
            # the answer to the last query comes after the rig has received everything before it (one link)
            replies = query_raw(session, keys.profile, below, timeout_s=ANSWER_TIMEOUT_S)
            answers = [r for r in replies if r != "timeout"]
            assert len(answers) == 1 and "larger than the limit" in answers[0].reason, (i, replies, rig.rss_mb())
        if i in (5, SESSIONS):
            rss[i] = rig.rss_mb()
    growth = rss[SESSIONS]["VmRSS"] - rss[5]["VmRSS"]
    assert growth <= MAX_GROWTH_MB, f"the supervisor grew {growth:.1f} MB from session 5 to {SESSIONS}: {rss}"
    status = rig.status()
    assert status.state == "FAULT" and status.node["internal_errors"] == 0, status
    reset_and_push(rig, resolve_profile("fwd-midsize").with_values({"limits.max_force": 140.0}))
    assert_rendering(rig, tmp_path / "after.csv")
