"""How often this machine takes the CPU away from a running program: a census of stalls, as rt-tests'
`hwlatdetect` takes one.

A child process with the rig loop's real-time settings (CPU, SCHED_FIFO, memory lock, wake-up latency
request) reads the monotonic clock back to back for `width_s` of every `window_s`, sleeping the rest so that
the kernel's RT throttling never cuts in, and records every gap of at least `threshold_us` between two
reads. A gap is time the process did not run: an interrupt or an SMI on a dedicated core (a few us), the
hypervisor descheduling the virtual CPU on a virtual machine (up to milliseconds). Back-to-back reads in
Python are 0.1-0.2 us apart, so gaps from 5 us up are seen.

No code on that CPU can run faster than these gaps allow: `tick_p99_floor_us(census, work_us)` replays the
recorded gaps under a computation of `work_us` started at random instants and gives its p99 duration, the
part of a tick's p99 that the machine alone sets.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .config import RigConfig
from .rt_loop import apply_realtime, auto_cpu

GAP_BUCKETS_US = (10, 50, 100, 500, 1000)
MAX_GAPS = 500_000


@dataclass(frozen=True)
class StallCensus:
    """Gaps recorded while spinning: `windows_ns` (w, 2) start and end of each spinning window,
    `gap_start_ns` and `gap_ns` (n,) each gap's start and length, all on `time.perf_counter_ns`."""

    windows_ns: np.ndarray
    gap_start_ns: np.ndarray
    gap_ns: np.ndarray
    threshold_us: float
    realtime: dict[str, list[str]]

    @property
    def sampled_s(self) -> float:
        return float(np.sum(self.windows_ns[:, 1] - self.windows_ns[:, 0])) * 1e-9

    def summary(self) -> dict[str, Any]:
        """Gaps per second of spinning, by least length; the fraction of the time lost in gaps; the longest."""
        sampled = max(self.sampled_s, 1e-9)
        gaps_us = self.gap_ns * 1e-3
        return {
            "sampled_s": round(self.sampled_s, 3),
            "gaps_per_s": {f">={b}us": round(float(np.sum(gaps_us >= b)) / sampled, 1) for b in GAP_BUCKETS_US},
            "lost_fraction": round(float(np.sum(self.gap_ns)) * 1e-9 / sampled, 4),
            "max_gap_us": round(float(gaps_us.max()), 1) if gaps_us.size else 0.0,
            "threshold_us": self.threshold_us,
        }


def _spin(
    conn: Any,
    seconds: float,
    width_s: float,
    window_s: float,
    threshold_ns: int,
    priority: int,
    lock: bool,
    cpu: int | None,
    wakeup_latency_us: int,
) -> None:
    """Child process: spin `width_s` of each `window_s` for `seconds`, recording gaps; sends the arrays back."""
    report = apply_realtime(priority, lock, cpu, wakeup_latency_us=wakeup_latency_us)
    clock = time.perf_counter_ns
    starts = np.zeros(MAX_GAPS, dtype=np.int64)
    lengths = np.zeros(MAX_GAPS, dtype=np.int64)
    windows = []
    n = 0
    width_ns, window_ns = round(width_s * 1e9), round(window_s * 1e9)
    begin = clock()
    for w in range(max(1, round(seconds / window_s))):
        time.sleep(max(0.0, (begin + w * window_ns - clock()) * 1e-9))
        last = first = clock()
        end = first + width_ns
        while last < end:
            now = clock()
            if now - last >= threshold_ns and n < MAX_GAPS:
                starts[n] = last
                lengths[n] = now - last
                n += 1
            last = now
        windows.append((first, last))
    conn.send((np.asarray(windows, dtype=np.int64), starts[:n].copy(), lengths[:n].copy(), report.as_dict()))


def merged(censuses: list[StallCensus]) -> StallCensus:
    """One census of several taken in the same process's clock (windows and gaps side by side)."""
    return StallCensus(
        np.concatenate([c.windows_ns for c in censuses]),
        np.concatenate([c.gap_start_ns for c in censuses]),
        np.concatenate([c.gap_ns for c in censuses]),
        censuses[0].threshold_us,
        censuses[-1].realtime,
    )


def measure_stalls(
    cfg: RigConfig, seconds: float, width_s: float = 0.5, window_s: float = 1.0, threshold_us: float = 5.0
) -> StallCensus:
    """A census over `seconds` (spinning `width_s` of each `window_s`) on the loop's CPU, in its own process."""
    if not 0.0 < width_s <= 0.95 * window_s:
        raise ValueError(f"census width {width_s} s must be within (0, 0.95 x the {window_s} s window]")
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    lp = cfg.loop
    p = ctx.Process(
        target=_spin,
        name="stall-census",
        daemon=True,
        args=(
            child,
            seconds,
            width_s,
            window_s,
            round(threshold_us * 1e3),
            lp.realtime_priority,
            lp.lock_memory,
            lp.cpu_index(auto_cpu()),
            lp.wakeup_latency_us,
        ),
    )
    p.start()
    try:
        if not parent.poll(seconds + 60.0):
            raise TimeoutError("the stall census process did not report")
        windows, starts, lengths, realtime = parent.recv()
    finally:
        p.join(5.0)
        if p.is_alive():
            p.terminate()
    return StallCensus(windows, starts, lengths, threshold_us, realtime)


def tick_p99_floor_us(
    census: StallCensus, work_us: float, q: float = 99.0, samples: int = 20_000, seed: int = 0
) -> float:
    """The q-th percentile duration, us, of `work_us` of computation started at random running instants of the
    census and stretched by every recorded gap that begins before it ends."""
    windows = census.windows_ns
    if windows.size == 0 or census.gap_ns.size == 0:
        return float(work_us)
    rng = np.random.default_rng(seed)
    spans = (windows[:, 1] - windows[:, 0]).astype(np.float64)
    which = rng.choice(len(spans), size=samples, p=spans / spans.sum())
    work_ns = work_us * 1e3
    # a start must leave the work inside its window, so the window's own end does not cut the stretch short
    room = np.maximum(spans[which] - 4.0 * work_ns, 0.0)
    t = windows[which, 0] + rng.random(samples) * room
    order = np.argsort(census.gap_start_ns)
    g_start = census.gap_start_ns[order].astype(np.float64)
    g_len = census.gap_ns[order].astype(np.float64)
    g_cum = np.concatenate(([0.0], np.cumsum(g_len)))
    inside = np.searchsorted(g_start, t, side="right") - 1  # a start inside a gap is not a running instant
    running = (inside < 0) | (t >= g_start[np.maximum(inside, 0)] + g_len[np.maximum(inside, 0)])
    t = t[running]
    lo = np.searchsorted(g_start, t, side="left")
    duration = np.full(t.shape, work_ns)
    for _ in range(64):  # gaps within the stretched duration stretch it further; a fixed point in a few steps
        hi = np.searchsorted(g_start, t + duration, side="left")
        stretched = work_ns + g_cum[hi] - g_cum[lo]
        if np.array_equal(stretched, duration):
            break
        duration = stretched
    return round(float(np.percentile(duration, q)) * 1e-3, 1)
