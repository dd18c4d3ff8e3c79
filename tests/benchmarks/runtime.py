"""Benchmark of the edge runtime at 1 kHz on the virtual actuator; prints one JSON object.

`python tests/benchmarks/runtime.py [--seconds 60] [--rounds 3] [--rate-hz 1000] [--no-warm] [--wakeup-latency-us US]`

Steps 1 to 4 alternate in `--rounds` rounds of `--seconds / rounds` each, so that the bare loop and the runtime
loop see the same spells of a shared machine (whose bare loop's p99 lateness moves by orders of magnitude
between runs minutes apart: docs/performance.md, "Runtime"). Each percentile printed is the median over the rounds of that round's percentile,
missed deadlines are summed; `rounds` lists each round's.

1. **Bare loop**: the scheduler alone in its own process, same real-time settings: lateness and missed
   deadlines of this machine.
2. **Machine stalls**: a census of the gaps in which this machine does not run a spinning process with the
   same real-time settings (`runtime/stall_census.py`, as `hwlatdetect` takes one), `--census-seconds` per
   round, and from it the p99 that the gaps alone give a computation of each measured p50
   (`tick_p99_floor_us`): the part of the tick percentiles that no code on this machine can remove.
3. **Renderer alone**: each renderer in a process set up as the loop process (pinned before JAX starts, async
   dispatch off, the same real-time settings), paced by the loop's scheduler, with no CAN and no other
   work: per period it ticks twice on a lever moving along a shift, `first` straight after the wait and
   `hot` straight after the first. `hot` is the best a tick can do on this machine at that time (code and
   data in the caches); the runtime loop's warm-up in the spin aims at it.
4. **Runtime loop**: the real loop process, socketcand hub and virtual actuator with a hand shifting
   N-1-2-3-4-3-2-1; the physical profile `fwd-midsize` for the first half, then crossfaded to a
   behavioural profile: lateness, missed deadlines, and the renderer's tick compute time per kind, measured
   inside the loop (`tick_compute_us`; the whole tick, CAN included, is `loop_tick_compute_us`). The loop
   warms its renderer in the spin before each tick (`loop.warm_renderer`); `--no-warm` measures without.
5. **End-stop stiffness**: the highest stiffness of a one-sided end stop (a spring, no damping; the hand
   pushes 20 N into it) that the virtual actuator renders without sustained oscillation when the 1 kHz loop
   hands the stiffness to the drive (`DriveMode.IMPEDANCE`: the drive closes it at 10 kHz) versus when the
   loop sends the force only (`DriveMode.FORCE`). The virtual actuator's plant and drive law run in this
   process with commands through the rig's `OutputStage`, computed every 1 ms from the state of that instant
   and applied by the drive `command_latency` later: the p50 of the time from the tick's start (the feedback
   read) to the command frames sent, measured in the runtime loop of step 4 (rounded to the drive's 0.1 ms
   sub-step). That is the least latency a command can have on this rig (the feedback's own age, 0 to 1 ms
   on an unsynchronised drive, and the transport are left out), so force-only commands get their best
   case and the ratio is a lower bound; `zero_latency` repeats the comparison with commands that act at the
   instant they are computed, which no rig can do. The shift axis runs without the drive's force loop
   (`force_loop_gain` 0: the lever's own 0.5 kg, as a drive without a load-cell loop renders it): with the
   loop the lever's mass and friction appear divided by ten, and an undamped stop on such a light knob
   never settles in either mode, so the comparison would say nothing about the command path. Sustained
   oscillation: over the last 0.5 s of 1.5 s the knob moves more than 0.2 mm peak to peak or leaves the
   stop. Found by bisection in log stiffness between the stable and the unstable end of a grid up to the
   protocol's 327675 N/m. `faster_drive` repeats it on a drive with a 3 kHz force bandwidth (the virtual
   drive's default is 1 kHz).

Goals: physical tick p99 <= 150 us; lateness p99 <= 1.5 x the bare loop's; impedance hand-off
>= 10 x the stiffness of force-only commands.
"""

from __future__ import annotations

import argparse
import dataclasses
import gc
import json
import math
import multiprocessing
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))

from runtime.can_codec import DriveMode  # noqa: E402
from runtime.config import load_config  # noqa: E402
from runtime.dbc import protocol_limits  # noqa: E402
from runtime.interfaces import AxisCommand, DriveStatus  # noqa: E402
from runtime.rt_loop import LatencyHistogram, Scheduler, apply_realtime, auto_cpu, pin_process  # noqa: E402
from runtime.safety import AxisLimits, OutputStage  # noqa: E402
from runtime.selftest import behavioural_profile, measure_bare_loop, measure_runtime  # noqa: E402
from runtime.stall_census import measure_stalls, merged, tick_p99_floor_us  # noqa: E402

