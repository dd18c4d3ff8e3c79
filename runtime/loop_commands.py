"""The loop's inputs from the supervisor, mixed into `runtime.rig_loop.RigLoop`: the mailbox (a new profile or
parameter set) and the command ring (E-stop, fault reset, stop, a process death, test hooks).

**Profile changes.** A mailbox message of an already compiled kind is new data only: its packed vector is
checked (kind, size, finite values) and becomes the active renderer's parameters. While the lever is being
rendered (INIT, RUNNING) the old and the new renderer both tick and the output crossfades
(`runtime.safety.OutputStage`); a message that arrives during a crossfade waits until it ends (the mailbox
holds the latest value). A new profile of the same kind continues the model state (the mechanism keeps its
configuration, e.g. the engaged gear); another kind starts from its initial state. The drive renders the active
profile's knob mass (`Control.RenderedMass_*`, sent again when a new profile changes it), as the offline
simulation's knob does: the renderer gives the mechanism's force, the hand also feels the knob's inertia.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from profiles.rig_state import RigState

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
    KINDS,
)
from .shm_blocks import MailboxMessage
from .states import FaultCode


class NanInjector:
    """Test hook (chosen at start-up, never in a production loop): the renderer it wraps, whose next tick once
    `armed` returns a NaN command, as a diverging model would (one tick, then it is disarmed). Every other
    attribute is the renderer's own."""

    def __init__(self, renderer: Any):
        self.renderer = renderer
        self.armed = False

    def __getattr__(self, name: str) -> Any:
        return getattr(self.renderer, name)

    def tick(
        self, packed: np.ndarray, state: np.ndarray, lever: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        state, command, signals = self.renderer.tick(packed, state, lever)
        if self.armed:
            self.armed = False
            command = np.full_like(command, np.nan)
        return state, command, signals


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


class LoopCommands:
    """The mailbox and command handling of `RigLoop` (a mixin: it uses the loop's slots, state logic and status)."""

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
