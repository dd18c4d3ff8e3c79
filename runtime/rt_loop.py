"""The real-time scheduler of the rig loop: absolute deadlines, sleep then spin, skipped overruns.

Each tick has an absolute deadline `d[k+1] = d[k] + period_s` (no drift: the period is never measured from
"now"). `Scheduler.wait()` sleeps until `spin_s` before the deadline and busy-waits the rest, because
`time.sleep` on this kind of machine wakes 50-100 us late (timer slack, hypervisor) while the spin is
accurate to a microsecond.

**Overruns.** When the loop wakes (or finds itself, after a long tick) one full period or more past a
deadline, the deadlines in between are *skipped*, never caught up with a burst of back-to-back ticks: they
are counted in `Scheduler.overruns`, and `wait()` returns how many periods have elapsed since the previous
tick, so the caller can advance its physics by that much (clamped; see `runtime/loop_process.py`).

**Statistics.** `LatencyHistogram` keeps lateness and compute times in a fixed array of 1 us bins (no
allocation per sample); percentiles come from its cumulative sum.

**Real-time settings.** `apply_realtime()` tries SCHED_FIFO, `mlockall`, CPU pinning, a 1 ns timer slack and a
CPU wake-up latency request (PM QoS, `/dev/cpu_dma_latency`, as `cyclictest` holds it) for the calling thread,
and reports what it applied and what the system refused, and why. The latency request keeps the CPUs out of
idle states that take longer to leave than it allows (0: none, the idle CPUs poll): a tick after a sleep in a
deep idle state starts with cold caches and costs up to twice a tick after a busy wait (docs/performance.md,
"Runtime"). `pin_process()` pins the process to the loop's CPU before JAX starts: XLA sizes its CPU thread
pool by the CPUs a process may run on when it creates its runtime, and a renderer tick handed between threads
on different CPUs costs several times the tick itself (tests/benchmarks/render.py).

**Garbage collection.** `GcControl` freezes everything allocated at start-up (`gc.freeze()`), disables the
automatic collector, and runs a generation-0 collection only in the slack of a tick (when enough time is left
before the next deadline), so a collection never lands in the middle of a tick.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import errno
import gc
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

_PR_SET_TIMERSLACK = 29
_CPU_LATENCY_DEVICE = "/dev/cpu_dma_latency"
_latency_requests: list[int] = []  # open descriptors: a PM QoS request lasts while its file is open
_MCL_CURRENT = 1
_MCL_FUTURE = 2


class LatencyHistogram:
    """Durations in 1 us bins from 0 to `max_us`; longer ones land in the last bin (the exact maximum is kept).

    `add()` does no allocation beyond Python's own float arithmetic, so it may run every tick.
    """

    def __init__(self, max_us: int = 20_000):
        self.max_us = int(max_us)
        self.counts = np.zeros(self.max_us + 1, dtype=np.int64)
        self.count = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def add(self, value_s: float) -> None:
        """Record one duration, s (negative values count as 0)."""
        us = int(value_s * 1e6)
        if us < 0:
            us = 0
        elif us > self.max_us:
            us = self.max_us
        self.counts[us] += 1
        self.count += 1
        self.sum_s += value_s
        if value_s > self.max_s:
            self.max_s = value_s

    def clear(self) -> None:
        """Forget every sample (no allocation)."""
        self.counts[:] = 0
        self.count = 0
        self.max_s = 0.0
        self.sum_s = 0.0

    def set_sum(self, a: LatencyHistogram, b: LatencyHistogram) -> None:
        """Become the union of `a` and `b` (same bins; no allocation)."""
        np.add(a.counts, b.counts, out=self.counts)
        self.count = a.count + b.count
        self.max_s = max(a.max_s, b.max_s)
        self.sum_s = a.sum_s + b.sum_s

    def percentile_us(self, q: float) -> float:
        """The q-th percentile (0..100), us, at 1 us resolution (upper edge of its bin); 0 when empty."""
        return self.percentiles_us((q,))[0]

    def percentiles_us(self, qs: tuple[float, ...]) -> tuple[float, ...]:
        """Several percentiles from one cumulative sum (about 20 us for the default 20001 bins)."""
        if self.count == 0:
            return tuple(0.0 for _ in qs)
        cum = np.cumsum(self.counts)
        out = []
        for q in qs:
            rank = max(1, int(np.ceil(self.count * q / 100.0)))
            idx = int(np.searchsorted(cum, rank))
            out.append(float(idx + 1) if idx < self.max_us else self.max_s * 1e6)
        return tuple(out)

    def summary(self) -> dict[str, float]:
        """`{p50, p99, max, mean}` in us and the sample `count`."""
        p50, p99 = self.percentiles_us((50.0, 99.0))
        return {
            "p50": p50,
            "p99": p99,
            "max": round(self.max_s * 1e6, 1),
            "mean": round(self.sum_s / self.count * 1e6, 1) if self.count else 0.0,
            "count": self.count,
        }

    def reset(self) -> None:
        self.counts[:] = 0
        self.count = 0
        self.max_s = 0.0
        self.sum_s = 0.0


class Scheduler:
    """Absolute-deadline periodic clock with sleep-then-spin waiting and skipped overruns.

    **Arguments:**

    - `period_s`: tick period, s (1e-3 for 1 kHz).
    - `spin_s`: how long before the deadline to stop sleeping and busy-wait, s. Choose it above the
      machine's usual sleep overshoot (measure with `shiftfeel rig --self-test`); 0.2-0.5 ms is typical,
      larger costs CPU, smaller costs lateness.
    - `clock`, `sleep`: injectable for tests; `time.perf_counter` is CLOCK_MONOTONIC, shared by all
      processes of the machine.

    After `start()`, each `wait()` returns at the next deadline and gives the number of periods elapsed since
    the previous tick (1 on time, 1 + skipped otherwise). `deadline_s` is the deadline of the tick now
    running, `tick_start_s` when it actually started, `lateness_s` the difference.

    Hooks: `idle(remaining_s)` runs before the sleep (housekeeping in the slack); `warm(remaining_s)` once
    after it, at the start of the spin: work that brings the next tick's code and data back into the caches
    that the sleep let other processes (and, on a VM, other guests) take, if it fits in `remaining_s`.
    `warm_s`, s: how long before the deadline that work needs the sleep to end (its lead and a margin for
    the sleep's overshoot); the sleep ends the longer of `spin_s` and `warm_s` before the deadline.
    """

    def __init__(
        self,
        period_s: float,
        spin_s: float = 3e-4,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ):
        if not period_s > 0:
            raise ValueError(f"period_s must be positive, got {period_s}")
        self.period_s = float(period_s)
        self.spin_s = max(0.0, float(spin_s))
        self._clock = clock
        self._sleep = sleep
        self.deadline_s = 0.0
        self.tick_start_s = 0.0
        self.lateness_s = 0.0
        self.ticks = 0
        self.overruns = 0
        self.idle: Callable[[float], None] | None = None
        self.warm: Callable[[float], None] | None = None
        self.warm_s = 0.0

    def start(self, now_s: float | None = None) -> None:
        """Make `now_s` (default: the clock) the deadline of tick 0; the first `wait()` returns a period later."""
        self.deadline_s = self._clock() if now_s is None else now_s
        self.tick_start_s = self.deadline_s
        self.lateness_s = 0.0

    def wait(self) -> int:
        """Wait for the next deadline; the number of periods elapsed since the previous tick (>= 1)."""
        period = self.period_s
        target = self.deadline_s + period
        now = self._clock()
        if now < target:
            if self.idle is not None:
                self.idle(target - now)
                now = self._clock()
            remaining = target - now
            wake = max(self.spin_s, self.warm_s) if self.warm is not None else self.spin_s
            if remaining > wake:
                self._sleep(remaining - wake)
            now = self._clock()
            if self.warm is not None and now < target:
                self.warm(target - now)
                now = self._clock()
            while now < target:
                now = self._clock()
        skipped = int((now - target) / period)
        if skipped:
            target += skipped * period
            self.overruns += skipped
        self.deadline_s = target
        self.tick_start_s = now
        self.lateness_s = now - target
        self.ticks += 1
        return 1 + skipped


class WarmUpLead:
    """How long before a deadline a warm-up call (`Scheduler.warm`) must start so that it ends `guard_s` before it.

    The lead is the `quantile` of the cost of a cold call (one after the sleep) plus `guard_s` (the return to
    the scheduler's clock read, which is the tick's start): the warm-up is the last work before a tick, so
    each one that ends late makes its tick late, and the p99 of the loop's lateness stays the machine's only
    if far fewer than 1 % do. Costs come from the warm-ups (`add`) and, when a warm-up was skipped because
    its lead did not fit, from the tick's own call, then the cold one (`observe`). The quantile is taken over
    the last one or two `window` costs, so a lead that grew in a bad spell of stalls (which puts the p99.9 at
    many ms and stops the warm-ups) comes down again after it. Until `min_samples` costs are known the lead is
    `margin` times their mean (`prior_s` before the first). The p99.9 lets few warm-ups end late, where a
    lead of 1.5 times the mean or the p99 lets 1-10 % do (docs/performance.md, "Runtime"). `refresh()`
    recomputes the quantile (a cumulative sum over the histogram, tens of us): call it in the slack, not in
    the spin.
    """

    def __init__(
        self,
        quantile: float = 99.9,
        min_samples: int = 1000,
        margin: float = 2.0,
        guard_s: float = 2e-5,
        prior_s: float = 1e-4,
        window: int = 10_000,
    ):
        self.quantile = quantile
        self.min_samples = min_samples
        self.margin = margin
        self.guard_s = guard_s
        self.prior_s = prior_s
        self.window = window
        self._current = LatencyHistogram()
        self._previous = LatencyHistogram()
        self.costs = LatencyHistogram()  # the costs the lead comes from (current and previous window)
        self._quantile_s = 0.0
        self.count = 0  # warm-ups run
        self.late = 0  # ... that ended after their deadline

    @property
    def lead_s(self) -> float:
        if self._quantile_s > 0.0:
            cost = self._quantile_s
        elif self._current.count:
            cost = self.margin * self._current.sum_s / self._current.count
        else:
            cost = self.margin * self.prior_s
        return cost + self.guard_s

    def add(self, cost_s: float, late: bool) -> None:
        """One warm-up's cost, s, and whether it ended after the deadline."""
        self._current.add(cost_s)
        self.count += 1
        self.late += late

    def observe(self, cost_s: float) -> None:
        """The cost, s, of a tick's call that had no warm-up before it: a cold call, as a warm-up is."""
        self._current.add(cost_s)

    def refresh(self) -> None:
        costs = self.costs
        costs.set_sum(self._current, self._previous)
        if costs.count >= self.min_samples:
            self._quantile_s = costs.percentile_us(self.quantile) * 1e-6
        if self._current.count >= self.window:
            self._current, self._previous = self._previous, self._current
            self._current.clear()


class GcControl:
    """Garbage collection kept out of the ticks.

    `freeze()` moves every object that exists after start-up into the permanent generation and disables the
    automatic collector. `in_slack(remaining_s)` (a `Scheduler.idle` hook) runs a generation-0 collection
    when more than `threshold` objects were allocated since the last one and at least `budget_s` is left
    before the next deadline; a generation-0 collection of a few hundred objects takes tens of us.
    """

    def __init__(self, threshold: int = 500, budget_s: float = 4e-4):
        self.threshold = threshold
        self.budget_s = budget_s
        self.collections = 0

    def freeze(self) -> None:
        gc.collect()
        gc.freeze()
        gc.disable()

    def in_slack(self, remaining_s: float) -> None:
        if remaining_s > self.budget_s and gc.get_count()[0] > self.threshold:
            gc.collect(0)
            self.collections += 1

    @staticmethod
    def restore() -> None:
        gc.unfreeze()
        gc.enable()


@dataclass
class RealtimeReport:
    """What `apply_realtime` applied and what was refused (each entry one line of text)."""

    applied: list[str] = field(default_factory=list)
    refused: list[str] = field(default_factory=list)

    def as_dict(self) -> dict[str, list[str]]:
        return {"applied": list(self.applied), "refused": list(self.refused)}


def _libc() -> ctypes.CDLL | None:
    name = ctypes.util.find_library("c")
    return ctypes.CDLL(name, use_errno=True) if name else None


def _hold_cpu_latency(us: int) -> str | None:
    """Request that no CPU takes longer than `us` microseconds to wake, until this process ends; None when held,
    else why not."""
    try:
        fd = os.open(_CPU_LATENCY_DEVICE, os.O_WRONLY)
    except OSError as e:
        return f"{_CPU_LATENCY_DEVICE}: {e.strerror}"
    try:
        os.write(fd, struct.pack("i", us))
    except OSError as e:
        os.close(fd)
        return f"{_CPU_LATENCY_DEVICE}: {e.strerror}"
    _latency_requests.append(fd)
    return None


def apply_realtime(
    priority: int, lock_memory: bool, cpu: int | None, all_threads: bool = False, wakeup_latency_us: int = -1
) -> RealtimeReport:
    """Try the real-time settings for the calling thread; report each as applied or refused with the reason.

    **Arguments:**

    - `priority`: SCHED_FIFO priority 1..99; 0 leaves the scheduler alone. Keep it below the kernel's
      interrupt threads (50 on PREEMPT_RT) unless the rig computer is dedicated; the kernel's RT throttling
      (`/proc/sys/kernel/sched_rt_runtime_us`) still leaves 5 % of each CPU to others.
    - `lock_memory`: `mlockall(MCL_CURRENT | MCL_FUTURE)`, so no page fault stalls a tick. It runs before the
      switch to SCHED_FIFO: it faults in the whole address space (a loop with JAX loaded: hundreds of MB, 0.2 s
      and more of kernel time), and at SCHED_FIFO that time is taken from every other real-time loop pinned
      to the same CPU at the same priority (a second rig's loop starved past its drive's command watchdog).
    - `cpu`: pin the thread to this CPU (an index in the allowed set); None leaves it unpinned.
    - `all_threads`: scheduler and CPU for every thread of the process, not only the caller: the loop waits
      for the XLA runtime's worker threads during a renderer tick, and a worker at normal priority on a busy
      machine would delay the real-time thread (priority inversion).
    - `wakeup_latency_us`: hold a PM QoS request that no CPU takes longer than this to wake (module docstring)
      for the rest of the process; -1 leaves the CPUs' idle states alone. It applies to every CPU of the
      machine (the kernel has no per-process request), as on a dedicated rig computer.
    """
    report = RealtimeReport()
    libc = _libc()
    if libc is not None and libc.prctl(_PR_SET_TIMERSLACK, 1, 0, 0, 0) == 0:
        report.applied.append("timer slack 1 ns")
    else:
        report.refused.append("timer slack: prctl(PR_SET_TIMERSLACK) not available")
    tids = [int(t) for t in os.listdir("/proc/self/task")] if all_threads else [0]
    which = f" ({len(tids)} threads)" if all_threads else ""
    if lock_memory:  # before SCHED_FIFO (see the docstring)
        if libc is None:
            report.refused.append("mlockall: libc not found")
        elif libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            report.applied.append("mlockall(MCL_CURRENT | MCL_FUTURE)")
        else:
            err = ctypes.get_errno()
            why = "not permitted or above RLIMIT_MEMLOCK" if err in (errno.EPERM, errno.ENOMEM) else os.strerror(err)
            report.refused.append(f"mlockall: {why}")
    if priority > 0:
        try:
            for tid in tids:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(int(priority)))
            report.applied.append(f"SCHED_FIFO priority {int(priority)}{which}")
        except PermissionError:
            report.refused.append("SCHED_FIFO: not permitted (needs CAP_SYS_NICE or an rtprio limit)")
        except OSError as e:
            report.refused.append(f"SCHED_FIFO priority {priority}: {e.strerror}")
    if wakeup_latency_us >= 0:
        why = _hold_cpu_latency(wakeup_latency_us)
        if why is None:
            report.applied.append(f"CPU wake-up latency at most {wakeup_latency_us} us (PM QoS)")
        else:
            report.refused.append(f"CPU wake-up latency: {why}")
    if cpu is not None:
        allowed = sorted(os.sched_getaffinity(0))
        if cpu not in allowed:
            report.refused.append(f"CPU pinning: CPU {cpu} is not in the allowed set {allowed}")
        else:
            try:
                for tid in tids:
                    os.sched_setaffinity(tid, {cpu})
                report.applied.append(f"pinned to CPU {cpu}{which}")
            except OSError as e:
                report.refused.append(f"CPU pinning to {cpu}: {e.strerror}")
    return report


