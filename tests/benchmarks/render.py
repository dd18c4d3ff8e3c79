"""Benchmark: the cost of one rig tick (1 ms of lever motion, sub-steps included) of each model kind.

Prints one JSON object: `physical_tick_us` and `behavioural_tick_us`, each `{p50, p99}`, measured in this
process beside a bare call of a jitted no-op (`dispatch_floor_us`, the cost of any jitted call here), with
the lever moving along a shift so contacts are exercised. It runs as the rig's loop process runs its renderers:
async dispatch off, and pinned to the loop's CPU (`--cpu`, default the rig's own choice) before JAX starts
(runtime/rt_loop.py `pin_process`); `--cpu none` measures an unpinned process.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # the package `runtime`, not ./runtime.py

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_cpu_enable_async_dispatch", False)


def _percentiles(samples_s: list[float]) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {"p50": float(np.percentile(us, 50)), "p99": float(np.percentile(us, 99))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--ticks", type=int, default=3000)
    ap.add_argument("--cpu", default="auto", help="auto (as the rig loop), none, or a CPU index")
    args = ap.parse_args()
    if args.cpu not in ("auto", "none") and not args.cpu.isdigit():
        ap.error(f"--cpu {args.cpu!r}: auto, none or a CPU index such as 1")

    from runtime.rt_loop import auto_cpu, pin_process

    cpu = auto_cpu() if args.cpu == "auto" else None if args.cpu == "none" else int(args.cpu)
    pinning = pin_process(cpu)  # before the first JAX computation, as in the rig's loop process

    from physics.render import compile_renderer
    from profiles import resolve_profile

    noop = jax.jit(lambda x: x)
    x = jnp.zeros(4)
    noop(x)
    floor = []
    for _ in range(args.ticks):
        t0 = time.perf_counter()
        np.asarray(noop(x))
        floor.append(time.perf_counter() - t0)

    out: dict[str, object] = {"ticks": args.ticks, "cpu": pinning, "dispatch_floor_us": _percentiles(floor)}
    for kind, name in (("physical", "fwd-midsize"), ("behavioural", "presentation-demo")):
        renderer = compile_renderer(kind)
        profile = resolve_profile(name)
        packed = renderer.pack(profile)
        state = renderer.initial_state(packed)
        y = -float(profile.gate["gate.plane_pitch"]) * float(profile.gate["gate.home_plane"])
        times = []
        for i in range(args.ticks):
            phase = (i % 1000) / 1000.0
            xk = -0.055 + 0.11 * phase
            lever = np.array([xk, y, 0.11, 0.0])
            t0 = time.perf_counter()
            state, command, signals = renderer.tick(packed, state, lever)
            times.append(time.perf_counter() - t0)
        out[f"{kind}_tick_us"] = _percentiles(times)
        out[f"{kind}_substeps"] = int(round(renderer.tick_s / float(profile.limits["limits.model_step"])))
    print(json.dumps(out))


if __name__ == "__main__":
    main()
