"""`shiftfeel simulate`: one shift of a profile offline, metrics, trace CSV and plot."""

from __future__ import annotations

import argparse
import json
import math
import sys

from physics.errors import UsageError

MANEUVER_HELP = (
    "robot (a shift robot pushing the knob through a spring along a velocity profile, default), "
    "force (a knob force ramped up in 20 ms and held), or position:FILE.csv (a recorded knob trace: "
    "time_s, knob_position_m)"
)
DEFAULT_PUSH_FORCE_N = 80.0
PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".eps")


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="simulate one shift of a profile offline", description=__doc__)
    p.add_argument("profile", help="profile file or library name")
    p.add_argument("--shift", help="shift A-B, e.g. 1-2, 4-5, N-2 (default: the profile's)")
    p.add_argument("--maneuver", default="robot", help=MANEUVER_HELP)
    p.add_argument("--push-force", type=float, metavar="N",
                   help=f"knob force of --maneuver force, N (default {DEFAULT_PUSH_FORCE_N:g})")  # fmt: skip
    p.add_argument("--duration", type=float, default=1.0, metavar="S", help="simulated time, s (default 1)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value (repeatable)")
    p.add_argument("--phases", type=int, metavar="N",
                   help="run N initial dog-tooth phases at once and report their mean metrics and each")  # fmt: skip
    p.add_argument("--out", metavar="trace.csv", help="write the trace, one row per model step")
    p.add_argument("--plot", metavar="fig.png", help="write the figure (speeds, force, sleeve, force over travel)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def push_force_arg(maneuver: str | None, push_force: float | None) -> float:
    """The knob force of `--maneuver force` (N): `push_force`, or the default when not given. `--push-force`
    with another manoeuvre is a usage error (the robot pushes through its spring, a trace replays positions)."""
    if push_force is None:
        return DEFAULT_PUSH_FORCE_N
    if maneuver != "force":
        raise UsageError(
            f"--push-force applies to --maneuver force only (the manoeuvre here is {maneuver or 'the default'})"
        )
    if not (push_force > 0 and math.isfinite(push_force)):
        raise UsageError(f"--push-force {push_force:g}: must be a positive number of newtons")
    return float(push_force)


def build_maneuver(sim, spec: str, push_force: float):
    """The manoeuvre named on the command line, with defaults matched to the profile."""
    from physics.maneuvers import PositionManeuver
    from physics.simulate import default_maneuver

    if spec in ("robot", "force"):
        if not (push_force > 0 and math.isfinite(push_force)):
            raise UsageError(f"--push-force {push_force:g}: must be a positive number of newtons")
        return default_maneuver(sim, spec, push_force)
    if spec.startswith("position:"):
        from author.traces import read_csv_trace

        cols = read_csv_trace(spec.removeprefix("position:"))
        return PositionManeuver.from_samples(cols["time_s"] - cols["time_s"][0], cols["knob_position_m"], sim.dt)
    raise UsageError(f"--maneuver {spec!r}: expected {MANEUVER_HELP}")


def run(args: argparse.Namespace) -> int:
    from author.setargs import check_output_path, load_with_sets

    if not 0 < args.duration <= 30:
        raise UsageError(f"--duration {args.duration:g}: must be in (0, 30] s")
    if args.phases is not None and not 1 <= args.phases <= 100000:
        raise UsageError(f"--phases {args.phases}: must be between 1 and 100000")
    if args.phases is not None and args.maneuver.startswith("position:"):
        raise UsageError("--phases needs --maneuver robot or force (a recorded position trace has one phase)")
    push_force = push_force_arg(args.maneuver, args.push_force)
    out = check_output_path(args.out, "--out", (".csv",)) if args.out else None
    plot = check_output_path(args.plot, "--plot", PLOT_SUFFIXES) if args.plot else None
    profile = load_with_sets(args.profile, args.set)

    from physics.simulate import phase_grid, sim_input, simulate, simulate_phases

    sim = sim_input(profile, args.shift)
    maneuver = build_maneuver(sim, args.maneuver, push_force)
    trace = simulate(sim, maneuver, args.duration, record=True)
    result: dict[str, object] = {"profile": profile.id, "shift": sim.setup.name, "metrics": trace.metrics}
    if args.phases:
        per = simulate_phases(sim, maneuver, phase_grid(args.phases), args.duration)
        result["metrics"] = {k: float(v.mean()) for k, v in per.items()}
        result["per_phase"] = [{k: float(v[i]) for k, v in per.items()} for i in range(args.phases)]
    written = []
    if out is not None:
        _write(lambda: trace.write_csv(out), out, "--out")
        written.append(f"wrote the trace to {out} ({len(trace.columns['time_s'])} rows)")
    if plot is not None:
        from author.plots import plot_shift

        _write(lambda: plot_shift(trace.columns, plot, f"{profile.name}: shift {sim.setup.name}"), plot, "--plot")
        written.append(f"wrote the figure to {plot}")
    if args.json:
        result["files"] = {k: str(v) for k, v in (("trace", out), ("plot", plot)) if v is not None}
        json.dump(result, sys.stdout)
        print()
    else:
        print(format_metrics(profile.name, sim.setup.name, result["metrics"], args.phases))
        for line in written:
            print(line)
    return 0


def _write(write, path, option: str) -> None:
    from author.setargs import write_error

    try:
        write()
    except OSError as e:
        raise write_error(path, option, e) from None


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
        lines.append(f"  {label:<26} {format_value(key, value * scale):>10} {unit}".rstrip())
    return "\n".join(lines)


COUNTS = ("nibble_count", "clash")  # counts (clash: 0 or 1 per shift); a mean over tooth phases is a fraction


def format_value(key: str, value: float) -> str:
    """A metric in display units: counts as integers (a mean of counts with two decimals), the rest to 0.001."""
    if key in COUNTS:
        return f"{value:.0f}" if float(value).is_integer() else f"{value:.2f}"
    return f"{value:.3f}"