WALL_M = 0.02
PUSH_N = 20.0
SIM_S = 1.5
TAIL_S = 0.5
OSCILLATION_P2P_M = 2e-4
DRIVE_BANDWIDTH_HZ = 1000.0  # the virtual drive's default force bandwidth
FASTER_DRIVE_HZ = 3000.0  # for comparison: a drive with a faster current loop
SUBSTEP_S = 1e-4  # the virtual drive's sub-step: command latencies are whole sub-steps


def end_stop_trace(
    stiffness: float, mode: DriveMode, latency_s: float, damping: float = 0.0, bandwidth_Hz: float = DRIVE_BANDWIDTH_HZ
) -> np.ndarray:
    """Knob position (n,) every 1 ms while the hand pushes into an end stop rendered at 1 kHz, on a drive whose
    force follows its target with `bandwidth_Hz`; each command acts from `latency_s` (< 1 ms) after the state it
    was computed from."""
    import can

    from runtime.drive_plant import SELECT_PLANT, SHIFT_PLANT
    from runtime.virtual_drive import VirtualActuator, VirtualActuatorConfig

    with can.Bus(interface="virtual", channel="end-stop-benchmark") as bus:
        shift_plant = dataclasses.replace(SHIFT_PLANT, force_loop_gain=0.0, bandwidth_Hz=bandwidth_Hz)
        plant = (shift_plant, SELECT_PLANT)
        va = VirtualActuator(VirtualActuatorConfig(axes=plant, initial_position_m=(WALL_M - 0.005, 0.0)), bus)
        va.state = DriveStatus.ENABLED
        va.mode = mode
        va.hand_force = (PUSH_N, 0.0)
        protocol = protocol_limits()
        limits = AxisLimits(protocol.max_force_N, protocol.max_stiffness_N_per_m, protocol.max_damping_Ns_per_m, 1e6)
        stage = OutputStage((limits, limits))
        stage.reset(np.zeros(4))
        stage.ramp.to(1.0, 0.0)
        impedance = mode is DriveMode.IMPEDANCE
        law = np.zeros((2, 5))
        lever = np.zeros(4)
        n = round(SIM_S / 1e-3)
        xs = np.zeros(n)
        shift, select = va.axes
        for i in range(n):
            x, v = shift.x, shift.v
            lever[:] = (x, select.x, v, select.v)
            depth = x - WALL_M
            if depth > 0.0:
                law[0] = (
                    -stiffness * depth - damping * v,
                    stiffness if impedance else 0.0,
                    damping if impedance else 0.0,
                    x,
                    v,
                )
            else:
                law[0] = (0.0, 0.0, 0.0, x, v)
            cmd = stage.render(law, None, lever, 1e-3)
            va.advance(latency_s)
            shift.command = AxisCommand(*(float(c) for c in cmd[0]))
            va.advance(1e-3 - latency_s)
            xs[i] = shift.x
        return xs


def oscillates(xs: np.ndarray) -> bool:
    tail = xs[-round(TAIL_S / 1e-3) :]
    return bool(np.ptp(tail) > OSCILLATION_P2P_M or tail.min() < WALL_M - 1e-3)


def max_stable_stiffness(
    mode: DriveMode, latency_s: float, damping: float = 0.0, bandwidth_Hz: float = DRIVE_BANDWIDTH_HZ
) -> float:
    """Highest end-stop stiffness without sustained oscillation, N/m (grid, then bisection in log)."""
    grid = np.geomspace(1e3, protocol_limits().max_stiffness_N_per_m, 13)
    stable = None
    for k in grid:
        if oscillates(end_stop_trace(k, mode, latency_s, damping, bandwidth_Hz)):
            break
        stable = k
    else:
        return float(grid[-1])  # stable up to what the protocol can carry
    if stable is None:
        return 0.0
    lo, hi = math.log(stable), math.log(k)
    for _ in range(8):
        mid = 0.5 * (lo + hi)
        if oscillates(end_stop_trace(math.exp(mid), mode, latency_s, damping, bandwidth_Hz)):
            hi = mid
        else:
            lo = mid
    return float(round(math.exp(lo)))


