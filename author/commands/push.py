"""`shiftfeel push PROFILE --rig ID|'*'`: validate a profile here, send it to rigs, print each rig's answer.

The profile is checked here as `shiftfeel validate` checks it (stability included) and again by each rig.
A reply from another Zenoh node than the one that announces the rig is reported (see README, security).

Exit status: 0 every rig accepted, 2 invalid here, 3 a rig rejected it, 4 no rig (or not every online
rig) answered in time.
"""

from __future__ import annotations

import argparse

from author.rig_client import add_client_arguments, client_from_args, report_lines
from profiles import resolve_profile, wire


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="push a profile to one rig or every rig over Zenoh",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("profile", metavar="PROFILE", help="profile file (.json) or library name")
    add_client_arguments(p, rig="wildcard", timeout_s=2.0)


def run(args: argparse.Namespace) -> int:
    from profiles import validate

    profile = resolve_profile(args.profile)
    validate(profile)  # as `shiftfeel validate`, stability included: exit 2 before anything is sent
    wire.check_rig_id(args.rig, wildcard=True)
    with client_from_args(args) as client:
        result = client.push(profile, args.rig, args.timeout)
        hint = client.unreachable_hint()
    for line in report_lines(result, args.timeout, hint):
        print(line)
    return result.exit_code
