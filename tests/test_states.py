"""The rig's state machine: the seed-000 transitions, latched faults, explicit reset, a timestamped log."""

from __future__ import annotations

import pytest

from physics.errors import IllegalTransition
from profiles.rig_state import RigState
from runtime.states import ALLOWED, FaultCode, StateMachine


def test_normal_run_is_logged_with_timestamps():
    sm = StateMachine(t_s=0.0)
    assert sm.state is RigState.SETUP
    sm.go(RigState.INIT, 0.1, "feedback received")
    sm.go(RigState.RUNNING, 0.7, "ramped in")
    sm.terminate(5.0, "duration reached")
    assert [t.as_dict() for t in sm.transitions] == [
        {"t_s": 0.1, "from": "SETUP", "to": "INIT", "reason": "feedback received"},
        {"t_s": 0.7, "from": "INIT", "to": "RUNNING", "reason": "ramped in"},
        {"t_s": 5.0, "from": "RUNNING", "to": "TERMINATION", "reason": "duration reached"},
    ]
    assert sm.time_in_state(5.5) == pytest.approx(0.5)
    assert sm.terminate(6.0, "again") is None


def test_fault_is_latched_and_keeps_its_first_reason():
    sm = StateMachine()
    sm.go(RigState.INIT, 0.1, "")
    sm.go(RigState.RUNNING, 0.2, "")
    tr = sm.fault(FaultCode.FEEDBACK_STALE, "feedback stale for 52 ms", 1.0)
    assert tr.target is RigState.FAULT and sm.fault_code is FaultCode.FEEDBACK_STALE and sm.faults == 1
    assert sm.fault(FaultCode.NON_FINITE_OUTPUT, "NaN", 1.1) is None
    assert sm.fault_reason == "feedback stale for 52 ms" and sm.faults == 1
    # feedback that comes back changes nothing: only going through SETUP again leaves FAULT
    with pytest.raises(IllegalTransition):
        sm.go(RigState.RUNNING, 1.2, "feedback back")
    with pytest.raises(IllegalTransition):
        sm.go(RigState.INIT, 1.2, "feedback back")
    tr = sm.reset(2.0)
    assert tr.source is RigState.FAULT and tr.target is RigState.SETUP and "feedback stale" in tr.reason
    assert sm.fault_code is FaultCode.NONE and sm.fault_reason == ""
    assert sm.reset(2.1) is None  # not in FAULT


@pytest.mark.parametrize("state", [RigState.SETUP, RigState.INIT, RigState.RUNNING])
def test_every_active_state_can_fault_and_terminate(state):
    for target in (RigState.FAULT, RigState.TERMINATION):
        assert target in ALLOWED[state]


def test_termination_is_final_and_faults_do_not_interrupt_it():
    sm = StateMachine()
    sm.terminate(1.0, "stop")
    assert sm.fault(FaultCode.FEEDBACK_STALE, "stale", 1.1) is None
    assert sm.state is RigState.TERMINATION
    for target in RigState:
        with pytest.raises(IllegalTransition):
            sm.go(target, 1.2, "")


def test_a_fault_needs_a_code():
    with pytest.raises(ValueError):
        StateMachine().fault(FaultCode.NONE, "?", 0.0)
