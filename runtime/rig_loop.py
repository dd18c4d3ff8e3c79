"""The 1 kHz loop: read (poll feedback) -> render -> safety -> write (commands, heartbeat), every tick.

`RigLoop` holds the loop's state and runs `tick` on the absolute-deadline `Scheduler` (`runtime.rt_loop`);
its state logic is `runtime.loop_states`, its mailbox and command handling `runtime.loop_commands`, its
housekeeping in the slack before a deadline `runtime.loop_slack`. The process around it is
`runtime.loop_process`.

**Overruns.** `Scheduler.wait()` skips missed deadlines (never a burst of catch-up ticks) and says how many
periods have elapsed. The model is advanced by that time in whole renderer ticks (with the lever
interpolated between the previous and the newest sample), at most `loop.max_catchup_ticks` of them and only
as many as fit in half a period at the renderer's running cost; beyond that the model time is held (the
excess is dropped and counted in `clamped_ticks`). Advancing a stalled model by tens of ms in one go would
render a jump, and catch-up ticks that do not fit would make the next tick late too (a spiral on a loaded
machine); holding only delays the feel by the stall.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from physics.errors import LinkError
from runtime.can_link import ActuatorLink

from .config import RigConfig
from .interfaces import AxisCommand, DriveStatus
from .loop_commands import LoopCommands
from .loop_slack import PARENT_CHECK_PERIOD_S, LoopSlack
from .loop_states import LoopStates
from .rt_loop import GcControl, LatencyHistogram, Scheduler, WarmUpLead
from .safety import FeedbackPlausibility, FeedbackWatchdog, OutputStage, PlausibilityLimits
from .shm import EV_SHIFT, KINDS, MAX_SIGNALS, TELEMETRY_COLUMNS, TELEMETRY_WIDTH
from .shm_blocks import MailboxMessage
from .shm_segment import RigShm
from .states import FaultCode, StateMachine

HEARTBEAT_PERIOD_S = 0.1  # runtime/actuator.dbc: Heartbeat every 100 ms
RENDER_BUDGET = 0.5  # catch-up renderer ticks may use up to this fraction of a period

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


class _Slot:
    """One renderer with its parameters and state (the active one, or the previous one during a crossfade)."""

    __slots__ = (
        "renderer",
        "kind",
        "packed",
        "state",
        "content_hash",
        "profile_id",
        "command",
        "signals",
        "gear_col",
        "knob_mass_kg",
    )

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


class RigLoop(LoopStates, LoopCommands, LoopSlack):
    """The loop's state: link, renderers, state machine, output stage, statistics. `tick()` runs one tick."""

    def __init__(
        self,
        cfg: RigConfig,
        shm: RigShm,
        bus: Any,
        link: ActuatorLink,
        renderers: dict[str, Any],
        first: tuple[int, MailboxMessage],
        options: LoopOptions,
        clock=time.perf_counter,
    ):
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
        self.watchdog = FeedbackWatchdog(
            cfg.safety.feedback_timeout_s, math.ceil(cfg.safety.feedback_timeout_s / self.period_s)
        )
        self.plausibility = FeedbackPlausibility(plausibility_limits(cfg))
        self.status = shm.status_writer()
        self._init_statistics(renderers)
        self.signal_columns, self._sig_idx = signal_layout(renderers)
        self._gear_col = {k: _gear_column(r.signal_names) for k, r in renderers.items()}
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
        self.mailbox_applied = first_msg.request_id
        self.mailbox_rejected = 0
        self.stop_requested = ""
        self.finished = False
        self.exit_text = ""
        self.status.set_text("active_hash", first_msg.content_hash)
        self.status.set_text("active_id", first_msg.profile_id)
        self._enter_setup(now)

    def _init_statistics(self, renderers: dict[str, Any]) -> None:
        """The loop's timing histograms and counters, all at zero."""
        self.lateness = LatencyHistogram()
        self.compute = LatencyHistogram()
        self.command_latency = LatencyHistogram()  # tick start (feedback read) -> command frames sent
        self.render_hist = {kind: LatencyHistogram() for kind in renderers}
        self.render_cost = dict.fromkeys(renderers, 0.0)  # running mean of one renderer tick, s
        self.warm_lead = {kind: WarmUpLead() for kind in renderers}  # when a warm-up tick (`_warm`) starts
        self.warm_skipped = False  # this period's warm-up did not fit (set in `_warm`, cleared after the tick)
        self.shifts_completed = 0
        self.gear = 0
        self.max_force = 0.0
        self.clamped_ticks = 0
        self.can_errors = 0
        self.commands_done = 0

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


def signal_layout(renderers: dict[str, Any]) -> tuple[tuple[str, ...], dict[str, np.ndarray]]:
    """The telemetry record's signal columns, the union of every kind's signal names in order, and for each kind
    the telemetry columns of its signals, (n_signals,) int."""
    names: list[str] = []
    for r in renderers.values():
        names += [n for n in r.signal_names if n not in names]
    if len(names) > MAX_SIGNALS:
        raise ValueError(f"{len(names)} model signals exceed the telemetry record's {MAX_SIGNALS}")
    base = len(_T)
    columns = {k: np.array([base + names.index(n) for n in r.signal_names]) for k, r in renderers.items()}
    return tuple(names), columns


def _gear_column(signal_names: tuple[str, ...]) -> int:
    """Index of `engaged_gear` among a renderer's signals, -1 when it has none."""
    return list(signal_names).index("engaged_gear") if "engaged_gear" in signal_names else -1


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