def stiffness_comparison(latency_s: float, bandwidth_Hz: float = DRIVE_BANDWIDTH_HZ) -> dict[str, float | None]:
    """Highest stable end-stop stiffness with the impedance hand-off and with force-only commands, N/m."""
    k_imp = max_stable_stiffness(DriveMode.IMPEDANCE, latency_s, bandwidth_Hz=bandwidth_Hz)
    k_force = max_stable_stiffness(DriveMode.FORCE, latency_s, bandwidth_Hz=bandwidth_Hz)
    return {
        "max_stiffness_impedance_N_per_m": k_imp,
        "max_stiffness_force_only_N_per_m": k_force,
        "stiffness_ratio": round(k_imp / k_force, 2) if k_force else None,
    }


def _renderer_alone(conn, cfg, periods: int) -> None:
    """Child process: step 3 of the module docstring; sends `{kind: {first, hot}}`, each `{p50, p99}` in us."""
    cpu = cfg.loop.cpu_index(auto_cpu())
    pin_process(cpu)
    import jax

    from physics.render import compile_renderer
    from profiles import resolve_profile

    jax.config.update("jax_cpu_enable_async_dispatch", False)
    profiles = {"physical": resolve_profile("fwd-midsize"), "behavioural": behavioural_profile()}
    renderers = {kind: compile_renderer(kind) for kind in profiles}
    lp = cfg.loop
    apply_realtime(lp.realtime_priority, lp.lock_memory, cpu, all_threads=True, wakeup_latency_us=lp.wakeup_latency_us)
    gc.freeze()
    out = {}
    for kind, renderer in renderers.items():
        profile = profiles[kind]
        packed = renderer.pack(profile)
        state = renderer.initial_state(packed)
        y = -float(profile.gate["gate.plane_pitch"]) * float(profile.gate["gate.home_plane"])
        first, hot = LatencyHistogram(), LatencyHistogram()
        sched = Scheduler(lp.period_s, lp.spin_s)
        sched.start()
        for i in range(periods):
            sched.wait()
            lever = np.array([-0.055 + 0.11 * ((i % 1000) / 1000.0), y, 0.11, 0.0])
            t0 = time.perf_counter()
            state, _, _ = renderer.tick(packed, state, lever)
            t1 = time.perf_counter()
            state, _, _ = renderer.tick(packed, state, lever)
            t2 = time.perf_counter()
            first.add(t1 - t0)
            hot.add(t2 - t1)
        out[kind] = {
            name: dict(zip(("p50", "p99"), h.percentiles_us((50.0, 99.0)), strict=True))
            for name, h in (("first", first), ("hot", hot))
        }
    conn.send(out)


def measure_renderer_alone(cfg, periods: int) -> dict[str, dict[str, dict[str, float]]]:
    """Step 3 in its own process: `{kind: {first: {p50, p99}, hot: {p50, p99}}}`, us."""
    ctx = multiprocessing.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    p = ctx.Process(target=_renderer_alone, name="renderer-alone", daemon=True, args=(child, cfg, periods))
    p.start()
    try:
        if not parent.poll(300.0):
            raise TimeoutError("the renderer-alone process did not report")
        return parent.recv()
    finally:
        p.join(5.0)
        if p.is_alive():
            p.terminate()


def _median(values: list[float]) -> float:
    return float(np.median(values))


