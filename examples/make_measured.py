"""Write `examples/measured.csv`: a synthetic "measured" shift for the README's fit example.

Not a measurement: 0.6 s of a 1-2 shift of `fwd-midsize` as shipped (its lightly damped blocker ring chatters,
as a real one does) simulated with changed parameters (sync.cone_mu x1.25, linkage.stiffness x0.7) under the
default robot manoeuvre, sampled at 2 kHz, with Gaussian noise of 1 % of the peak knob force added to the force
(numpy's default generator, seed 15). The README's fit from the unchanged `fwd-midsize` with
`--free linkage.stiffness,sync.cone_mu` recovers the changed values.

    python examples/make_measured.py [--out examples/measured.csv]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

CHANGES = {"sync.cone_mu": 1.25, "linkage.stiffness": 0.7}
DURATION_S = 0.6
SAMPLE_S = 5e-4
NOISE = 0.01
SEED = 15


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).with_name("measured.csv")))
    args = ap.parse_args()
    from physics.simulate import default_maneuver, sim_input, simulate
    from profiles import resolve_profile

    base = resolve_profile("fwd-midsize")
    profile = base.with_values({k: float(base.parameters[k]) * f for k, f in CHANGES.items()}, "make_measured")
    sim = sim_input(profile)
    trace = simulate(sim, default_maneuver(sim, "robot"), DURATION_S, record=True)
    c = trace.columns
    every = round(SAMPLE_S / sim.dt)
    t, x, f = (np.asarray(c[k])[::every] for k in ("time_s", "knob_position_m", "knob_force_N"))
    noisy = f + np.random.default_rng(SEED).normal(0.0, NOISE * float(np.max(np.abs(f))), len(f))
    changes = ", ".join(f"{k} x{v:g} = {float(profile.parameters[k]):g}" for k, v in CHANGES.items())
    header = [
        "# SYNTHETIC, not measured: made by examples/make_measured.py for the README's fit example",
        f"# fwd-midsize as shipped, shift {sim.setup.name}, robot manoeuvre, {DURATION_S:g} s, with {changes}",
        f"# sampled every {SAMPLE_S:g} s; knob_force_N has Gaussian noise of {100 * NOISE:g} % of its peak "
        f"({NOISE * float(np.max(np.abs(f))):.3f} N, seed {SEED})",
        "time_s,knob_position_m,knob_force_N",
    ]
    rows = [f"{a:.6f},{b:.9g},{d:.6g}" for a, b, d in zip(t, x, noisy, strict=True)]
    Path(args.out).write_text("\n".join(header + rows) + "\n")
    print(f"wrote {args.out} ({len(rows)} rows)")


if __name__ == "__main__":
    main()
