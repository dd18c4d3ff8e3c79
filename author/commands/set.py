"""`shiftfeel set --rig ID NAME=VALUE...`: change values of a rig's active profile live.

VALUE is in the parameter's SI unit (as in profile files); lists and choice names work too
(`gate.layout=5+R`). The change is checked here against each rig's active profile as `shiftfeel validate`
checks a profile (stability included), and again by the rig.
Exit status as for `push`: 0 accepted, 2 invalid here, 3 rejected, 4 no answer.
"""

from __future__ import annotations

import argparse

from author.rig_client import add_client_arguments, check_updates, client_from_args, report_lines
from author.setargs import parse_assignments
from physics.errors import ProfileError, UserError
from profiles import validate, wire


def check_against_active(client, rig: str, updates: dict[str, object], timeout_s: float) -> None:
    """Validate the change on each addressed rig's active profile; raises `ProfileError` (exit 2) naming the rig
    and the field. A rig that has no active profile or does not answer is left to refuse it itself."""
    for rig_id, active in sorted(client.active_profiles(rig, timeout_s).items()):
        if isinstance(active, UserError):
            continue
        try:
            validate(active.with_values(updates, where="params"))
        except ProfileError as e:
            raise ProfileError([type(p)(f"{rig_id}: {p.field}", p.message) for p in e.problems]) from None


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="change parameters of a rig's active profile live",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("assignments", nargs="+", metavar="NAME=VALUE", help="e.g. limits.max_force=150")
    add_client_arguments(p, rig="wildcard", timeout_s=2.0)


def run(args: argparse.Namespace) -> int:
    updates = parse_assignments(args.assignments, "set")
    check_updates(updates)
    wire.encode_params(updates)
    wire.check_rig_id(args.rig, wildcard=True)
    with client_from_args(args) as client:
        check_against_active(client, args.rig, updates, args.timeout)
        result = client.set_params(args.rig, updates, args.timeout)
        hint = client.unreachable_hint()
    for line in report_lines(result, args.timeout, hint):
        print(line)
    return result.exit_code