def _rounds(cfg, seconds: float, rounds: int, census_s: float, alone_s: float) -> dict[str, object]:
    """Bare loop, stall census, renderer alone and runtime loop in turn, `seconds / rounds` (census: `census_s`,
    renderer alone: `alone_s` for both kinds) each per round; medians of the rounds' percentiles."""
    per, censuses = [], []
    for _ in range(rounds):
        bare = measure_bare_loop(cfg, seconds / rounds)
        censuses.append(measure_stalls(cfg, census_s))
        alone = measure_renderer_alone(cfg, round(alone_s * cfg.loop.rate_hz / 2))
        runtime = measure_runtime(cfg, seconds / rounds)
        per.append({"bare": bare, "alone": alone, "runtime": runtime})
    census = merged(censuses)

    def med(get) -> dict[str, float]:
        return {q: _median([get(r)[q] for r in per]) for q in ("p50", "p99")}

    ticks = {k: med(lambda r, k=k: r["runtime"]["render_us"][k]) for k in ("physical", "behavioural")}
    loop_tick = med(lambda r: r["runtime"]["tick_compute_us"])
    return {
        "tick_compute_us": ticks,
        "loop_tick_compute_us": loop_tick,
        "renderer_alone_us": {
            k: {w: med(lambda r, k=k, w=w: r["alone"][k][w]) for w in ("first", "hot")}
            for k in ("physical", "behavioural")
        },
        "machine_stalls": {
            **census.summary(),
            "tick_p99_floor_us": {
                **{k: tick_p99_floor_us(census, v["p50"]) for k, v in ticks.items()},
                "loop_tick": tick_p99_floor_us(census, loop_tick["p50"]),
            },
        },
        "command_latency_us": med(lambda r: r["runtime"]["command_latency_us"]),
        "lateness_us": med(lambda r: r["runtime"]["lateness_us"]),
        "bare_lateness_us": med(lambda r: r["bare"]["lateness_us"]),
        "missed_deadlines": sum(r["runtime"]["overruns"] for r in per),
        "bare_missed_deadlines": sum(r["bare"]["missed_deadlines"] for r in per),
        "ticks": sum(r["runtime"]["ticks"] for r in per),
        "bare_ticks": sum(r["bare"]["ticks"] for r in per),
        "faults": sum(r["runtime"]["faults"] for r in per),
        "fault_reasons": [t["reason"] for r in per for t in r["runtime"]["transitions"] if t["to"] == "FAULT"],
        "clamped_ticks": sum(r["runtime"]["clamped_ticks"] for r in per),
        "warm_ups": {w: sum(r["runtime"]["warm_ups"][w] for r in per) for w in ("count", "late")},
        "realtime": per[-1]["runtime"]["realtime"],
        "rounds": [
            {
                "physical_tick_p99_us": r["runtime"]["render_us"]["physical"]["p99"],
                "physical_alone_hot_p99_us": r["alone"]["physical"]["hot"]["p99"],
                "lateness_p99_us": r["runtime"]["lateness_us"]["p99"],
                "bare_lateness_p99_us": r["bare"]["lateness_us"]["p99"],
                "missed_deadlines": r["runtime"]["overruns"],
                "bare_missed_deadlines": r["bare"]["missed_deadlines"],
                "warm_lead_us": r["runtime"]["warm_ups"]["lead_us"],
            }
            for r in per
        ],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="seconds of the bare and the runtime loop")
    parser.add_argument("--rounds", type=int, default=3, help="alternations of bare and runtime loop")
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument(
        "--census-seconds",
        type=float,
        default=6.0,
        metavar="S",
        help="seconds of the stall census per round (it spins half of each second)",
    )
    parser.add_argument(
        "--alone-seconds",
        type=float,
        default=6.0,
        metavar="S",
        help="seconds of the renderer-alone baseline per round (both kinds)",
    )
    parser.add_argument("--no-warm", action="store_true", help="without the renderer warm-up in the spin")
    parser.add_argument(
        "--wakeup-latency-us",
        type=int,
        default=0,
        metavar="US",
        help="the loops' CPU wake-up latency request (loop.wakeup_latency_us; -1: none)",
    )
    args = parser.parse_args(argv)
    cfg = load_config(
        None,
        {
            "loop.rate_hz": args.rate_hz,
            "loop.warm_renderer": not args.no_warm,
            "loop.wakeup_latency_us": args.wakeup_latency_us,
        },
    )
    if args.rounds < 1:
        parser.error(f"--rounds {args.rounds}: must be at least 1")
    loops = _rounds(cfg, args.seconds, args.rounds, args.census_seconds, args.alone_seconds)
    latency_s = SUBSTEP_S * max(1, round(loops["command_latency_us"]["p50"] * 1e-6 / SUBSTEP_S))
    stiffness = stiffness_comparison(latency_s)
    out = {
        "seconds": args.seconds,
        "rate_hz": args.rate_hz,
        "warm_renderer": not args.no_warm,
        "wakeup_latency_us": args.wakeup_latency_us,
        **loops,
        "stiffness_command_latency_s": latency_s,
        **stiffness,
        "zero_latency": stiffness_comparison(0.0),
        "faster_drive": {"bandwidth_Hz": FASTER_DRIVE_HZ, **stiffness_comparison(latency_s, FASTER_DRIVE_HZ)},
    }
    bare_p99 = max(loops["bare_lateness_us"]["p99"], 1.0)
    out["goals"] = {
        "physical_tick_p99_le_150_us": loops["tick_compute_us"]["physical"]["p99"] <= 150.0,
        "lateness_p99_le_1.5x_bare": loops["lateness_us"]["p99"] <= 1.5 * bare_p99,
        "impedance_ge_10x_force_only": bool((stiffness["stiffness_ratio"] or 0.0) >= 10.0),
    }
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
