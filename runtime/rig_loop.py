"""The 1 kHz loop process: read (poll feedback) -> render -> safety -> write (commands, heartbeat), every tick.

`loop_main` is the target of a `multiprocessing` spawn. At start-up (not real-time) it compiles the renderer
of every kind, opens the CAN bus with the explicit settings, takes the first profile from the mailbox and
writes its start-up information; then it freezes the garbage collector, applies the real-time settings that
the system permits and runs `RigLoop.tick` on the absolute-deadline `Scheduler` until TERMINATION ends. No
other thread runs in this process (one busy Python thread makes a 1 kHz loop run ms late: the GIL).

**Overruns.** `Scheduler.wait()` skips missed deadlines (never a burst of catch-up ticks) and says how many
periods have elapsed. The model is advanced by that time in whole renderer ticks (with the lever
interpolated between the previous and the newest sample), at most `loop.max_catchup_ticks` of them and only
as many as fit in half a period at the renderer's running cost; beyond that the model time is held (the
excess is dropped and counted in `clamped_ticks`). Advancing a stalled model by tens of ms in one go would
render a jump, and catch-up ticks that do not fit would make the next tick late too (a spiral on a loaded
machine); holding only delays the feel by the stall.

**Profile changes.** A mailbox message of an already compiled kind is new data only: its packed vector is
checked (kind, size, finite values) and becomes the active renderer's parameters. While the lever is being
rendered (INIT, RUNNING) the old and the new renderer both tick and the output crossfades
(`runtime.safety.OutputStage`); a message that arrives during a crossfade waits until it ends (the mailbox
holds the latest value). A new profile of the same kind continues the model state (the mechanism keeps its
configuration, e.g. the engaged gear); another kind starts from its initial state. The drive renders the active
profile's knob mass (`Control.RenderedMass_*`, sent again when a new profile changes it), as the offline
simulation's knob does: the renderer gives the mechanism's force, the hand also feels the knob's inertia.

Housekeeping (status block, percentiles, generation-0 garbage collection, parent check) runs in the slack
before a deadline, never in the middle of a tick.
"""

from __future__ import annotations

import logging
import math
import os
import signal
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from physics.errors import LinkError, ProtocolError, UserError
from profiles.rig_state import RigState
from runtime.can_codec import DriveFault, DriveMode
from runtime.can_link import ActuatorLink, open_bus

from .config import RigConfig
from .interfaces import AxisCommand, DriveStatus
from .rt_loop import (
    GcControl,
    LatencyHistogram,
    Scheduler,
    WarmUpLead,
    apply_realtime,
    auto_cpu,
    die_with_parent,
    pin_process,
)
from .safety import FeedbackPlausibility, FeedbackWatchdog, OutputStage, PlausibilityLimits
from .shm import (
    CMD_ESTOP,
    CMD_FAULT_RESET,
    CMD_INJECT_NAN,
    CMD_PROCESS_DIED,
    CMD_STOP,
    EV_APPLIED,
    EV_COMMAND,
    EV_REJECTED,
    EV_RESET,
    EV_SHIFT,
    EV_STATE,
    KINDS,
    MAX_SIGNALS,
    STATUS_FLOATS,
    STATUS_INTS,
    TELEMETRY_COLUMNS,
    TELEMETRY_WIDTH,
)
from .shm_blocks import MailboxMessage
from .shm_segment import RigShm
from .states import FaultCode, StateMachine

HEARTBEAT_PERIOD_S = 0.1  # runtime/actuator.dbc: Heartbeat every 100 ms
CONTROL_RETRY_S = 0.1  # Control is an event frame: repeated until the drive's state shows it arrived
PARENT_CHECK_PERIOD_S = 0.1
HOUSEKEEPING_MIN_SLACK_S = 1.5e-4
PERCENTILE_PERIOD_S = 0.25
WARM_SLEEP_MARGIN_S = 1e-4  # the sleep ends this long before a warm-up's start (its overshoot here: p99 60-90 us)
MAX_WARM_FRACTION = 0.4  # of the period: the most the sleep is shortened for a warm-up (RT throttling: see _warm)
RENDER_BUDGET = 0.5  # catch-up renderer ticks may use up to this fraction of a period

