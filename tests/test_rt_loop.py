"""The scheduler: absolute deadlines, skipped (never bursting) overruns, statistics, real-time settings."""

from __future__ import annotations

import gc
import time

import numpy as np
import pytest

from runtime.rt_loop import GcControl, LatencyHistogram, Scheduler, WarmUpLead, apply_realtime


class FakeClock:
    """A clock that only moves when the scheduler sleeps or spins, or when the test says so."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def clock(self) -> float:
        self.now += 1e-6  # every reading costs a microsecond, so spinning terminates
        return self.now

    def sleep(self, s: float) -> None:
        self.sleeps.append(s)
        self.now += s


def test_deadlines_are_absolute_and_do_not_drift():
    fc = FakeClock()
    s = Scheduler(1e-3, spin_s=2e-4, clock=fc.clock, sleep=fc.sleep)
    s.start()
    t0 = s.deadline_s
    for k in range(1, 1001):
        fc.now += 3e-4  # work of the tick
        assert s.wait() == 1
        assert s.deadline_s == pytest.approx(t0 + k * 1e-3, abs=1e-9)
        assert 0.0 <= s.lateness_s < 5e-6
    assert s.overruns == 0
    # it slept until the spin window and spun the rest
    assert all(x == pytest.approx(1e-3 - 3e-4 - 2e-4, abs=1e-5) for x in fc.sleeps[1:])


def test_overrun_is_skipped_counted_and_reported_as_elapsed_periods():
    fc = FakeClock()
    s = Scheduler(1e-3, spin_s=2e-4, clock=fc.clock, sleep=fc.sleep)
    s.start()
    t0 = s.deadline_s
    assert s.wait() == 1
    fc.now += 3.5e-3  # a 3.5 ms stall inside tick 1: deadlines 2, 3 and 4 have passed
    elapsed = s.wait()
    assert elapsed == 3  # ticks at deadline 1 and 4; deadlines 2 and 3 skipped
    assert s.overruns == 2
    assert s.deadline_s == pytest.approx(t0 + 4e-3, abs=1e-9)
    assert s.lateness_s == pytest.approx(0.5e-3, abs=1e-5)
    # no burst: the next tick waits for the next deadline again
    before = fc.now
    assert s.wait() == 1
    assert fc.now - before > 4e-4
    assert s.deadline_s == pytest.approx(t0 + 5e-3, abs=1e-9)


def test_warm_hook_runs_once_after_the_sleep_with_the_time_left():
    fc = FakeClock()
    s = Scheduler(1e-3, spin_s=3e-4, clock=fc.clock, sleep=fc.sleep)
    calls: list[tuple[int, float]] = []

    def warm(remaining_s: float) -> None:
        calls.append((len(fc.sleeps), remaining_s))  # (sleeps so far, time left)
        fc.now += 1e-4  # the warm-up's own cost

    s.warm = warm
    s.start()
    fc.now += 3e-4
    assert s.wait() == 1
    assert len(calls) == 1 and calls[0][0] == 1  # after the sleep, in the spin window
    assert calls[0][1] == pytest.approx(3e-4, abs=1e-5)
    assert 0.0 <= s.lateness_s < 5e-6  # it still wakes at the deadline
    fc.now += 1.2e-3  # a tick that ran past the next deadline: no time left, no warm-up
    assert s.wait() == 1 and s.lateness_s > 1e-4
    assert len(calls) == 1


def test_sleep_ends_early_enough_for_the_warm_up():
    fc = FakeClock()
    s = Scheduler(1e-3, spin_s=3e-4, clock=fc.clock, sleep=fc.sleep)
    seen: list[float] = []
    s.warm = lambda remaining_s: seen.append(remaining_s)
    s.start()
    s.warm_s = 4.5e-4  # a warm-up lead and its sleep margin, longer than the spin
    assert s.wait() == 1
    assert seen[-1] == pytest.approx(4.5e-4, abs=3e-6)
    s.warm_s = 1e-4  # shorter than the spin: the spin wins
    assert s.wait() == 1
    assert seen[-1] == pytest.approx(3e-4, abs=3e-6)
    s.warm = None  # no warm hook: warm_s is ignored
    s.warm_s = 9e-4
    assert s.wait() == 1
    assert fc.sleeps[-1] == pytest.approx(7e-4, abs=3e-6)


def test_warm_up_lead_is_a_high_quantile_of_its_cost_plus_the_guard():
    timing = WarmUpLead(quantile=99.9, min_samples=1000, margin=2.0, guard_s=2e-5, prior_s=1e-4)
    assert timing.lead_s == pytest.approx(2e-4 + 2e-5)  # nothing known: the prior, with the margin
    for _ in range(10):
        timing.add(100e-6, late=False)
    timing.refresh()  # too few samples for the quantile: twice the mean
    assert timing.lead_s == pytest.approx(2e-4 + 2e-5)
    # a wide spread, as on a shared machine: 99.5 % cost 60 us, 0.5 % 400 us (late)
    for i in range(1990):
        slow = i % 200 == 0
        timing.add(400e-6 if slow else 60e-6, late=slow)
    timing.refresh()
    # the p99.9 falls among the slow 0.5 %: the upper edge of its bin (a p99 lead would let them all end late)
    assert timing.lead_s == pytest.approx(401e-6 + 2e-5)
    assert timing.costs.percentile_us(99.0) == 61.0
    assert (timing.count, timing.late) == (2000, 10)


def test_warm_up_lead_comes_down_from_the_ticks_calls_while_warm_ups_do_not_fit():
    timing = WarmUpLead(quantile=99.9, min_samples=1000, margin=2.0, guard_s=2e-5)
    timing.add(300e-6, late=False)  # one slow warm-up: a 620 us lead, which no sleep leaves room for
    assert timing.lead_s == pytest.approx(620e-6)
    for _ in range(2000):  # the ticks' own (cold) calls while the warm-ups are skipped
        timing.observe(60e-6)
    timing.refresh()
    assert timing.lead_s == pytest.approx(61e-6 + 2e-5)
    assert (timing.count, timing.late) == (1, 0)  # observed calls are not warm-ups


def test_warm_up_lead_forgets_a_bad_spell_after_two_windows():
    timing = WarmUpLead(quantile=99.9, min_samples=100, guard_s=0.0, window=1000)
    for i in range(1000):  # a spell: 1 % of the calls stalled for 5 ms
        timing.add(5e-3 if i % 100 == 0 else 60e-6, late=i % 100 == 0)
    timing.refresh()
    assert timing.lead_s == pytest.approx(5e-3, rel=0.01)
    for _ in range(2):  # two quiet windows later the spell has left the quantile
        for _ in range(1000):
            timing.observe(60e-6)
        timing.refresh()
    assert timing.lead_s == pytest.approx(61e-6)


def test_stall_while_sleeping_is_skipped_too():
    fc = FakeClock()
    s = Scheduler(1e-3, spin_s=2e-4, clock=fc.clock, sleep=lambda x: setattr(fc, "now", fc.now + x + 2.2e-3))
    s.start()
    t0 = s.deadline_s
    assert s.wait() == 3  # woke 2.2 ms late: the deadline it slept for and the next are behind it
    assert s.overruns == 2
    assert s.deadline_s == pytest.approx(t0 + 3e-3, abs=1e-9)


def test_real_clock_holds_a_short_run():
    s = Scheduler(1e-3, spin_s=3e-4)
    h = LatencyHistogram()
    s.start()
    t0 = time.perf_counter()
    for _ in range(50):
        s.wait()
        h.add(s.lateness_s)
    took = time.perf_counter() - t0
    assert s.ticks == 50
    # 50 periods plus whatever this (shared, stalling) machine skipped
    assert took == pytest.approx((50 + s.overruns) * 1e-3, abs=2e-3)


def test_histogram_percentiles_and_overflow():
    h = LatencyHistogram(max_us=1000)
    for us in range(1, 101):
        h.add(us * 1e-6 - 1e-9)
    assert h.percentile_us(50) == 50.0
    assert h.percentile_us(99) == 99.0
    h.add(0.5)  # 500 ms lands in the overflow bin, the maximum stays exact
    s = h.summary()
    assert s["count"] == 101
    assert s["max"] == pytest.approx(5e5)
    assert h.percentile_us(100) == pytest.approx(5e5)
    h.reset()
    assert h.summary()["count"] == 0 and h.percentile_us(99) == 0.0


def test_histogram_add_does_not_grow_memory():
    h = LatencyHistogram()
    h.add(1e-5)
    before = h.counts.nbytes
    for v in np.random.default_rng(0).uniform(0, 0.05, 10_000):
        h.add(float(v))
    assert h.counts.nbytes == before and h.count == 10_001


def test_gc_control_collects_only_in_slack():
    g = GcControl(threshold=10, budget_s=4e-4)
    try:
        g.freeze()
        assert not gc.isenabled()
        junk = [[i] for i in range(100)]
        g.in_slack(1e-4)  # not enough slack
        assert g.collections == 0
        g.in_slack(8e-4)
        assert g.collections == 1
        del junk
    finally:
        GcControl.restore()
    assert gc.isenabled()


def test_apply_realtime_reports_every_setting():
    # priority 0 and no memory lock: nothing that would change how this test process is scheduled
    report = apply_realtime(0, False, None)
    assert not any("SCHED_FIFO" in x for x in report.applied + report.refused)
    assert report.as_dict().keys() == {"applied", "refused"}
    assert len(report.applied) + len(report.refused) == 1  # timer slack, applied or refused with a reason
    bad = apply_realtime(0, False, 10_000)
    assert any("CPU 10000 is not in the allowed set" in r for r in bad.refused)


_LATENCY_CHILD = """
import json, struct
from runtime.rt_loop import apply_realtime
report = apply_realtime(0, False, None, wakeup_latency_us=7)
held = None
if any("wake-up latency" in a for a in report.applied):
    with open("/dev/cpu_dma_latency", "rb") as f:
        held = struct.unpack("i", f.read(4))[0]
