"""The command-line options of the commands that talk to rigs, and the client they configure."""

from __future__ import annotations

import argparse
from collections.abc import Callable

from physics.errors import UserError
from profiles import wire

from .client import RigClient


def add_client_arguments(parser: argparse.ArgumentParser, *, rig: str | None, timeout_s: float) -> None:
    """`--rig` (None: no such option; "wildcard": an id or '*'; "id": an id), `--timeout` and the Zenoh options."""
    if rig == "wildcard":
        parser.add_argument(
            "--rig", required=True, metavar="ID", type=_rig_argument(True), help="rig id, or '*' for every online rig"
        )
    elif rig == "id":
        parser.add_argument("--rig", required=True, metavar="ID", type=_rig_argument(False), help="rig id")
    parser.add_argument(
        "--timeout",
        type=float,
        default=timeout_s,
        metavar="S",
        help=f"seconds to wait for the rigs (default {timeout_s:g})",
    )
    wire.add_zenoh_arguments(parser)


def _rig_argument(wildcard: bool) -> Callable[[str], str]:
    """An argparse type for `--rig`: a bad id is a usage error (one line, exit 2)."""

    def check(text: str) -> str:
        try:
            return wire.check_rig_id(text, wildcard=wildcard)
        except UserError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return check


def client_from_args(args: argparse.Namespace) -> RigClient:
    """A client on a session configured from the options of `add_client_arguments`."""
    return RigClient.open(wire.config_from_args(args, "author"), args.prefix)
