"""The rig's state machine (`docs/references.md [1] section 2.2`): SETUP, INIT, RUNNING, FAULT, TERMINATION.

```
SETUP --feedback, drive configured--> INIT --enabled, ramped in--> RUNNING
  |                                     |                            |
  +------------- any fault -------------+----------------------------+--> FAULT --explicit reset--> SETUP
  +------------- stop (any state) -----------------------------------------------------------> TERMINATION
```

- SETUP: the bus is open; the drive is told to stay disabled and to clear latched faults; waits for the first
  valid feedback.
- INIT: checks the lever is inside the configured travel (homing of an absolute-encoder drive), enables the
  drive, waits until it reports ENABLED, ramps the output in.
- RUNNING: the renderer's output, through the safety layer.
- FAULT: the output ramps to zero from the last good command, then the drive is disabled; the reason is
  recorded and published. FAULT is latched: feedback that comes back does not re-enable; only an explicit
  fault reset (which goes through SETUP and INIT again) does.
- TERMINATION: the output ramps down, the drive is disabled, the loop ends.

This module is pure (no I/O, times are passed in); `runtime/loop_process.py` does what each state says.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

from physics.errors import IllegalTransition
from profiles.rig_state import RigState


class FaultCode(IntEnum):
    """Why the rig went to FAULT (published in the status block as a code and a text)."""

    NONE = 0
    FEEDBACK_STALE = 1
    NON_FINITE_OUTPUT = 2
    DRIVE_FAULT = 3
    ESTOP = 4
    NO_FEEDBACK = 5
    ENABLE_TIMEOUT = 6
    LEVER_OUT_OF_RANGE = 7
    CAN_ERROR = 8
    PROCESS_DIED = 9
    IMPLAUSIBLE_FEEDBACK = 10


ALLOWED: dict[RigState, frozenset[RigState]] = {
    RigState.SETUP: frozenset({RigState.INIT, RigState.FAULT, RigState.TERMINATION}),
    RigState.INIT: frozenset({RigState.RUNNING, RigState.FAULT, RigState.TERMINATION}),
    RigState.RUNNING: frozenset({RigState.FAULT, RigState.TERMINATION}),
    RigState.FAULT: frozenset({RigState.SETUP, RigState.TERMINATION}),
    RigState.TERMINATION: frozenset(),
}


@dataclass(frozen=True)
class Transition:
    """One state change: when (s, the loop's clock), from, to, and why."""

    t_s: float
    source: RigState
    target: RigState
    reason: str

    def as_dict(self) -> dict[str, object]:
        return {"t_s": self.t_s, "from": self.source.name, "to": self.target.name, "reason": self.reason}


class StateMachine:
    """Current state, time entered, fault code and reason, and the log of every transition."""

    def __init__(self, t_s: float = 0.0):
        self.state = RigState.SETUP
        self.since_s = t_s
        self.fault_code = FaultCode.NONE
        self.fault_reason = ""
        self.faults = 0
        self.transitions: list[Transition] = []

    def go(self, target: RigState, t_s: float, reason: str) -> Transition:
        """Change state; raises `IllegalTransition` for one the diagram does not have."""
        if target not in ALLOWED[self.state]:
            raise IllegalTransition(f"{self.state.name} -> {target.name} is not a transition of the rig")
        tr = Transition(t_s, self.state, target, reason)
        self.transitions.append(tr)
        self.state = target
        self.since_s = t_s
        return tr

    def fault(self, code: FaultCode, reason: str, t_s: float) -> Transition | None:
        """Enter FAULT from SETUP, INIT or RUNNING; None (and nothing recorded) when already in FAULT or
        TERMINATION, so the first reason stays."""
        if FaultCode(code) is FaultCode.NONE:
            raise ValueError("a fault needs a fault code")
        if RigState.FAULT not in ALLOWED[self.state]:
            return None
        tr = self.go(RigState.FAULT, t_s, reason)
        self.fault_code = FaultCode(code)
        self.fault_reason = reason
        self.faults += 1
        return tr

    def reset(self, t_s: float) -> Transition | None:
        """Explicit fault reset: FAULT -> SETUP (the drive is configured again, then INIT); None elsewhere."""
        if self.state is not RigState.FAULT:
            return None
        tr = self.go(RigState.SETUP, t_s, f"fault reset (was: {self.fault_reason})")
        self.fault_code = FaultCode.NONE
        self.fault_reason = ""
        return tr

    def terminate(self, t_s: float, reason: str) -> Transition | None:
        """Enter TERMINATION from any state; None when already there."""
        if self.state is RigState.TERMINATION:
            return None
        return self.go(RigState.TERMINATION, t_s, reason)

    def time_in_state(self, t_s: float) -> float:
        return t_s - self.since_s
