"""`shiftfeel rig --self-test`: can this machine hold the rig's rate?

Measured in one run, one after the other:

1. **bare loop**: the scheduler alone (same period, spin and real-time settings as the rig) in a child
   process: lateness percentiles and missed deadlines with no work at all. This is what the machine (and its
   hypervisor) allows.
2. **machine stalls**: a census of the gaps in which the machine does not run a spinning process with the
   rig's real-time settings (`stall_census`), and the p99 those gaps alone give the runtime's tick: the
   part of the tick's p99 no code can remove on this machine.
3. **runtime loop**: the real rig loop process on the virtual actuator with a scripted hand shifting, first on
   a physical profile, then crossfaded to a behavioural one: lateness, tick compute time, missed deadlines,
   and each renderer's tick cost, measured inside the loop.

Verdict: the machine holds the rate when every figure of the same run is within its limit: the runtime loop
misses at most 0.1 % of its deadlines, and so does the bare loop (a machine whose bare loop misses more
stalls the rig whenever it is busy, even if the runtime loop's short run happened to miss few), the runtime
tick's compute p99 stays under 80 % of the period, the loop clamped no catch-up ticks and nothing faulted.
The report names the figure it decided on: when the rate does not hold, the one furthest over its limit
(with what it means); when it holds, the one closest to its limit (`decided_on`: name, value, limit).
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
from typing import Any

from profiles import DEFAULT_PROFILE, Profile, parse_profile, resolve_profile

from .config import VIRTUAL_SETUP_TIMEOUT_S, RigConfig
from .rt_loop import LatencyHistogram, Scheduler, apply_realtime, auto_cpu
from .stall_census import measure_stalls, tick_p99_floor_us

MAX_MISSED_FRACTION = 1e-3
MAX_COMPUTE_FRACTION = 0.8


def _bare_loop(
    conn: Any,
    period_s: float,
    spin_s: float,
    seconds: float,
    priority: int,
    lock: bool,
    cpu: int | None,
    wakeup_latency_us: int,
) -> None:
    """Child process: the scheduler with no work; sends back its statistics."""
    report = apply_realtime(priority, lock, cpu, wakeup_latency_us=wakeup_latency_us)
    sched = Scheduler(period_s, spin_s)
    hist = LatencyHistogram()
    sched.start()
    end = sched.deadline_s + seconds
    while sched.deadline_s < end:
        sched.wait()
        hist.add(sched.lateness_s)
    conn.send(
        {
            "lateness_us": hist.summary(),
            "ticks": sched.ticks,
            "missed_deadlines": sched.overruns,
            "realtime": report.as_dict(),
        }
    )


def measure_bare_loop(cfg: RigConfig, seconds: float) -> dict[str, Any]:
    """The bare scheduler's lateness and missed deadlines over `seconds`, in its own process."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    lp = cfg.loop
    p = ctx.Process(
        target=_bare_loop,
        name="bare-loop",
        daemon=True,
        args=(
            child,
            lp.period_s,
            lp.spin_s,
            seconds,
            lp.realtime_priority,
            lp.lock_memory,
            lp.cpu_index(auto_cpu()),
            lp.wakeup_latency_us,
        ),
    )
    p.start()
    try:
        if not parent.poll(seconds + 60.0):
            raise TimeoutError("the bare loop process did not report")
        return parent.recv()
    finally:
        p.join(5.0)
        if p.is_alive():
            p.terminate()


def behavioural_profile() -> Profile:
    """A behavioural profile with the default feel (the self-test's second renderer)."""
    return parse_profile(
        {"schema_version": 1, "id": "selftest-behavioural", "name": "self-test behavioural", "kind": "behavioural"}
    )


