"""`shiftfeel rigs`: the online rigs with their state, active profile and faults.

Text from the rigs is printed with control characters escaped. A status from another Zenoh node than the one
whose liveliness token announces the rig, or a rig announced by several nodes, is reported as a warning.
"""

from __future__ import annotations

import argparse
import json

from author.rig_client import RigInfo, add_client_arguments, client_from_args
from profiles import wire


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="list the online rigs",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--json", action="store_true", help="print the rigs and their status as JSON")
    add_client_arguments(p, rig=None, timeout_s=1.0)


def run(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        rigs = client.rigs(args.timeout)
        hint = client.unreachable_hint()
    if args.json:
        print(json.dumps([_as_json(r) for r in rigs], indent=2))
        return 0
    if not rigs:
        print(f"no rig online{hint}")
        return 0
    rows = [("RIG", "STATE", "PROFILE", "KIND", "HASH", "FAULTS")] + [
        tuple(wire.printable(cell, 300) for cell in _row(r)) for r in rigs
    ]
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]) - 1)]
    for row in rows:
        print("  ".join(cell.ljust(w) for cell, w in zip(row, widths, strict=False)) + "  " + row[-1])
    for info in rigs:
        for warning in info.warnings:
            print(wire.printable(warning, 400))
    return 0


def _row(info: RigInfo) -> tuple[str, ...]:
    s = info.status
    if s is None:
        return (info.rig, "?", "(no status)", "-", "-", "-")
    if s.active is None:
        return (info.rig, s.state, "-", "-", "-", "; ".join(s.faults) or "-")
    return (
        info.rig,
        s.state,
        f'{s.active.id} "{s.active.name}"',
        s.active.kind,
        s.active.hash[:12],
        "; ".join(s.faults) or "-",
    )


def _as_json(info: RigInfo) -> dict:
    status = None if info.status is None else json.loads(info.status.to_bytes())
    return {"rig": info.rig, "status": status, "warnings": list(info.warnings)}