_I = {name: i for i, name in enumerate(STATUS_INTS)}
_F = {name: i for i, name in enumerate(STATUS_FLOATS)}
_T = TELEMETRY_COLUMNS
_LEVER = slice(_T["x_m"], _T["vy_m_s"] + 1)
_LOAD = slice(_T["load_x_N"], _T["load_y_N"] + 1)
_CMD = slice(_T["cmd_shift_force_N"], _T["cmd_select_ref_velocity_m_s"] + 1)


@dataclass(frozen=True)
class LoopOptions:
    """Start-up options of the loop process besides the rig configuration.

    - `kinds`: renderer kinds to compile (a mailbox message of another kind is rejected).
    - `can_log`: raw CAN recording through python-can's logger (format by suffix), or None.
    - `test_hooks`: wrap the renderers so a `CMD_INJECT_NAN` command makes the next tick return NaN
      (fault-injection tests); off, the plain renderers run and the command is refused.
    - `parent_pid`: the supervisor; the loop terminates when it is gone.
    - `log_level`: of this process's start-up messages (stderr); the ticks never log.
    """

    kinds: tuple[str, ...] = KINDS
    can_log: str | None = None
    test_hooks: bool = False
    parent_pid: int = 0
    log_level: int = logging.WARNING


class NanInjector:
    """Test hook (chosen at start-up, never in a production loop): once `armed`, the renderer's next tick
    returns a NaN command, as a diverging model would (one tick, then it is disarmed)."""

    def __init__(self, renderer: Any):
        self._r = renderer
        self.kind = renderer.kind
        self.tick_s = renderer.tick_s
        self.param_size = renderer.param_size
        self.state_size = renderer.state_size
        self.signal_names = renderer.signal_names
        self.armed = False

    def initial_state(self, packed: np.ndarray) -> np.ndarray:
        return self._r.initial_state(packed)

    def knob_mass(self, packed: np.ndarray) -> float:
        return self._r.knob_mass(packed)

    def tick(self, packed: np.ndarray, state: np.ndarray, lever: np.ndarray):
        state, command, signals = self._r.tick(packed, state, lever)
        if self.armed:
            self.armed = False
            command = np.full_like(command, np.nan)
        return state, command, signals


class _Slot:
    """One renderer with its parameters and state (the active one, or the previous one during a crossfade)."""

    __slots__ = ("renderer", "kind", "packed", "state", "content_hash", "profile_id", "command", "signals", "gear_col",
                 "knob_mass_kg")  # fmt: skip

    def __init__(self, renderer: Any, msg: MailboxMessage, state: np.ndarray, gear_col: int):
        self.renderer = renderer
        self.kind = msg.kind
        self.packed = msg.params
        self.state = state
        self.content_hash = msg.content_hash
        self.profile_id = msg.profile_id
        self.command = np.zeros((2, 5))
        self.signals = np.zeros(len(renderer.signal_names))
        self.gear_col = gear_col
        self.knob_mass_kg = renderer.knob_mass(msg.params)  # the drive renders it on both axes


