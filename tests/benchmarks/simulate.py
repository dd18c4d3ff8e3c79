"""Benchmark: offline shift simulation, ours (fixed step, lax.scan, vmap) against scipy's stiff solver.

Prints one JSON object:
- `single_shift_s`: wall time of one 1 s shift (metrics accumulated online), best of `--repeats`;
  `realtime_factor` = 1 s / that;
- `batch_shifts_per_s`: a vmapped batch of `--batch` tooth phases, shifts per second of wall time;
- `scipy_shift_s`: the same shift by `scipy.integrate.solve_ivp` (BDF, rtol 1e-6, the same jitted right-hand
  side and its jitted Jacobian, the knob driven by the same robot manoeuvre); `scipy_ratio` = scipy / ours.
  A run over `--scipy-budget` seconds is stopped and its time extrapolated from the simulated time reached
  (`scipy_completed_fraction` < 1 says so).
Timing ratios, not absolute numbers, are the point on a shared machine.
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)


class _Budget(Exception):
    pass


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--profile", default="fwd-midsize")
    ap.add_argument("--shift", default="1-2")
    ap.add_argument("--batch", type=int, default=1000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--scipy-budget", type=float, default=120.0, help="seconds before the scipy run is stopped")
    args = ap.parse_args()

    from scipy.integrate import solve_ivp

    from physics import physical as ph
    from physics.simulate import _run, _setup_arrays, default_maneuver, phase_grid, sim_input, simulate_phases
    from profiles import resolve_profile

    profile = resolve_profile(args.profile)
    sim = sim_input(profile, args.shift)
    man = default_maneuver(sim, "robot")
    setup = _setup_arrays(sim.setup)
    n_steps = int(round(1.0 / sim.dt))

    def one():
        out = _run("physical", sim.params, sim.gate, sim.operating, setup, man, n_steps, sim.dt, False, False)
        return jax.block_until_ready(out)

    one()
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        metrics, _, _ = one()
        times.append(time.perf_counter() - t0)
    single = min(times)

    phases = phase_grid(args.batch)
    simulate_phases(sim, man, phases, 1.0)  # compile
    t0 = time.perf_counter()
    simulate_phases(sim, man, phases, 1.0)
    batch_s = time.perf_counter() - t0

    # scipy: the same right-hand side (model plus knob driven by the robot through its spring).
    p, op = sim.params, sim.operating
    m_outer = float(p["linkage.outer_mass"])
    state0 = np.asarray(
        ph.initial_state(p, op, *[float(v) for v in np.asarray(setup)[:5]], float(op["operating.tooth_phase"]))
    )
    knob0 = float(setup[2] * p["sync.engaged_travel"] * p["linkage.ratio"])

    def rhs(t, y):
        s, xk, vk = y[:-2], y[-2], y[-1]
        lever = jnp.stack([xk, 0.0, vk, 0.0])
        _, hand, _ = ph.derivatives(ph.prepare(p), op, s, lever)
        ds = ph.state_derivative(p, op, s, lever)
        f = man.applied_force(t, xk, vk)
        return jnp.concatenate([ds, jnp.stack([vk, (f - hand) / m_outer])])

    rhs_jit = jax.jit(rhs)
    jac_jit = jax.jit(jax.jacfwd(rhs, argnums=1))
    y0 = np.concatenate([state0, [knob0, 0.0]])
    rhs_jit(0.0, y0).block_until_ready()
    jac_jit(0.0, y0).block_until_ready()
    reached = [0.0]
    deadline = [0.0]

    def f(t, y):
        if time.perf_counter() > deadline[0]:
            raise _Budget
        reached[0] = max(reached[0], t)
        return np.asarray(rhs_jit(t, y))

    def jac(t, y):
        return np.asarray(jac_jit(t, y))

    deadline[0] = time.perf_counter() + args.scipy_budget
    t0 = time.perf_counter()
    nfev = None
    try:
        sol = solve_ivp(f, (0.0, 1.0), y0, method="BDF", jac=jac, rtol=1e-6, atol=1e-9)
        fraction = 1.0
        nfev = int(sol.nfev)
    except _Budget:
        fraction = reached[0] / 1.0
    scipy_s = (time.perf_counter() - t0) / max(fraction, 1e-9)

    print(
        json.dumps(
            {
                "profile": args.profile,
                "shift": args.shift,
                "steps_per_shift": n_steps,
                "single_shift_s": single,
                "realtime_factor": 1.0 / single,
                "batch_size": args.batch,
                "batch_s": batch_s,
                "batch_shifts_per_s": args.batch / batch_s,
                "scipy_shift_s": scipy_s,
                "scipy_completed_fraction": fraction,
                "scipy_nfev": nfev,
                "scipy_ratio": scipy_s / single,
                "sync_time_s": float(metrics["sync_time_s"]),
            }
        )
    )


if __name__ == "__main__":
    main()
