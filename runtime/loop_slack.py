"""The loop's housekeeping, mixed into `runtime.rig_loop.RigLoop`: what runs in the slack before a deadline,
never in the middle of a tick (the scheduler calls `_warm` and `_idle` while it waits).

The renderer's warm-up tick (`_warm`), the status block with its percentiles (`publish_status`),
generation-0 garbage collection and the check that the supervisor still lives (`_idle`).
"""

from __future__ import annotations

import os

from .shm import KINDS, STATUS_FLOAT_INDEX, STATUS_INT_INDEX

PARENT_CHECK_PERIOD_S = 0.1
HOUSEKEEPING_MIN_SLACK_S = 1.5e-4
PERCENTILE_PERIOD_S = 0.25
WARM_SLEEP_MARGIN_S = 1e-4  # the sleep ends this long before a warm-up's start (it covers the sleep's overshoot)
MAX_WARM_FRACTION = 0.4  # of the period: the most the sleep is shortened for a warm-up (RT throttling: see _warm)


class LoopSlack:
    """The slack work of `RigLoop` (a mixin: it uses the loop's scheduler, slots, statistics and status)."""

    def _warm(self, remaining_s: float) -> None:
        """A tick of the active renderer on its current inputs, result discarded, started its lead before the
        deadline (`WarmUpLead`; it spins until then, as the scheduler would): the next tick's renderer call finds
        its code and data in the caches (tests/benchmarks/runtime.py measures the tick cost with and without).
        The scheduler's next sleep ends `WARM_SLEEP_MARGIN_S` before that start; skipped when less time is left
        than the lead (a sleep that overshot). The sleep is never shortened by more than `MAX_WARM_FRACTION`
        of the period: a SCHED_FIFO loop that spins more than the kernel's RT share of a CPU
        (sched_rt_runtime_us, 95 %) is stopped for the rest of each second (tens of overruns a second)."""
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
            "pid": os.getpid(),
            "ready": 1,
            "finished": int(self.finished),
            "state": int(self.sm.state),
            "fault_code": int(self.sm.fault_code),
            "kind": KINDS.index(self.active.kind),
            "ticks": self.sched.ticks,
            "overruns": self.sched.overruns,
            "faults": self.sm.faults,
            "state_changes": len(self.sm.transitions),
            "shifts_completed": self.shifts_completed,
            "gear": self.gear,
            "mailbox_applied": self.mailbox_applied,
            "mailbox_rejected": self.mailbox_rejected,
            "commands_done": self.commands_done,
            "bad_crc": bad.crc,
            "bad_counter": bad.counter,
            "bad_unknown_id": bad.unknown_id,
            "bad_length": bad.length,
            "bad_decode": bad.decode,
            "bad_other": sum(bad.extra.values()),
            "gc_collections": self.gc.collections,
            "clamped_ticks": self.clamped_ticks,
            "can_errors": self.can_errors,
            "warm_ups": sum(t.count for t in self.warm_lead.values()),
            "warm_ups_late": sum(t.late for t in self.warm_lead.values()),
            "implausible_feedback": self.plausibility.implausible,
        }
        for name, v in values_i.items():
            ints[STATUS_INT_INDEX[name]] = v
        values_f = {
            "time_s": now,
            "state_since_s": self.sm.since_s,
            "max_command_force_N": self.max_force,
            "feedback_age_s": min(self.watchdog.age(now), 1e9),
            "lateness_max_us": self.lateness.max_s * 1e6,
            "compute_max_us": self.compute.max_s * 1e6,
        }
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
            floats[STATUS_FLOAT_INDEX[name]] = v
        self.status.set_text("exit_text", self.exit_text)
        self.status.publish()
