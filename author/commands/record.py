"""`shiftfeel record --rig ID --seconds S --out FILE.mf4|.csv`: record a rig's telemetry.

Lost records are counted from the sequence numbers and reported; the file holds the records received,
sorted by sequence number. Exit status 4 when the rig is not online or sends nothing.
"""

from __future__ import annotations

import argparse

from author.rig_client import add_client_arguments, client_from_args


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="record a rig's telemetry to MF4 or CSV",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--seconds", type=float, required=True, metavar="S", help="how long to record")
    p.add_argument("--out", required=True, metavar="FILE", help="output file, .mf4 (asammdf) or .csv")
    add_client_arguments(p, rig="id", timeout_s=1.0)


def run(args: argparse.Namespace) -> int:
    with client_from_args(args) as client:
        summary = client.record(args.rig, args.seconds, args.out, args.timeout)
    print(summary)
    return 0