def pin_process(cpu: int | None) -> str:
    """Pin the calling thread, and so every thread it starts later, to `cpu`; one line saying what happened.

    Call it before the first JAX computation of the process (see the module's docstring); None does nothing.
    """
    if cpu is None:
        return "not pinned"
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        return f"not pinned: CPU {cpu} is not in the allowed set {allowed}"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        return f"not pinned to CPU {cpu}: {e.strerror}"
    return f"pinned to CPU {cpu}"


def auto_cpu() -> int | None:
    """The CPU a rig loop pins to by default: the highest allowed one, or None on a single-CPU machine."""
    allowed = sorted(os.sched_getaffinity(0))
    return allowed[-1] if len(allowed) > 1 else None


PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with_parent(parent_pid: int, sig: int) -> bool:
    """Have the kernel send `sig` to this process when its parent dies (`PR_SET_PDEATHSIG`), and send it now
    when the parent is already gone (it may have died before the call: then `getppid()` is no longer
    `parent_pid`). True when the kernel took the request. Call it first thing in a child process of the rig:
    no process of the rig outlives the supervisor, even after a kill -9 of it. The kernel's parent is the
    *thread* that started the child: start the rig's processes from a thread that lives as long as the rig
    (the CLI's and the tests' main thread)."""
    libc = _libc()
    armed = libc is not None and libc.prctl(PR_SET_PDEATHSIG, sig, 0, 0, 0) == 0
    if parent_pid and os.getppid() != parent_pid:
        os.kill(os.getpid(), sig)
    return armed
