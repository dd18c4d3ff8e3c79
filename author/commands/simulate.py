"""`shiftfeel simulate`: one shift of a profile offline, metrics, trace CSV and plot."""

from __future__ import annotations

import argparse
import json
import sys

from author.display import format_metrics
from author.maneuver_spec import DEFAULT_PUSH_FORCE_N, MANEUVER_HELP, build_maneuver, push_force_arg
from physics.errors import UsageError

PLOT_SUFFIXES = (".png", ".pdf", ".svg", ".jpg", ".jpeg", ".tif", ".tiff", ".webp", ".eps")


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="simulate one shift of a profile offline", description=__doc__)
    p.add_argument("profile", help="profile file or library name")
    p.add_argument("--shift", help="shift A-B, e.g. 1-2, 4-5, N-2 (default: the profile's)")
    p.add_argument("--maneuver", default="robot", help=MANEUVER_HELP)
    p.add_argument(
        "--push-force",
        type=float,
        metavar="N",
        help=f"knob force of --maneuver force, N (default {DEFAULT_PUSH_FORCE_N:g})",
    )
    p.add_argument("--duration", type=float, default=1.0, metavar="S", help="simulated time, s (default 1)")
    p.add_argument("--set", action="append", metavar="NAME=VALUE", help="change a value (repeatable)")
    p.add_argument(
        "--phases",
        type=int,
        metavar="N",
        help="run N initial dog-tooth phases at once and report their mean metrics and each",
    )
    p.add_argument("--out", metavar="trace.csv", help="write the trace, one row per model step")
    p.add_argument("--plot", metavar="fig.png", help="write the figure (speeds, force, sleeve, force over travel)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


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

    from physics.phases import phase_grid, simulate_phases
    from physics.simulate import sim_input, simulate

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
