"""The rig supervisor: the main process's `Rig`, which starts, watches and stops the 1 kHz loop process.

`Rig` owns the shared-memory segment (`runtime.shm_segment`), spawns the loop process (`runtime.loop_process`)
and, for a virtual rig, its companions: a socketcand hub and the virtual actuator with its scripted driver
hand joined to it (`runtime.virtual_rig`). It implements the `RigBackend` protocol of the
Zenoh node (`runtime.zenoh_rig`): profiles go to the loop through `runtime.profile_mailbox`, the status and
the summary come from `runtime.rig_report`, and every tick's signals go to `runtime.signal_recording`.

JAX is imported in this process but does no work in it. Threads here (Zenoh callbacks, the node's publisher,
the CLI's main thread) are harmless: the real-time loop runs in its own process and never waits for this one.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

from physics.errors import RigError
from profiles import Profile, wire
from profiles.rig_state import RIG_STATES

from .config import RigConfig, with_can
from .loop_process import loop_main
from .profile_mailbox import ProfileMailbox
from .rig_loop import LoopOptions
from .rig_processes import ProcessWatch, end_process, end_without_teardown
from .rig_report import gear_name, status_body, summary, to_wire, with_process_exits
from .shm import (
    CMD_ESTOP,
    CMD_FAULT_RESET,
    CMD_INJECT_NAN,
    CMD_PROCESS_DIED,
    CMD_STOP,
    KINDS,
    TELEMETRY_BASE,
    TELEMETRY_COLUMNS,
)
from .shm_blocks import event_dict
from .shm_segment import RigShm
from .signal_recording import RecordingPump, SignalRecorder, split_logs
from .virtual_rig import VirtualCompanions, VirtualOptions

if TYPE_CHECKING:
    from .virtual_actuator import VirtualActuatorProcess

log = logging.getLogger(__name__)

ACK_TIMEOUT_S = 1.0
RESET_TIMEOUT_S = 1.0


class Rig:
    """A running rig: the loop process, optionally the virtual actuator, and their shared memory.

    **Arguments:**

    - `cfg`: the resolved rig configuration (for a virtual rig its CAN settings are replaced by the hub's).
    - `profile`: the first profile.
    - `virtual`: run the virtual actuator (None: the CAN bus of `cfg`).
    - `logs`: `--log` files (signals `.mf4`/`.csv`, raw CAN `.blf`/`.asc`/...).
    - `test_hooks`: let `inject_nan()` poison the renderer (fault-injection tests only).
    - `start_timeout_s`: bound for the loop's start-up (compiling the renderers takes seconds to a minute).
    - `kinds`: renderer kinds the loop compiles (all by default; fewer start faster).

    Use as a context manager, or `start()` and `stop()`.
    """

    def __init__(
        self,
        cfg: RigConfig,
        profile: Profile,
        *,
        virtual: VirtualOptions | None = None,
        logs: list[str] | None = None,
        test_hooks: bool = False,
        start_timeout_s: float = 300.0,
        kinds: tuple[str, ...] = KINDS,
    ):
        if not virtual and not cfg.can.complete:
            raise RigError(
                "no CAN bus configured: give --can-interface and --can-channel (or [can] in --config), "
                "or --virtual for the simulated actuator"
            )
        self.cfg = cfg
        self.virtual = virtual
        self.logs = split_logs(logs or [])
        self.test_hooks = test_hooks
        self.kinds = tuple(kinds)
        if profile.kind not in self.kinds:
            raise RigError(f"profile {profile.id} is {profile.kind}; this rig compiles {', '.join(self.kinds)}")
        self.start_timeout_s = start_timeout_s
        self._ctx = multiprocessing.get_context("spawn")
        self._shm: RigShm | None = None
        self._loop: multiprocessing.process.BaseProcess | None = None
        rig_force_N = max(cfg.shift.max_force_N, cfg.select.max_force_N)
        self._mailbox = ProfileMailbox(self.kinds, rig_force_N, ACK_TIMEOUT_S + 2.0 * cfg.safety.crossfade_s)
        self._first = profile
        self._event_cursor = 0
        self._tel_cursor = 0
        self._events: list[dict[str, object]] = []
        self._recording: RecordingPump | None = None
        self.info: dict[str, object] = {}
        self.final_status: dict[str, object] | None = None
        self.actuator_final: dict[str, object] | None = None
        self.lost_records = 0
        self.recording_lost = 0  # ticks the signal recording lost to the ring (after `stop()`)
        self.recording_error = ""  # why it stopped early, if it did
        self._processes = ProcessWatch()
        self._virtual = None if virtual is None else VirtualCompanions(virtual, self._ctx, self._processes, cfg)
        self.loop_death = ""
        self._loop_ready = False  # the loop ticks (and so takes commands)
        self.on_event: Callable[[dict[str, object]], None] | None = None

    # ------------------------------------------------------------------------------------------ lifetime

    def __enter__(self) -> Rig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start everything; returns once the loop runs (raises `RigError` with the loop's reason if not)."""
        cfg = self.cfg
        self._shm = RigShm.create()
        try:
            if self._virtual is not None:
                cfg = self.cfg = with_can(cfg, self._virtual.start_hub())
            log.info("rig settings: %s", cfg.to_dict())
            for kind in self.kinds:  # packers ready before a profile arrives over Zenoh (its reply is timed)
                self._mailbox.packer(kind)
            self._mailbox.post(self._shm, self._first, wait=False)
            options = LoopOptions(
                kinds=self.kinds,
                can_log=self.logs.raw_can,
                test_hooks=self.test_hooks,
                parent_pid=os.getpid(),
                log_level=log.getEffectiveLevel(),
            )
            # not a daemon: the raw CAN recorder is a child of the loop process; the loop ends by itself when
            # this process is gone (it checks its parent)
            self._loop = self._ctx.Process(
                target=end_without_teardown, args=(loop_main, self._shm.name, cfg, options), name="rig-loop"
            )
            self._loop.start()
            self._processes.watch("rig loop", self._loop)
            if self._virtual is not None:
                self._virtual.spawn_actuator(self._first)  # imports while the loop loads its renderers
            self._wait_ready()
            self.info = self._shm.read_info() or {}
            rt = self.info.get("realtime", {})
            log.info("loop real-time settings applied: %s", ", ".join(rt.get("applied", [])) or "none")
            for refused in rt.get("refused", []):
                log.warning("loop real-time setting refused: %s", refused)
            names = TELEMETRY_BASE + tuple(self.info.get("signal_columns", ()))
            recorders = [SignalRecorder(p, names) for p in self.logs.signals]
            self._recording = RecordingPump(self._shm.telemetry.read, recorders).start()
            if self._virtual is not None:
                self._virtual.start_actuator(self._first)
        except BaseException:
            self.stop()
            raise

    @property
    def hub_port(self) -> int:
        """The virtual rig's hub port on 127.0.0.1 (0 for a rig on a real bus)."""
        return 0 if self._virtual is None else self._virtual.hub_port

    @property
    def actuator(self) -> VirtualActuatorProcess | None:
        """The virtual actuator's process (`runtime.virtual_actuator.VirtualActuatorProcess`), None if none runs."""
        return None if self._virtual is None else self._virtual.actuator

    def restart_actuator(self) -> None:
        """Start a new virtual actuator process on the same hub (after `actuator.kill()`, for fault tests)."""
        if self._virtual is None:
            raise RigError("not a virtual rig")
        self._virtual.restart_actuator(self._first)

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            st = self._shm.read_status() if self._shm is not None else None
            if st is not None and st["finished"]:
                raise RigError(f"rig loop did not start: {st['exit_text'] or 'unknown reason'}")
            if st is not None and st["ready"]:
                self._loop_ready = True
                return
            assert self._loop is not None
            if not self._loop.is_alive():
                raise RigError(f"rig loop process exited with code {self._loop.exitcode} during start-up")
            if time.monotonic() > deadline:
                raise RigError(f"rig loop not ready within {self.start_timeout_s:g} s")
            self._loop.join(0.05)

    def check_processes(self) -> str:
        """Notice the death of a rig process (`poll()` calls it): the first one noticed is a FAULT with its reason
        (the loop is told; a dead loop is the rig's FAULT itself, `summary()` says so). The new deaths' reasons
        ("" when none); all of them stay in `process_exits`."""
        new = self._processes.check()
        for name, reason in new:
            if name == "rig loop":
                self.loop_death = reason
            elif self._shm is not None and self.loop_alive:
                self._shm.send_command(CMD_PROCESS_DIED, text=reason)
        return "; ".join(reason for _, reason in new)

    @property
    def pids(self) -> dict[str, int]:
        """Process ids of the rig's processes that were started (name -> pid)."""
        hub = None if self._virtual is None else self._virtual.hub
        procs = {"socketcand hub": hub, "rig loop": self._loop, "virtual actuator": self.actuator}
        return {name: p.pid for name, p in procs.items() if p is not None and p.pid is not None}

    @property
    def dead_processes(self) -> dict[str, str]:
        """The rig's processes dead now (name -> how it ended), as far as the last `poll()` saw."""
        return dict(self._processes.dead)

    @property
    def process_exits(self) -> list[str]:
        """Deaths of the rig's processes, in words, in the order noticed."""
        return list(self._processes.exits)

    @property
    def process_fault(self) -> str:
        """The first death of a rig process noticed since all of them last ran ("" while all run)."""
        return self._processes.fault

    def stop(self, timeout_s: float = 10.0) -> None:
        """TERMINATION (ramp down, disable), then stop the processes and release the shared memory. Bounded:
        each process gets `timeout_s` (the loop) or 5 s to end by itself, then it is terminated and killed."""
        shm = self._shm
        if shm is not None:
            self.check_processes()
        self._processes.clear()  # from here on the processes end on purpose
        if self._loop is not None and self._loop.pid is not None and self._loop.is_alive() and shm is not None:
            shm.send_command(CMD_STOP, text="rig stopped")
            # one that never ticked takes no command
            end_process(self._loop, "rig loop", timeout_s if self._loop_ready else 0.0)
        if shm is not None:
            self.poll()
            self.final_status = shm.read_status()
        if self._virtual is not None:
            if self._virtual.actuator is not None:
                self.actuator_final = self._virtual.actuator_snapshot()
            self._virtual.stop_actuator()
            self._virtual.stop_hub()
        if self._recording is not None:
            self._recording.close()
            self.recording_lost, self.recording_error = self._recording.lost, self._recording.error
            self._recording = None
        if shm is not None:
            shm.close()
            self._shm = None

    @property
    def loop_alive(self) -> bool:
        return self._loop is not None and self._loop.is_alive()

    @property
    def shm(self) -> RigShm:
        if self._shm is None:
            raise RigError("the rig is not running")
        return self._shm

    # ------------------------------------------------------------------------------------------ RigBackend

    def load_profile(self, profile: Profile, crossfade_s: float = 0.0) -> None:
        """Hand a validated profile to the loop and wait (bounded) for its acknowledgement; it crossfades.
        Refused while the rig is in FAULT (the reason says so and how to reset): a profile takes effect on a
        rig that renders, never silently after a later reset."""
        self._refuse_in_fault()
        self._mailbox.post(self.shm, profile, wait=True, crossfade_s=crossfade_s)

    def _refuse_in_fault(self) -> None:
        st = self.shm.read_status()
        if st is not None and st["state_name"] == "FAULT":
            why = f" ({st['fault_text']})" if st["fault_text"] else ""
            raise RigError(f"the rig is in FAULT{why}: reset it first (shiftfeel reset --rig ID)")

    def set_params(self, updates: dict[str, object]) -> Profile:
        """Apply `{dotted name: value}` to the active profile and load the result (same kind: new data only)."""
        active = self._mailbox.active
        if active is None:
            raise RigError("no active profile to change")
        self._refuse_in_fault()
        profile = active.with_values(updates, where="params")
        self.load_profile(profile)
        return profile

    def active_profile(self) -> Profile | None:
        return self._mailbox.active

    def status(self) -> dict:
        """The Zenoh status body: state, active profile, faults, flat loop statistics."""
        st = self.shm.read_status() if self._shm is not None else None
        active = self._mailbox.active
        return status_body(st, None if active is None else wire.ActiveProfile.of(active).to_dict())

    def read_telemetry(self) -> np.ndarray:
        """Records since the previous call as `wire.TELEMETRY_DTYPE` (for the Zenoh node)."""
        recs, self._tel_cursor, lost = self.shm.telemetry.read(self._tel_cursor)
        self.lost_records += lost
        return to_wire(recs["seq"], recs["data"], self._signal_index())

    def estop(self, reason: str) -> None:
        self.shm.send_command(CMD_ESTOP, text=reason)

    # ------------------------------------------------------------------------------------------ more controls

    def fault_reset(self) -> int:
        """Explicit fault reset, not waited for: the loop leaves FAULT through SETUP and INIT (only this
        re-enables) when the cause is gone. The command's sequence number (its answer: `reset_answer`)."""
        return self.shm.send_command(CMD_FAULT_RESET, text="fault reset")

    def reset_fault(self, timeout_s: float = RESET_TIMEOUT_S) -> str:
        """Clear a latched FAULT once its cause is gone, through SETUP and INIT with the ramp-in: the loop's
        answer, in words. Raises `RigError` with the reason when it refuses (not in FAULT, the cause remains,
        a process of the rig is dead) or does not answer within `timeout_s`."""
        self.check_processes()
        dead_now = self._processes.dead
        dead = [name for name in dead_now if name != "rig loop"]
        if dead_now:
            raise RigError(f"reset refused: {dead_now[dead[0] if dead else 'rig loop']}; restart the rig")
        seq = self.fault_reset()
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            for ev in reversed(self._events):
                if ev["event"] == "reset" and int(ev["a"]) == seq:
                    if int(ev["b"]):
                        return f"FAULT cleared ({ev['text']}); SETUP, then INIT with the ramp-in"
                    raise RigError(f"reset refused: {ev['text']}")
            if not self.loop_alive:
                raise RigError("reset refused: the rig loop is not running")
            if time.monotonic() > deadline:
                raise RigError(f"the rig loop did not answer the reset within {timeout_s:g} s")
            time.sleep(0.002)  # polling shared memory for the loop's answer, bounded above

    def inject_nan(self) -> None:
        """Test hook: the active renderer's next tick returns NaN (refused by a loop without test hooks)."""
        self.shm.send_command(CMD_INJECT_NAN)

    def read_status(self) -> dict[str, object]:
        st = self.shm.read_status()
        if st is None:
            raise RigError("the rig status stayed busy")
        return st

    def wait_for(self, predicate: Callable[[dict[str, object]], bool], timeout_s: float, what: str) -> dict:
        """Poll the status (and record telemetry) until `predicate(status)`; raises `RigError` after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.read_status()
            self.poll()  # after the status: every event the loop emitted before it is in `events` on return
            if predicate(st):
                return st
            if not self.loop_alive:
                raise RigError(f"the rig loop ended while waiting for {what}")
            if time.monotonic() > deadline:
                why = f": {st['fault_text']}" if st["state_name"] == "FAULT" and st["fault_text"] else ""
                raise RigError(f"timed out after {timeout_s:g} s waiting for {what} (state {st['state_name']}{why})")
            time.sleep(0.01)

    def _signal_index(self) -> dict[str, int]:
        cols = self.info.get("signal_columns", ())
        return {n: len(TELEMETRY_BASE) + i for i, n in enumerate(cols)}

    def poll(self) -> None:
        """Notice dead processes and move new events to `events` (call every few 10 ms: a death is a FAULT within
        one call's interval). The signal recording runs on its own (`RecordingPump`)."""
        if self._shm is None:
            return
        if self._processes.watching:
            self.check_processes()
        recs, self._event_cursor, _ = self._shm.events.read(self._event_cursor)
        for rec in recs:
            ev = event_dict(rec)
            if ev["event"] == "state":
                ev["from"], ev["to"] = RIG_STATES[int(ev["a"])], RIG_STATES[int(ev["b"])]
                log.info("rig state %s -> %s: %s", ev["from"], ev["to"], ev["text"])
            elif ev["event"] == "shift":
                ev["gear"] = gear_name(int(ev["b"]))
            self._events.append(ev)
            if self.on_event is not None:
                self.on_event(ev)

    @property
    def events(self) -> list[dict[str, object]]:
        return list(self._events)

    def telemetry(self, since: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
        """Raw telemetry from sequence number `since`: (seq (n,), data (n, width), next cursor)."""
        recs, cursor, _ = self.shm.telemetry.read(since)
        return recs["seq"], recs["data"], cursor

    def column(self, name: str) -> int:
        """Index of a telemetry column (base column or model signal)."""
        if name in TELEMETRY_COLUMNS:
            return TELEMETRY_COLUMNS[name]
        return self._signal_index()[name]

    # ------------------------------------------------------------------------------------------ summary

    def summary(self) -> dict[str, object]:
        """The JSON summary of the run (after `stop()`, from the final status)."""
        st = self.final_status or (self._shm.read_status() if self._shm is not None else None)
        if st is None:
            raise RigError("no status to summarise")
        out = summary(st, self._events, self.info.get("realtime", {}))
        with_process_exits(out, self._processes.exits, self.process_fault, bool(self.loop_death))
        if self.logs.signals:
            out["recording_lost_ticks"] = self.recording_lost
            if self.recording_error:
                out["recording_error"] = self.recording_error
        if self.actuator_final:
            out["driver"] = self.actuator_final
        return out
