"""`shiftfeel diff A B`: parameter and metric differences of two profiles, side by side."""

from __future__ import annotations

import argparse
import json
import sys


def add_parser(sub, name: str) -> None:
    p = sub.add_parser(name, help="compare two profiles: parameters and metrics side by side", description=__doc__)
    p.add_argument("a", help="profile file or library name")
    p.add_argument("b", help="profile file or library name")
    p.add_argument("--shift", help="shift to simulate for the metrics (default: each profile's own)")
    p.add_argument("--no-metrics", action="store_true", help="compare parameters only (no simulation)")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def parameter_differences(a, b) -> list[dict[str, object]]:
    """Every value that differs between the two profiles (names of either; '-' where a kind lacks it)."""
    ja = {**a.to_dict()["gate"], **a.to_dict()["parameters"], **a.to_dict()["operating"], **a.to_dict()["limits"]}
    jb = {**b.to_dict()["gate"], **b.to_dict()["parameters"], **b.to_dict()["operating"], **b.to_dict()["limits"]}
    rows = []
    for name in [*ja, *(n for n in jb if n not in ja)]:
        x, y = ja.get(name, "-"), jb.get(name, "-")
        if x != y:
            unit = next((pset[name].unit for pset in _param_sets(a, b) if name in pset), "")
            unit = "" if isinstance(x, str) or isinstance(y, str) else unit  # a choice has no unit
            rows.append({"name": name, "a": x, "b": y, "unit": unit})
    return rows


def _param_sets(a, b):
    """The parameter sets of both profiles' sections: their models', the gate's, operating's and limits'."""
    from physics import GATE_PARAMS, LIMITS_PARAMS, OPERATING_PARAMS

    return (a.param_set, b.param_set, GATE_PARAMS, OPERATING_PARAMS, LIMITS_PARAMS)


def run(args: argparse.Namespace) -> int:
    from author.setargs import load_profile_arg
    from physics.errors import UsageError

    if args.no_metrics and args.shift is not None:
        raise UsageError("--shift picks the shift simulated for the metrics: leave it out with --no-metrics")
    a, b = load_profile_arg(args.a), load_profile_arg(args.b)
    result: dict[str, object] = {
        "a": a.id,
        "b": b.id,
        "kinds": [a.kind, b.kind],
        "parameters": parameter_differences(a, b),
    }
    if not args.no_metrics:
        from physics.simulate import default_maneuver, sim_input, simulate

        metrics, shifts = [], []
        for p in (a, b):
            sim = sim_input(p, args.shift)
            shifts.append(sim.setup.name)
            metrics.append(simulate(sim, default_maneuver(sim, "robot"), 1.0, record=False).metrics)
        result["shifts"] = shifts
        result["maneuver"] = "robot"
        result["metrics"] = [
            {"name": k, "a": metrics[0][k], "b": metrics[1][k], "delta": metrics[1][k] - metrics[0][k]}
            for k in metrics[0]
        ]
    if args.json:
        json.dump(result, sys.stdout)
        print()
        return 0
    from author.display import DISPLAY, format_value

    print(f"{'parameter':<34} {a.id:>22} {b.id:>22}")
    for r in result["parameters"]:
        print(f"{r['name']:<34} {_fmt(r['a']):>22} {_fmt(r['b']):>22} {r['unit']}")
    if "metrics" in result:
        sa, sb = result["shifts"]
        shift = f"shift {sa}" if sa == sb else f"shifts {sa} ({a.id}) and {sb} ({b.id})"
        print(f"\nmetrics of one simulated {shift}, robot manoeuvre, 1 s:")
        print(f"{'metric':<34} {a.id:>22} {b.id:>22} {'b - a':>12}")
        for m in result["metrics"]:
            label, unit, scale = DISPLAY.get(m["name"], (m["name"], "", 1.0))
            va, vb, vd = (format_value(m["name"], m[k] * scale) for k in ("a", "b", "delta"))
            print(f"{label:<34} {va:>22} {vb:>22} {vd:>12} {unit}".rstrip())
    return 0


def _fmt(v: object) -> str:
    if isinstance(v, list):
        text = ",".join(f"{x:g}" for x in v)
        return text if len(text) <= 22 else text[:19] + "..."
    return f"{v:g}" if isinstance(v, float | int) else str(v)