def measure_runtime(
    cfg: RigConfig, seconds: float, profile: Profile | None = None, kinds: tuple[str, ...] | None = None
) -> dict[str, Any]:
    """The rig loop on the virtual actuator for `seconds` (physical, then behavioural for the second half).

    The virtual actuator's process starts once the loop is up; it gets the virtual rig's setup time whatever
    drive `cfg` is for (on a loaded machine it takes longer to start than a real drive's default 5 s)."""
    from .shm import KINDS
    from .supervisor import Rig, VirtualOptions

    setup_s = max(cfg.safety.setup_timeout_s, VIRTUAL_SETUP_TIMEOUT_S)
    cfg = dataclasses.replace(cfg, safety=dataclasses.replace(cfg.safety, setup_timeout_s=setup_s))

    kinds = kinds or KINDS
    first = profile or resolve_profile(DEFAULT_PROFILE)
    rig = Rig(cfg, first, virtual=VirtualOptions(driver="N-1-2-3-4-3-2-1"), kinds=kinds)
    with rig:
        rig.wait_for(lambda st: st["state_name"] in ("RUNNING", "FAULT"), 30.0, "the rig to run")
        t0 = time.monotonic()
        switched = len(kinds) < 2
        while time.monotonic() - t0 < seconds:
            rig.poll()
            if not switched and time.monotonic() - t0 > seconds / 2:
                rig.load_profile(behavioural_profile())
                switched = True
            time.sleep(0.05)  # pacing of this (non-real-time) supervisor; the loop runs on its own
    summary = rig.summary()
    summary["kinds"] = list(kinds)
    return summary


def run_self_test(cfg: RigConfig, seconds: float | None = None) -> dict[str, Any]:
    """Measure the bare loop and the runtime loop; the report as a dictionary with a `text` rendering."""
    bare_s = seconds if seconds is not None else 3.0
    runtime_s = 2 * seconds if seconds is not None else 6.0
    bare = measure_bare_loop(cfg, bare_s)
    census = measure_stalls(cfg, bare_s)
    runtime = measure_runtime(cfg, runtime_s)
    period_us = cfg.loop.period_s * 1e6
    bare_missed = bare["missed_deadlines"] / max(1, bare["ticks"] + bare["missed_deadlines"])
    rt_missed = runtime["overruns"] / max(1, runtime["ticks"] + runtime["overruns"])
    compute_p99 = runtime["tick_compute_us"]["p99"]
    fault = (runtime["fault"] or runtime["transitions"][-1]["reason"]) if runtime["faults"] else ""
    holds, why, decided = verdict(rt_missed, bare_missed, compute_p99, period_us, runtime["clamped_ticks"], fault)
    report = {
        "rate_hz": cfg.loop.rate_hz,
        "cpus": len(os.sched_getaffinity(0)),
        "holds_rate": holds,
        "reason": why,
        "decided_on": decided,
        "bare": {
            "lateness_us": bare["lateness_us"],
            "missed_deadlines": bare["missed_deadlines"],
            "ticks": bare["ticks"],
            "seconds": bare_s,
        },
        "runtime": {
            "lateness_us": runtime["lateness_us"],
            "tick_compute_us": runtime["tick_compute_us"],
            "missed_deadlines": runtime["overruns"],
            "ticks": runtime["ticks"],
            "faults": runtime["faults"],
            "fault": runtime["fault"],
            "clamped_ticks": runtime["clamped_ticks"],
            "seconds": runtime_s,
        },
        "machine": {
            **census.summary(),
            "tick_p99_floor_us": tick_p99_floor_us(census, runtime["tick_compute_us"]["p50"]),
        },
        "render_us": {k: v for k, v in runtime["render_us"].items() if k in runtime["kinds"]},
        "realtime": runtime["realtime"],
    }
    report["text"] = _text(report)
    return report


def verdict(
    rt_missed: float, bare_missed: float, compute_p99_us: float, period_us: float, clamped_ticks: int, fault: str = ""
) -> tuple[bool, str, dict[str, Any]]:
    """(holds, reason, the figure decided on) from one run's figures (fractions, us); `fault`: the runtime
    loop's fault reason, '' when it did not fault."""
    figures = verdict_figures(rt_missed, bare_missed, compute_p99_us, period_us, clamped_ticks)
    decided = max(figures, key=lambda f: f["value"] / f["limit"] if f["limit"] else (math.inf if f["value"] else 0))
    holds = all(f["value"] <= f["limit"] for f in figures) and not fault
    if fault:
        why = f"the runtime loop faulted: {fault}"
        decided = {"name": "runtime loop faults", "value": 1, "limit": 0}
    elif holds:
        why = (
            f"every figure is within its limit; the closest: {_figure_text(decided)} (the runtime loop "
            f"missed {rt_missed:.2%} of its deadlines, the bare loop {bare_missed:.2%})"
        )
    else:
        why = f"{_figure_text(decided)}: {decided['meaning']}"
    return holds, why, {k: decided[k] for k in ("name", "value", "limit")}