print(json.dumps({**report.as_dict(), "held": held}))
"""


def _child_report(code: str) -> dict:
    """The JSON line a child Python process running `code` prints (from the repository root; at most 60 s)."""
    import json
    import subprocess
    import sys
    from pathlib import Path

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                         cwd=Path(__file__).resolve().parents[1], check=True).stdout  # fmt: skip
    return json.loads(out)


def test_wakeup_latency_request_is_held_while_the_process_lives_or_refused_with_a_reason():
    """In a child process: the request is machine-wide and lasts as long as the process that holds it."""
    got = _child_report(_LATENCY_CHILD)
    if "CPU wake-up latency at most 7 us (PM QoS)" in got["applied"]:
        assert got["held"] <= 7  # the kernel's aggregate: the strictest request of all processes
    else:
        assert any(r.startswith("CPU wake-up latency: /dev/cpu_dma_latency: ") for r in got["refused"]), got


def test_period_must_be_positive():
    with pytest.raises(ValueError, match="period_s"):
        Scheduler(0.0)


_LOCK_ORDER_CHILD = """
import json, os
from runtime import rt_loop
real = rt_loop._libc()
seen = []

class Libc:  # the real libc; its mlockall notes the caller's scheduling policy first
    def __getattr__(self, name):
        return getattr(real, name)

    def mlockall(self, flags):
        seen.append(os.sched_getscheduler(0))
        return real.mlockall(flags)

rt_loop._libc = lambda: Libc()
report = rt_loop.apply_realtime(1, True, None)
print(json.dumps({**report.as_dict(), "fifo_at_mlockall": seen == [os.SCHED_FIFO], "calls": len(seen)}))
"""


def test_memory_is_locked_before_the_loop_takes_sched_fifo():
    """In a child process (SCHED_FIFO priority 1 and a locked memory for a moment): `mlockall` faults in the whole
    address space, 0.2 s and more of kernel time for a loop with JAX loaded; at SCHED_FIFO that is taken from
    every other real-time loop on the CPU (another rig's loop starved past its drive's 0.25 s command watchdog:
    "drive reports FAULT (COMMAND_TIMEOUT)"). So it runs while the process is still at its normal policy."""
    got = _child_report(_LOCK_ORDER_CHILD)
    assert got["calls"] == 1, got
    if "SCHED_FIFO priority 1" not in got["applied"]:
        pytest.skip(f"SCHED_FIFO is not permitted here, so the order cannot show: {got['refused']}")
    assert not got["fifo_at_mlockall"], got
