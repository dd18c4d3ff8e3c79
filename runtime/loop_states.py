"""The loop's state logic, mixed into `runtime.rig_loop.RigLoop`: what each rig state does each tick, the
transitions between them, faults, and the drive's Control frames.

SETUP clears the drive's latched fault and waits for fresh feedback; INIT checks the lever is inside the
travel, starts the model from its initial state, enables the drive and ramps the output in; RUNNING renders;
FAULT ramps the output down and disables the drive; TERMINATION ramps down, disables and ends the loop. The
transitions themselves are `runtime.states.StateMachine`'s (pure); this mixin does what they say.
"""

from __future__ import annotations

import numpy as np

from physics.errors import LinkError, ProtocolError
from profiles.rig_state import RigState
from runtime.can_codec import DriveFault, DriveMode

from .interfaces import DriveStatus
from .shm import EV_STATE
from .states import FaultCode

CONTROL_RETRY_S = 0.1  # Control is an event frame: repeated until the drive's state shows it arrived


class LoopStates:
    """The state logic of `RigLoop` (a mixin: it uses the loop's state machine, output stage, link and lever)."""

    def _transition(self, tr, t: float) -> None:
        if tr is None:
            return
        self._emit(t, EV_STATE, int(tr.source), int(tr.target), tr.reason)
        self.next_status = t  # publish at the next slack

    def fault(self, code: FaultCode, reason: str, t: float) -> None:
        tr = self.sm.fault(code, reason, t)
        if tr is None:
            return
        self.output.ramp.to(0.0, self.cfg.safety.fault_ramp_s)
        self.previous = None
        self.model_live = False
        self.disable_sent = False
        self.status.set_text("fault_text", reason)
        self._transition(tr, t)

    def _control(self, enable: bool, fault_reset: bool, t: float) -> None:
        mode = DriveMode.FORCE if self.cfg.drive_mode == "force" else DriveMode.IMPEDANCE
        mass = self.active.knob_mass_kg
        self._io(self.link.send_control, t, enable, fault_reset, mode, (mass, mass))

    def _io(self, fn, t: float, *args) -> None:
        """A bus write; a failing bus is a FAULT (and counted), never an exception out of the loop."""
        try:
            fn(*args)
        except LinkError as e:
            self.can_errors += 1
            self.fault(FaultCode.CAN_ERROR, f"CAN bus failed: {e}", t)
        except ProtocolError as e:
            self.can_errors += 1
            self.fault(FaultCode.CAN_ERROR, f"command not encodable: {e}", t)

    def _enter_setup(self, t: float) -> None:
        self.plausibility.reset()
        self.output.reset(self.lever)
        self.model_live = False
        self.enabled = False
        self.disable_sent = False
        self._control(False, True, t)
        self.reset_sent_at = t

    def _enter_init(self, t: float) -> None:
        travel = (self.cfg.shift.travel_m, self.cfg.select.travel_m)
        for axis, name in ((0, "shift"), (1, "select")):
            if abs(self.lever[axis]) > travel[axis]:
                self.fault(
                    FaultCode.LEVER_OUT_OF_RANGE,
                    f"lever {name} position {self.lever[axis] * 1e3:.1f} mm is "
                    f"outside the travel of +-{travel[axis] * 1e3:.1f} mm; move it to the centre",
                    t,
                )
                return
        slot = self.active
        slot.state = np.asarray(slot.renderer.initial_state(slot.packed), np.float64)
        self.output.reset(self.lever)
        self.output.ramp.to(0.0, 0.0)
        self.model_live = True
        self.model_acc_ns = 0
        self.enabled = False
        self._control(True, False, t)
        self.enable_sent_at = t

    def _step_states(self, t: float) -> None:
        sm = self.sm
        state = sm.state
        cfg = self.cfg.safety
        if state is RigState.SETUP:
            fresh = self.have_feedback and not self.watchdog.stale(t)
            if fresh and self.drive_status is not DriveStatus.FAULT:
                self._transition(sm.go(RigState.INIT, t, "feedback valid, drive configured"), t)
                self._enter_init(t)
            elif sm.time_in_state(t) > cfg.setup_timeout_s:
                if not fresh:
                    self.fault(
                        FaultCode.NO_FEEDBACK,
                        f"no valid feedback from the actuator within {cfg.setup_timeout_s:g} s",
                        t,
                    )
                else:
                    self.fault(
                        FaultCode.DRIVE_FAULT, f"drive stays in FAULT (code {self.drive_fault}) after a fault reset", t
                    )
            elif self.drive_status is DriveStatus.FAULT and t - self.reset_sent_at > CONTROL_RETRY_S:
                self._control(False, True, t)
                self.reset_sent_at = t
            return
        if state in (RigState.INIT, RigState.RUNNING):
            if self.watchdog.stale(t):
                age, n = self.watchdog.age(t), self.watchdog.ticks_since
                self.fault(
                    FaultCode.FEEDBACK_STALE,
                    f"no valid feedback for {age * 1e3:.0f} ms and {n} ticks "
                    f"(timeout {cfg.feedback_timeout_s * 1e3:.0f} ms)",
                    t,
                )
                return
            if self.drive_status is DriveStatus.FAULT:
                self.fault(FaultCode.DRIVE_FAULT, f"drive reports FAULT ({_drive_fault_name(self.drive_fault)})", t)
                return
            if self.enabled and self.drive_status is DriveStatus.DISABLED:
                self.fault(FaultCode.DRIVE_FAULT, "drive disabled itself", t)
                return
        if state is RigState.INIT:
            if not self.enabled:
                if self.drive_status is DriveStatus.ENABLED:
                    self.enabled = True
                    self.output.ramp.to(1.0, self.cfg.safety.ramp_in_s)
                elif sm.time_in_state(t) > cfg.enable_timeout_s:
                    self.fault(
                        FaultCode.ENABLE_TIMEOUT, f"drive did not report ENABLED within {cfg.enable_timeout_s:g} s", t
                    )
                elif t - self.enable_sent_at > CONTROL_RETRY_S:
                    self._control(True, False, t)  # a lost event frame must not leave the drive disabled
                    self.enable_sent_at = t
            elif self.output.ramp.done and self.output.ramp.value == 1.0:
                self._transition(sm.go(RigState.RUNNING, t, "ramped in"), t)
        elif state is RigState.FAULT:
            if self.output.ramp.value == 0.0 and not self.disable_sent:
                self._control(False, False, t)
                self.disable_sent = True
        elif state is RigState.TERMINATION and self.output.ramp.value == 0.0:
            if not self.disable_sent:
                self._control(False, False, t)
                self.disable_sent = True
            self.finished = True

    def terminate(self, reason: str, t: float) -> None:
        """TERMINATION: the output ramps down (the model keeps rendering if it was), then the drive is disabled."""
        tr = self.sm.terminate(t, reason)
        if tr is None:
            return
        self.output.ramp.to(0.0, self.cfg.safety.ramp_down_s)
        self._transition(tr, t)

    def reset_refusal(self, t: float) -> str:
        """Why a fault reset is refused now ("" when the FAULT may be cleared): only in FAULT, and only once its
        cause is gone. An e-stop, a non-finite output, a drive fault (SETUP clears it in the drive, and faults
        again if the drive stays faulted) or an enable timeout are gone when asked; feedback must be fresh,
        plausible and inside the travel (stale feedback, a dead actuator or a failed bus do not reset; the supervisor
        refuses a reset while a process of the rig is dead)."""
        sm = self.sm
        if sm.state is not RigState.FAULT:
            return f"not in FAULT (state {sm.state.name}): nothing to reset"
        if not self.have_feedback or self.watchdog.stale(t):
            age = self.watchdog.age(t)
            return f"the cause remains: no valid feedback from the actuator for {min(age, 1e6) * 1e3:.0f} ms"
        why = self.plausibility.fault_reason(t)
        if why:
            return f"the cause remains: {why}"
        travel = (self.cfg.shift.travel_m, self.cfg.select.travel_m)
        for axis, name in ((0, "shift"), (1, "select")):
            if abs(self.lever[axis]) > travel[axis]:
                return (
                    f"the cause remains: lever {name} position {self.lever[axis] * 1e3:.1f} mm is outside the "
                    f"travel of +-{travel[axis] * 1e3:.1f} mm; move it to the centre"
                )
        return ""


def _drive_fault_name(code: int) -> str:
    try:
        return DriveFault(code).name
    except ValueError:
        return f"code {code}"