def verdict_figures(
    rt_missed: float, bare_missed: float, compute_p99_us: float, period_us: float, clamped_ticks: int
) -> list[dict[str, Any]]:
    """The figures the verdict weighs, each with its limit and what exceeding it means."""
    return [
        {
            "name": "runtime loop missed deadlines",
            "value": rt_missed,
            "limit": MAX_MISSED_FRACTION,
            "unit": "%",
            "meaning": f"the bare loop {bare_missed:.2%}, so "
            + (
                "the rig's own work (its tick, and the virtual actuator and CAN hub beside it) does not fit "
                "this machine's CPUs"
                if rt_missed > 2 * bare_missed
                else "the machine stalls the runtime loop as it stalls the bare loop"
            ),
        },
        {
            "name": "bare loop missed deadlines",
            "value": bare_missed,
            "limit": MAX_MISSED_FRACTION,
            "unit": "%",
            "meaning": "the scheduler alone misses deadlines: this machine stalls (a virtual machine or CPU "
            "contention), so any rig run here will; a dedicated core or an RT kernel is needed",
        },
        {
            "name": "runtime tick compute p99",
            "value": compute_p99_us,
            "limit": MAX_COMPUTE_FRACTION * period_us,
            "unit": "us",
            "meaning": f"the runtime tick takes over 80 % of the {period_us:.0f} us period at p99",
        },
        {
            "name": "clamped catch-up ticks",
            "value": clamped_ticks,
            "limit": 0,
            "unit": "",
            "meaning": "the loop fell so far behind that it dropped model time (stalls longer than its catch-up)",
        },
    ]


def _figure_text(f: dict[str, Any]) -> str:
    if f.get("unit") == "%":
        return f"{f['name']} {f['value']:.2%} (limit {f['limit']:.2%})"
    return f"{f['name']} {f['value']:g} {f.get('unit', '')} (limit {f['limit']:g})".replace("  ", " ")


def _text(r: dict[str, Any]) -> str:
    b, rt, m = r["bare"], r["runtime"], r["machine"]
    lines = [
        f"self-test at {r['rate_hz']:g} Hz on {r['cpus']} CPUs",
        f"  bare loop    ({b['seconds']:g} s): lateness p50 {b['lateness_us']['p50']:.0f} us, p99 "
        f"{b['lateness_us']['p99']:.0f} us, max {b['lateness_us']['max']:.0f} us; missed deadlines "
        f"{b['missed_deadlines']} ({b['missed_deadlines'] / max(1, b['ticks'] + b['missed_deadlines']):.2%})",
        f"  runtime loop ({rt['seconds']:g} s): lateness p50 {rt['lateness_us']['p50']:.0f} us, p99 "
        f"{rt['lateness_us']['p99']:.0f} us; tick compute p50 {rt['tick_compute_us']['p50']:.0f} us, p99 "
        f"{rt['tick_compute_us']['p99']:.0f} us; missed deadlines {rt['missed_deadlines']} "
        f"({rt['missed_deadlines'] / max(1, rt['ticks'] + rt['missed_deadlines']):.2%}); faults {rt['faults']}",
        f"  machine      ({m['sampled_s']:g} s spinning): gaps of 100 us or more {m['gaps_per_s']['>=100us']:g}/s, "
        f"of 1 ms or more {m['gaps_per_s']['>=1000us']:g}/s, longest {m['max_gap_us'] / 1e3:.1f} ms, "
        f"{m['lost_fraction']:.1%} of the time lost; from the gaps alone the tick's p99 is "
        f"{m['tick_p99_floor_us']:.0f} us",
        "  renderer tick: "
        + "; ".join(f"{k} p50 {v['p50']:.0f} us, p99 {v['p99']:.0f} us" for k, v in r["render_us"].items()),
        "  real-time: applied "
        + (", ".join(r["realtime"].get("applied", [])) or "nothing")
        + ("; refused " + "; ".join(r["realtime"]["refused"]) if r["realtime"].get("refused") else ""),
        f"  verdict: {'holds' if r['holds_rate'] else 'does NOT hold'} {r['rate_hz']:g} Hz: {r['reason']}",
    ]
    return "\n".join(lines)
