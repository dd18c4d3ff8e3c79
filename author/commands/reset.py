"""`shiftfeel reset --rig ID|'*'`: clear a rig's latched FAULT once its cause is gone.

The rig goes back through SETUP and INIT (enable, ramp-in) to RUNNING with its active profile, or answers why
not (not in FAULT, the feedback still stale or implausible, a process of the rig dead). A profile pushed while
a rig is in FAULT is refused (the reason says so): reset first, then push.
Exit status: 0 every addressed rig reset, 3 a rig refused (the reason is printed), 4 no answer.
"""

from __future__ import annotations

import argparse

from author.rig_client import add_client_arguments, client_from_args, report_lines
from profiles import wire


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="clear a rig's latched FAULT (once its cause is gone)",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    add_client_arguments(p, rig="wildcard", timeout_s=2.0)


def run(args: argparse.Namespace) -> int:
    wire.check_rig_id(args.rig, wildcard=True)
    with client_from_args(args) as client:
        result = client.reset(args.rig, args.timeout)
        hint = client.unreachable_hint()
    for line in report_lines(result, args.timeout, hint):
        print(line)
    return result.exit_code