class RigLoop:
    """The loop's state: link, renderers, state machine, output stage, statistics. `tick()` runs one tick."""

    def __init__(self, cfg: RigConfig, shm: RigShm, bus: Any, link: ActuatorLink, renderers: dict[str, Any],
                 first: tuple[int, MailboxMessage], options: LoopOptions, clock=time.perf_counter):  # fmt: skip
        first_seq, first_msg = first
        self.cfg = cfg
        self.shm = shm
        self.bus = bus
        self.link = link
        self.renderers = renderers
        self.options = options
        self._clock = clock
        self.period_s = cfg.loop.period_s
        self.sched = Scheduler(self.period_s, cfg.loop.spin_s, clock=clock)
        self.gc = GcControl()
        self.sched.idle = self._idle
        self.sched.warm = self._warm
        now = clock()
        self.sm = StateMachine(now)
        self.output = OutputStage(cfg.axis_limits())
        self.watchdog = FeedbackWatchdog(cfg.safety.feedback_timeout_s,
                                         math.ceil(cfg.safety.feedback_timeout_s / self.period_s))  # fmt: skip
        self.plausibility = FeedbackPlausibility(plausibility_limits(cfg))
        self.status = shm.status_writer()
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.command_latency = LatencyHistogram()  # tick start (feedback read) -> command frames sent
        self.render_hist = {kind: LatencyHistogram() for kind in renderers}
        self.render_cost = dict.fromkeys(renderers, 0.0)  # running mean of one renderer tick, s
        self.warm_lead = {kind: WarmUpLead() for kind in renderers}  # when a warm-up tick (`_warm`) starts
        self.warm_skipped = False  # this period's warm-up did not fit (set in `_warm`, cleared after the tick)
        # telemetry: signal columns are the union of every kind's signal names
        names: list[str] = []
        for r in renderers.values():
            names += [n for n in r.signal_names if n not in names]
        if len(names) > MAX_SIGNALS:
            raise ValueError(f"{len(names)} model signals exceed the telemetry record's {MAX_SIGNALS}")
        self.signal_columns = tuple(names)
        base = len(_T)
        self._sig_idx = {k: np.array([base + names.index(n) for n in r.signal_names]) for k, r in renderers.items()}
        self._gear_col = {k: (list(r.signal_names).index("engaged_gear") if "engaged_gear" in r.signal_names else -1)
                          for k, r in renderers.items()}  # fmt: skip
        self._row = np.full(TELEMETRY_WIDTH, np.nan)
        self._tel_data = shm.telemetry.slots["data"]
        self._event = shm.new_event_record()
        # lever state
        self.lever = np.zeros(4)
        self.prev_lever = np.zeros(4)
        self.load_cell = np.zeros(2)
        self.drive_status = DriveStatus.DISABLED
        self.drive_fault = 0
        self.have_feedback = False
        # renderers
        self.active = self._slot(first_msg, None)
        self.previous: _Slot | None = None
        self.model_live = False  # the renderer runs: INIT, RUNNING, and a TERMINATION that came from them
        self.mail_seq = first_seq
        self.command_cursor = shm.commands.head
        self.output.safety.set_profile_limits(first_msg.max_force_N, first_msg.max_stiffness_N_per_m)
        # per-state bookkeeping
        self.enable_sent_at = -math.inf
        self.enabled = False
        self.disable_sent = False
        self.reset_sent_at = -math.inf
        self.next_heartbeat = now
        self.next_status = now
        self.next_percentiles = now
        self.next_parent_check = now + PARENT_CHECK_PERIOD_S
        self.model_acc_ns = 0
        self.model_ticks = 0
        self.tick_ns = round(next(iter(renderers.values())).tick_s * 1e9)
        self.period_ns = round(self.period_s * 1e9)
        # counters
        self.shifts_completed = 0
        self.gear = 0
        self.max_force = 0.0
        self.clamped_ticks = 0
        self.can_errors = 0
        self.commands_done = 0
        self.mailbox_applied = first_msg.request_id
        self.mailbox_rejected = 0
        self.stop_requested = ""
        self.finished = False
        self.exit_text = ""
        self.status.set_text("active_hash", first_msg.content_hash)
        self.status.set_text("active_id", first_msg.profile_id)
        self._enter_setup(now)

    # --------------------------------------------------------------------------------------- helpers

    def _slot(self, msg: MailboxMessage, carry_from: _Slot | None) -> _Slot:
        r = self.renderers[msg.kind]
        if carry_from is not None and carry_from.kind == msg.kind:
            state = carry_from.state.copy()
        else:
            state = np.asarray(r.initial_state(msg.params), np.float64)
        return _Slot(r, msg, state, self._gear_col[msg.kind])

    def _emit(self, t: float, code: int, a: int = 0, b: int = 0, text: str = "") -> None:
        ev = self._event
        ev["t_s"] = t
        ev["code"] = code
        ev["a"] = a
        ev["b"] = b
        ev["text"] = text.encode("utf-8", errors="replace")[:200]
        self.shm.events.write(ev)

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

    # --------------------------------------------------------------------------------------- states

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
                self.fault(FaultCode.LEVER_OUT_OF_RANGE, f"lever {name} position {self.lever[axis] * 1e3:.1f} mm is "
                           f"outside the travel of +-{travel[axis] * 1e3:.1f} mm; move it to the centre", t)  # fmt: skip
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
                    self.fault(FaultCode.NO_FEEDBACK, f"no valid feedback from the actuator within "
                               f"{cfg.setup_timeout_s:g} s", t)  # fmt: skip
                else:
                    self.fault(FaultCode.DRIVE_FAULT, f"drive stays in FAULT (code {self.drive_fault}) after a "
                               "fault reset", t)  # fmt: skip
            elif self.drive_status is DriveStatus.FAULT and t - self.reset_sent_at > CONTROL_RETRY_S:
                self._control(False, True, t)
                self.reset_sent_at = t
            return
        if state in (RigState.INIT, RigState.RUNNING):
            if self.watchdog.stale(t):
                age, n = self.watchdog.age(t), self.watchdog.ticks_since
                self.fault(FaultCode.FEEDBACK_STALE, f"no valid feedback for {age * 1e3:.0f} ms and {n} ticks "
                           f"(timeout {cfg.feedback_timeout_s * 1e3:.0f} ms)", t)  # fmt: skip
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
                    self.fault(FaultCode.ENABLE_TIMEOUT, f"drive did not report ENABLED within "
                               f"{cfg.enable_timeout_s:g} s", t)  # fmt: skip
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

    # --------------------------------------------------------------------------------------- mailbox

    def _check_mail(self, t: float) -> None:
        if self.previous is not None:
            return  # a crossfade is running: the newest message waits for its end
        got = self.shm.mailbox.take(self.mail_seq)
        if got is None:
            return
        self.mail_seq, msg = got
        reason = refusal(self.renderers, msg)
        if reason:
            self.mailbox_rejected = msg.request_id
            self.status.set_text("reject_text", reason)
            self._emit(t, EV_REJECTED, msg.request_id, 0, reason)
            self.next_status = t
            return
        rendering = self.sm.state in (RigState.INIT, RigState.RUNNING)
        slot = self._slot(msg, self.active)
        if rendering:
            requested = msg.crossfade_s
            fade = requested if requested > 0 else self.cfg.safety.crossfade_s
            self.previous = self.active
            self.output.crossfade.start(min(2.0, max(0.05, fade)))
        mass_changed = slot.knob_mass_kg != self.active.knob_mass_kg
        self.active = slot
        if mass_changed and rendering:
            self._control(True, False, t)  # the drive renders the new profile's knob mass
        self.output.safety.set_profile_limits(msg.max_force_N, msg.max_stiffness_N_per_m)
        self.mailbox_applied = msg.request_id
        self.status.set_text("active_hash", msg.content_hash)
        self.status.set_text("active_id", msg.profile_id)
        self._emit(t, EV_APPLIED, msg.request_id, KINDS.index(msg.kind), msg.content_hash)
        self.next_status = t

    # --------------------------------------------------------------------------------------- commands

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
                return (f"the cause remains: lever {name} position {self.lever[axis] * 1e3:.1f} mm is outside the "
                        f"travel of +-{travel[axis] * 1e3:.1f} mm; move it to the centre")  # fmt: skip
        return ""

    def _check_commands(self, t: float) -> None:
        ring = self.shm.commands
        if ring.head == self.command_cursor:
            return
        cmds, self.command_cursor, _ = ring.read(self.command_cursor)
        for c in cmds:
            code = int(c["code"])
            text = bytes(c["text"]).decode("utf-8", errors="replace")
            self.commands_done += 1
            if code == CMD_ESTOP:
                self.fault(FaultCode.ESTOP, text or "estop", t)
            elif code == CMD_FAULT_RESET:
                refused = self.reset_refusal(t)
                if refused:
                    self._emit(t, EV_RESET, int(c["seq"]), 0, refused)
                    continue
                tr = self.sm.reset(t)
                self.status.set_text("fault_text", "")
                self._transition(tr, t)
                self._enter_setup(t)
                self._emit(t, EV_RESET, int(c["seq"]), 1, tr.reason)
            elif code == CMD_STOP:
                self.terminate(text or "stop requested", t)
            elif code == CMD_PROCESS_DIED:
                self.fault(FaultCode.PROCESS_DIED, text or "a process of the rig died", t)
            elif code == CMD_INJECT_NAN:
                if self.options.test_hooks and isinstance(self.active.renderer, NanInjector):
                    self.active.renderer.armed = True
                    self._emit(t, EV_COMMAND, code, 0, "NaN injected into the active renderer")
                else:
                    self._emit(t, EV_COMMAND, code, 0, "NaN injection refused: test hooks are off")

    # --------------------------------------------------------------------------------------- the tick

    def _read(self, t: float) -> None:
        try:
            fb = self.link.poll()
        except LinkError as e:
            self.can_errors += 1
            self.fault(FaultCode.CAN_ERROR, f"CAN bus failed: {e}", t)
            return
        if fb is None:
            return
        if self.plausibility.check(t, fb.time_s, fb.position_m, fb.velocity_m_s):
            # dropped: neither rendered nor fed to the watchdog; enough of them in the window are a FAULT
            why = self.plausibility.fault_reason(t)
            if why:
                self.fault(FaultCode.IMPLAUSIBLE_FEEDBACK, why, t)
            return
        lv = self.lever
        lv[0] = fb.position_m[0]
        lv[1] = fb.position_m[1]
        lv[2] = fb.velocity_m_s[0]
        lv[3] = fb.velocity_m_s[1]
        self.load_cell[0] = fb.load_cell_N[0]
        self.load_cell[1] = fb.load_cell_N[1]
        self.drive_status = fb.status
        self.drive_fault = fb.fault_code
        self.have_feedback = True
        self.watchdog.feed(t)

    def _render(self, t: float, elapsed: int, dt: float) -> np.ndarray:
        self.model_ticks = 0
        if not self.model_live:
            return self.output.hold(self.lever, dt)
        self.model_acc_ns += elapsed * self.period_ns
        n = self.model_acc_ns // self.tick_ns
        self.model_acc_ns -= n * self.tick_ns
        if n > 1:
            # catch up after an overrun, but only as far as the bound and this tick's time budget allow
            slots_cost = self.render_cost[self.active.kind]
            if self.previous is not None:
                slots_cost += self.render_cost[self.previous.kind]
            room = RENDER_BUDGET * self.period_s - (self._clock() - t)
            fits = max(1, int(room / slots_cost)) if slots_cost > 0 else 1
            m = min(n, self.cfg.loop.max_catchup_ticks, fits)
            self.clamped_ticks += n - m
            n = m
        self.model_ticks = n
        if n:
            for slot in (self.active, self.previous):
                if slot is None:
                    continue
                t0 = self._clock()
                if n == 1:
                    slot.state, slot.command, slot.signals = slot.renderer.tick(slot.packed, slot.state, self.lever)
                else:
                    step = (self.lever - self.prev_lever) / n
                    for i in range(1, n + 1):
                        lever_i = self.prev_lever + step * i
                        slot.state, slot.command, slot.signals = slot.renderer.tick(slot.packed, slot.state, lever_i)
                cost = (self._clock() - t0) / n
                if self.warm_skipped and slot is self.active and n == 1:
                    self.warm_lead[slot.kind].observe(cost)
                self.render_hist[slot.kind].add(cost)
                self.render_cost[slot.kind] += 0.05 * (cost - self.render_cost[slot.kind])
        old = self.previous.command if self.previous is not None else None
        cmd = self.output.render(self.active.command, old, self.lever, dt)
        if cmd is None:
            self.fault(FaultCode.NON_FINITE_OUTPUT, f"the {self.active.kind} renderer returned a non-finite command", t)
            return self.output.hold(self.lever, dt)
        if self.previous is not None and not self.output.crossfade.active:
            self.previous = None
        return cmd

    def _gear(self, t: float) -> None:
        col = self.active.gear_col
        if col < 0:
            return
        g = self.active.signals[col]
        if not math.isfinite(g):
            return
        gear = int(round(g))
        if gear != self.gear:
            if gear != 0:
                self.shifts_completed += 1
            self._emit(t, EV_SHIFT, self.gear, gear)
            self.gear = gear

    def tick(self, elapsed: int) -> None:
        """One tick: `elapsed` periods since the previous one (from `Scheduler.wait`)."""
        t = self.sched.tick_start_s
        dt = elapsed * self.period_s
        self.prev_lever[:] = self.lever
        self.watchdog.tick()
        self._read(t)
        self._check_commands(t)
        if self.stop_requested:
            self.terminate(self.stop_requested, t)
        self._check_mail(t)
        self._step_states(t)
        cmd = self._render(t, elapsed, dt)
        self.warm_skipped = False
        self._io(self.link.send, t, (_axis(cmd, 0), _axis(cmd, 1)))
        self.command_latency.add(self._clock() - t)
        if t >= self.next_heartbeat:
            self._io(self.link.send_heartbeat, t)
            self.next_heartbeat = t + HEARTBEAT_PERIOD_S
        force = self.output.safety.max_abs_force()
        if force > self.max_force:
            self.max_force = force
        if self.model_live:
            self._gear(t)
        self._telemetry(t, cmd, elapsed)

    def _telemetry(self, t: float, cmd: np.ndarray, elapsed: int) -> None:
        row = self._row
        row[_T["t_s"]] = t
        row[_T["tick"]] = self.sched.ticks
        row[_T["state"]] = int(self.sm.state)
        row[_T["kind"]] = KINDS.index(self.active.kind)
        row[_LEVER] = self.lever
        row[_LOAD] = self.load_cell
        row[_T["feedback_age_s"]] = self.watchdog.age(t)
        row[_T["drive_status"]] = int(self.drive_status)
        row[_CMD] = cmd.reshape(-1)
        law = self.active.command
        row[_T["model_shift_force_N"]] = law[0, 0]
        row[_T["model_select_force_N"]] = law[1, 0]
        row[_T["gear"]] = self.gear
        row[_T["output_scale"]] = self.output.ramp.value
        row[_T["crossfade"]] = self.output.crossfade.weight
        row[_T["elapsed_ticks"]] = elapsed
        row[_T["model_ticks"]] = self.model_ticks
        row[_T["lateness_s"]] = self.sched.lateness_s
        row[_T["compute_s"]] = self._clock() - t
        row[len(_T) :] = np.nan
        row[self._sig_idx[self.active.kind]] = self.active.signals
        ring = self.shm.telemetry
        n, i = ring.slot_for_write()
        self._tel_data[i] = row
        ring.commit(n, i)

    # --------------------------------------------------------------------------------------- slack

    def _warm(self, remaining_s: float) -> None:
        """A tick of the active renderer on its current inputs, result discarded, started its lead before the
        deadline (`WarmUpLead`; it spins until then, as the scheduler would): the next tick's renderer call finds
        its code and data in the caches (tests/benchmarks/runtime.py measures the tick cost with and without).
        The scheduler's next sleep ends `WARM_SLEEP_MARGIN_S` before that start; skipped when less time is left
        than the lead (a sleep that overshot). The sleep is never shortened by more than `MAX_WARM_FRACTION`
        of the period: a SCHED_FIFO loop that spins more than the kernel's RT share of a CPU
        (sched_rt_runtime_us, 95 %) is stopped for the rest of each second (here: 40 overruns a second)."""
        if not (self.model_live and self.cfg.loop.warm_renderer):
            self.sched.warm_s = 0.0
            return
        slot = self.active
        timing = self.warm_lead[slot.kind]
        lead = timing.lead_s
        self.sched.warm_s = min(lead + WARM_SLEEP_MARGIN_S, MAX_WARM_FRACTION * self.period_s)
        if remaining_s <= lead:
            self.warm_skipped = True  # the tick's call is the cold one: its cost goes to the lead
            return
        deadline = self._clock() + remaining_s
        start = deadline - lead
        while self._clock() < start:
            pass
        slot.renderer.tick(slot.packed, slot.state, self.lever)
        end = self._clock()
        timing.add(end - start, end > deadline)

    def _idle(self, remaining_s: float) -> None:
        now = self._clock()
        if now >= self.next_status and (remaining_s > HOUSEKEEPING_MIN_SLACK_S or now > self.next_status + 0.1):
            self.publish_status(now)
            self.next_status = now + self.cfg.loop.status_period_s
            return
        if now >= self.next_parent_check and remaining_s > HOUSEKEEPING_MIN_SLACK_S:
            self.next_parent_check = now + PARENT_CHECK_PERIOD_S
            if self.options.parent_pid and os.getppid() != self.options.parent_pid:
                self.stop_requested = "supervisor process gone"
            return
        self.gc.in_slack(remaining_s)

    def publish_status(self, now: float, final: bool = False) -> None:
        """Counters every call; percentiles every `PERCENTILE_PERIOD_S` and on the `final` one."""
        ints, floats = self.status.ints, self.status.floats
        bad = self.link.bad_frames
        values_i = {
            "pid": os.getpid(), "ready": 1, "finished": int(self.finished), "state": int(self.sm.state),
            "fault_code": int(self.sm.fault_code), "kind": KINDS.index(self.active.kind), "ticks": self.sched.ticks,
            "overruns": self.sched.overruns, "faults": self.sm.faults, "state_changes": len(self.sm.transitions),
            "shifts_completed": self.shifts_completed, "gear": self.gear, "mailbox_applied": self.mailbox_applied,
            "mailbox_rejected": self.mailbox_rejected, "commands_done": self.commands_done, "bad_crc": bad.crc,
            "bad_counter": bad.counter, "bad_unknown_id": bad.unknown_id, "bad_length": bad.length,
            "bad_decode": bad.decode, "bad_other": sum(bad.extra.values()), "gc_collections": self.gc.collections,
            "clamped_ticks": self.clamped_ticks, "can_errors": self.can_errors,
            "warm_ups": sum(t.count for t in self.warm_lead.values()),
            "warm_ups_late": sum(t.late for t in self.warm_lead.values()),
            "implausible_feedback": self.plausibility.implausible,
        }  # fmt: skip
        for name, v in values_i.items():
            ints[_I[name]] = v
        values_f = {
            "time_s": now, "state_since_s": self.sm.since_s, "max_command_force_N": self.max_force,
            "feedback_age_s": min(self.watchdog.age(now), 1e9), "lateness_max_us": self.lateness.max_s * 1e6,
            "compute_max_us": self.compute.max_s * 1e6,
        }  # fmt: skip
        if final or now >= self.next_percentiles:
            self.next_percentiles = now + PERCENTILE_PERIOD_S
            hists = {"lateness": self.lateness, "compute": self.compute, "command_latency": self.command_latency}
            hists.update({f"render_{k}": h for k, h in self.render_hist.items()})
            for name, h in hists.items():
                values_f[f"{name}_p50_us"], values_f[f"{name}_p99_us"] = h.percentiles_us((50.0, 99.0))
            for kind, timing in self.warm_lead.items():
                timing.refresh()
                values_f[f"warm_lead_{kind}_us"] = timing.lead_s * 1e6
        for name, v in values_f.items():
            floats[_F[name]] = v
        self.status.set_text("exit_text", self.exit_text)
        self.status.publish()

    # --------------------------------------------------------------------------------------- run

    def run(self) -> None:
        """Tick until TERMINATION has ramped down and disabled the drive."""
        sched = self.sched
        clock = self._clock
        sched.start()
        while not self.finished:
            elapsed = sched.wait()
            self.tick(elapsed)
            end = clock()
            self.lateness.add(sched.lateness_s)
            self.compute.add(end - sched.tick_start_s)
        self.publish_status(clock(), final=True)


