"""`shiftfeel reset` over REAL Zenoh sessions on 127.0.0.1 (free ports): the `reset` queryable, its ack or
refusal, the ACL example (author may, viewer may not) and the CLI's exit status. The backend is in memory; the
loop's own rules for a reset (only in FAULT, only once the cause is gone) are tested on the real rig in
tests/test_rig_e2e.py."""

from __future__ import annotations

import pytest
from test_zenoh_rig import CONFIG_DIR, MemoryBackend, _author_config, free_endpoint, make_profile, wait_online

from author import cli
from author.rig_client import RigClient
from physics.errors import UserError
from profiles import wire
from runtime.zenoh_rig import RigNode


class FaultingBackend(MemoryBackend):
    """The in-memory rig with a latched FAULT that a reset clears, unless `cause` (the reason) remains."""

    cause = ""
    resets = 0

    def reset_fault(self) -> str:
        with self._lock:
            if self.state != "FAULT":
                raise UserError(f"not in FAULT (state {self.state}): nothing to reset")
            if self.cause:
                raise UserError(f"the cause remains: {self.cause}")
            self.state, self.faults = "RUNNING", []
            self.resets += 1
            return "FAULT cleared"


@pytest.fixture(scope="module")
def rigs():
    """An open rig and one with the shipped ACL example, each with a profile loaded."""
    out, sessions = {}, []
    for name, file in (("rig-open", None), ("rig-acl", CONFIG_DIR / "zenoh-acl-rig.json5")):
        ep = free_endpoint()
        session = wire.open_session(wire.zenoh_config(listen=[ep], config_file=file))
        sessions.append(session)
        backend = FaultingBackend()
        backend.load_profile(make_profile())
        out[name] = (ep, backend, RigNode(session, name, backend).start())
    yield out
    for _, _, node in out.values():
        node.close()
    for s in sessions:
        s.close()


def test_reset_clears_a_fault_and_refuses_with_the_reason_otherwise(rigs):
    ep, backend, _ = rigs["rig-open"]
    with RigClient.open(wire.zenoh_config(connect=[ep])) as c:
        wait_online(c, "rig-open")
        refused = c.reset("rig-open")
        assert refused.exit_code == 3 and "not in FAULT (state RUNNING)" in str(refused.replies[0])
        c.estop("rig-open", "test")
        backend.cause = "no valid feedback from the actuator for 300 ms"
        refused = c.reset("rig-open")
        assert refused.exit_code == 3 and "the cause remains: no valid feedback" in refused.replies[0].reason
        backend.cause = ""
        done = c.reset("rig-open")
        assert done.exit_code == 0 and done.replies[0].op == "reset" and backend.state == "RUNNING"
        assert str(done.replies[0]).startswith("rig-open: reset: FAULT cleared, ramping in test-a")


def test_access_control_lets_the_author_reset_and_not_the_viewer(rigs):
    ep, backend, _ = rigs["rig-acl"]
    backend.estop("test")
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-viewer.json5")) as viewer:
        wait_online(viewer, "rig-acl")
        result = viewer.reset("rig-acl", timeout_s=0.3)
        assert result.replies == () and result.silent == ("rig-acl",) and result.exit_code == 4
        assert backend.state == "FAULT" and backend.resets == 0
    with RigClient.open(_author_config(ep, CONFIG_DIR / "zenoh-userpass-author.json5")) as author:
        wait_online(author, "rig-acl")
        assert author.reset("rig-acl").exit_code == 0 and backend.state == "RUNNING"


def test_cli_reset_prints_each_answer_and_exits_with_its_status(rigs, capsys):
    ep, backend, _ = rigs["rig-open"]
    backend.estop("test")
    assert cli.main(["reset", "--rig", "rig-open", "--connect", ep]) == 0
    assert "rig-open: reset: FAULT cleared" in capsys.readouterr().out
    assert cli.main(["reset", "--rig", "rig-open", "--connect", ep]) == 3
    assert "rejected: not in FAULT (state RUNNING)" in capsys.readouterr().out
    assert cli.main(["reset", "--rig", "nobody", "--connect", ep, "--timeout", "0.3"]) == 4
