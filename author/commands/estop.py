"""`shiftfeel estop --rig ID|'*'`: stop a rig now; waits for it to report FAULT.

Exit status 0 when every addressed online rig reported FAULT, 4 otherwise (the stop is sent anyway).
"""

from __future__ import annotations

import argparse

from author.rig_client import add_client_arguments, client_from_args
from profiles import wire


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="emergency-stop one rig or every rig",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--reason", default="e-stop from the author", help="text shown in the rig's faults")
    add_client_arguments(p, rig="wildcard", timeout_s=1.0)


def run(args: argparse.Namespace) -> int:
    wire.check_rig_id(args.rig, wildcard=True)
    with client_from_args(args) as client:
        confirmed = client.estop(args.rig, args.reason, args.timeout)
        hint = client.unreachable_hint()
    if not confirmed:
        print(f"e-stop sent, but no rig {args.rig} is online{hint}")
        return 4
    for rig, status in confirmed.items():
        if status is None:
            print(f"{rig}: e-stop sent, no FAULT reported within {args.timeout:g} s")
        else:
            print(wire.printable(f"{rig}: FAULT ({'; '.join(status.faults) or 'no reason given'})", 1000))
    return 0 if all(s is not None for s in confirmed.values()) else 4