def plausibility_limits(cfg: RigConfig) -> PlausibilityLimits:
    """The feedback plausibility limits of a rig configuration (travel and velocity per axis, window)."""
    sf = cfg.safety
    return PlausibilityLimits(
        travel_m=(cfg.shift.travel_m, cfg.select.travel_m),
        max_velocity_m_s=(cfg.shift.max_velocity_m_s, cfg.select.max_velocity_m_s),
        step_tolerance_m=sf.position_step_tolerance_m,
        step_gap_s=1.5 / cfg.loop.rate_hz,
        count=sf.implausible_count,
        window_s=sf.implausible_window_s,
    )


def _axis(cmd: np.ndarray, a: int) -> AxisCommand:
    row = cmd[a]
    return AxisCommand(float(row[0]), float(row[1]), float(row[2]), float(row[3]), float(row[4]))


def refusal(renderers: dict[str, Any], msg: MailboxMessage) -> str:
    """Why the loop refuses a mailbox message ("" when it takes it)."""
    r = renderers.get(msg.kind)
    if r is None:
        return f"kind {msg.kind!r} is not compiled on this rig (compiled: {', '.join(renderers)})"
    if msg.params.size != r.param_size:
        return f"packed parameters have {msg.params.size} values, the {msg.kind} renderer needs {r.param_size}"
    if not np.all(np.isfinite(msg.params)):
        return "packed parameters contain non-finite values"
    if not (math.isfinite(msg.max_force_N) and math.isfinite(msg.max_stiffness_N_per_m)):
        return "limits are not finite"
    return ""


