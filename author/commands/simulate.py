"""`shiftfeel simulate`: one shift of a profile offline, metrics, trace CSV and plot."""

from __future__ import annotations

import argparse
import json
import sys

from profiles.errors import UserError

MANEUVER_HELP = "robot (seed 001's spring-pushed actuator, default), force (knob force ramp), or position:FILE.csv"


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="simulate one shift of a profile offline", description=__doc__)
    p.add_argument("profile", help="profile file or library name")
    p.add_argument("--shift", help="shift A-B, e.g. 1-2, 4-5, N-2 (default: the profile's)")
    p.add_argument("--maneuver", default="robot", help=MANEUVER_HELP)
    p.add_argument("--push-force", type=float, default=80.0, metavar="N", help="knob force of --maneuver force, N")
    p.add_argument("--duration", type=float, default=1.0, metavar="S", help="simulated time, s (default 1)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value (repeatable)")
    p.add_argument("--phases", type=int, metavar="N", help="Monte Carlo over N initial tooth phases (vmapped)")
    p.add_argument("--out", metavar="trace.csv", help="write the trace, one row per model step")
    p.add_argument("--plot", metavar="fig.png", help="write the figure (speeds, force, sleeve, force over travel)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_maneuver(sim, spec: str, push_force: float):
    """The manoeuvre named on the command line, with defaults matched to the profile."""
    from physics.maneuvers import PositionManeuver
    from physics.simulate import default_maneuver

    if spec in ("robot", "force"):
        if push_force <= 0 or push_force != push_force:
            raise UserError(f"--push-force {push_force}: must be a positive number of newtons")
        return default_maneuver(sim, spec, push_force)
    if spec.startswith("position:"):
        from author.traces import read_csv_trace

        cols = read_csv_trace(spec.removeprefix("position:"))
        return PositionManeuver.from_samples(cols["time_s"] - cols["time_s"][0], cols["knob_position_m"], sim.dt)
    raise UserError(f"--maneuver {spec!r}: expected {MANEUVER_HELP}")


def run(args: argparse.Namespace) -> int:
    from author.setargs import load_with_sets
    from physics.simulate import phase_grid, sim_input, simulate, simulate_phases

    if args.duration <= 0 or args.duration > 30:
        raise UserError(f"--duration {args.duration}: must be in (0, 30] s")
    if args.phases is not None and not 1 <= args.phases <= 100000:
        raise UserError(f"--phases {args.phases}: must be between 1 and 100000")
    profile = load_with_sets(args.profile, args.set)
    sim = sim_input(profile, args.shift)
    maneuver = build_maneuver(sim, args.maneuver, args.push_force)
    trace = simulate(sim, maneuver, args.duration, record=True)
    result: dict[str, object] = {"profile": profile.id, "shift": sim.setup.name, "metrics": trace.metrics}
    if args.phases:
        from physics.maneuvers import PositionManeuver

        if isinstance(maneuver, PositionManeuver):
            raise UserError("--phases needs a robot or force manoeuvre (a recorded position trace has one phase)")
        per = simulate_phases(sim, maneuver, phase_grid(args.phases), args.duration)
        result["metrics"] = {k: float(v.mean()) for k, v in per.items()}
        result["per_phase"] = [{k: float(v[i]) for k, v in per.items()} for i in range(args.phases)]
    if args.out:
        trace.write_csv(args.out)
    if args.plot:
        from author.plots import plot_shift

        plot_shift(trace.columns, args.plot, f"{profile.name}: shift {sim.setup.name}")
    if args.json:
        json.dump(result, sys.stdout)
        print()
    else:
        print(format_metrics(profile.name, sim.setup.name, result["metrics"], args.phases))
    return 0


DISPLAY = {
    "peak_sync_force_N": ("peak sync force", "N", 1.0),
    "sync_time_s": ("sync time", "ms", 1e3),
    "sync_impulse_Ns": ("sync impulse", "N s", 1.0),
    "second_load_N": ("second load", "N", 1.0),
    "second_load_ratio": ("second load / sync peak", "", 1.0),
    "engage_peak_N": ("engagement peak force", "N", 1.0),
    "nibble_count": ("nibbles", "", 1.0),
    "clash": ("clash", "", 1.0),
    "clash_slip_rad_s": ("slip at engagement", "rpm", 60 / 6.283185307179586),
    "shift_time_s": ("shift time", "ms", 1e3),
    "knob_travel_m": ("knob travel", "mm", 1e3),
    "detent_out_peak_N": ("out-of-gear detent peak", "N", 1.0),
    "release_dip_N": ("release dip", "N", 1.0),
}


def format_metrics(name: str, shift: str, metrics: dict, phases: int | None = None) -> str:
    """A metrics table in shift-quality terms and display units."""
    head = f"{name}, shift {shift}" + (f", mean over {phases} tooth phases" if phases else "")
    lines = [head, "-" * len(head)]
    for key, value in metrics.items():
        label, unit, scale = DISPLAY.get(key, (key, "", 1.0))
        lines.append(f"  {label:<26} {value * scale:10.3f} {unit}")
    return "\n".join(lines)