def _drive_fault_name(code: int) -> str:
    try:
        return DriveFault(code).name
    except ValueError:
        return f"code {code}"


# ------------------------------------------------------------------------------------------- process entry


def loop_main(shm_name: str, cfg: RigConfig, options: LoopOptions) -> None:
    """Target of the loop process (spawn). Start-up failures are published as `exit_text` with exit code 2."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the supervisor coordinates the stop
    if options.parent_pid:
        die_with_parent(options.parent_pid, signal.SIGTERM)  # TERMINATION (SIGTERM's handler) with the supervisor
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s rig-loop %(name)s: %(message)s")
    logging.getLogger("runtime").setLevel(options.log_level)  # ours (the resolved CAN settings); not JAX's
    shm = RigShm.attach(shm_name)
    status = shm.status_writer()
    status.ints[_I["pid"]] = os.getpid()
    status.publish()
    loop: RigLoop | None = None
    try:
        loop = _start(shm, cfg, options, status)
        if loop is None:
            raise SystemExit(2)

        def on_term(signum: int, frame: object) -> None:
            loop.stop_requested = "SIGTERM"

        signal.signal(signal.SIGTERM, on_term)
        loop.run()
    finally:
        if loop is not None:
            loop.finished = True
            loop.link.close()
            loop.bus.shutdown()
            loop.publish_status(time.perf_counter(), final=True)
            GcControl.restore()
        shm.close()


def _fail(status, text: str) -> None:
    status.ints[_I["finished"]] = 1
    status.set_text("exit_text", text)
    status.publish()


def _start(shm: RigShm, cfg: RigConfig, options: LoopOptions, status) -> RigLoop | None:
    # on the loop's CPU before JAX creates its runtime, which sizes its thread pool to the CPUs allowed then
    cpu = cfg.loop.cpu_index(auto_cpu())
    pin_process(cpu)
    import jax

    from physics.render import compile_renderer  # JAX: only in this process

    # run each renderer tick inline on this (real-time) thread instead of handing it to a worker thread and
    # waiting for it: two thread switches less per tick, and no worker at another priority in between
    jax.config.update("jax_cpu_enable_async_dispatch", False)
    compile_s: dict[str, float] = {}
    renderers: dict[str, Any] = {}
    for kind in options.kinds:
        t0 = time.perf_counter()
        r = compile_renderer(kind)
        renderers[kind] = NanInjector(r) if options.test_hooks else r
        compile_s[kind] = round(time.perf_counter() - t0, 3)
    got = shm.mailbox.take(0)
    if got is None:
        _fail(status, "no profile in the mailbox at start-up")
        return None
    reason = refusal(renderers, got[1])
    if reason:
        _fail(status, f"first profile refused: {reason}")
        return None
    can = cfg.can
    try:
        bus = open_bus(can.interface, can.channel, can.bitrate, **can.options)
    except UserError as e:
        _fail(status, str(e))
        return None
    try:
        link = ActuatorLink(bus, log_path=options.can_log)
    except UserError as e:
        bus.shutdown()
        _fail(status, str(e))
        return None
    loop = RigLoop(cfg, shm, bus, link, renderers, got, options)
    realtime = apply_realtime(cfg.loop.realtime_priority, cfg.loop.lock_memory, cpu, all_threads=True,
                              wakeup_latency_us=cfg.loop.wakeup_latency_us)  # fmt: skip
    shm.write_info(
        {
            "pid": os.getpid(),
            "signal_columns": list(loop.signal_columns),
            "signal_names": {k: list(r.signal_names) for k, r in renderers.items()},
            "renderers": {
                k: {
                    "param_size": r.param_size,
                    "state_size": r.state_size,
                    "tick_s": r.tick_s,
                    "compile_s": compile_s[k],
                }
                for k, r in renderers.items()
            },  # fmt: skip
            "realtime": realtime.as_dict(),
            "config": cfg.to_dict(),
            "test_hooks": options.test_hooks,
        }
    )
    loop.gc.freeze()
    loop.publish_status(time.perf_counter())
    return loop
