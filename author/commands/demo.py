"""`shiftfeel demo`: a virtual rig, library profiles felt in turn over Zenoh, rig metrics against the model.

It starts the edge runtime as its own process (`shiftfeel rig --virtual`: the 1 kHz loop, a virtual actuator
on a CAN hub, a scripted driver hand shifting N-1-N-2-..., and a Zenoh side listening on a free port on
127.0.0.1), then, as an author over Zenoh only, pushes the profiles one after the other (an A/B
presentation; each push waits until the knob has just arrived in neutral, so the rig's crossfade is over
before the next shift), records the rig's telemetry during each turn, and prints per profile the
synchronization metrics of both sides:

- rig: the load cell (the scripted hand's force on the knob) during the hand's shifts;
- offline: the same JAX model run on the knob motion the rig recorded, its knob force passed through the
  drive's force bandwidth (the virtual drive's first-order force loop) as the load cell sees it.

While it starts it prints each stage as it happens. The rig runs exactly as long as the demo needs it:
the demo ends it (SIGTERM; the rig stops cleanly and reports its summary). Each turn takes its share of the
time; where the rig has not completed a synchronization by then (a heavy knob, a slow hand on a loaded
machine) it goes on until it has, as long as every later turn keeps its minimum turn time. Kinds
alternate (physical, behavioural, ...): a profile of another kind starts the model from its initial state,
which makes the replay like for like.

--seconds N is the time of the presentation, from the moment the rig runs (the start-up before it is
bounded by its own timeout); --json prints the summary as JSON (the stages then go to stderr).
Exit status: 0; 3 when the rig faulted or a profile was not acknowledged (one line names it); 1 or 2 for
bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys

from author.demo_rig import MIN_TURN_S, OFFLINE_RESERVE_S, DemoRun, free_port
from author.demo_text import summary_text
from physics.errors import DemoError

DEFAULT_PROFILES = ("fwd-midsize", "crisp-sport", "rwd-sports", "soft-comfort")
DEFAULT_SECONDS = 60.0


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(
        name,
        help="virtual rig, profiles felt in turn over Zenoh, rig metrics against the offline model",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--seconds",
        type=float,
        default=DEFAULT_SECONDS,
        metavar="N",
        help=f"time of the presentation once the rig runs, s (default {DEFAULT_SECONDS:g})",
    )
    p.add_argument(
        "--profiles",
        default=",".join(DEFAULT_PROFILES),
        metavar="A,B,...",
        help=f"library names or files, in order (default {','.join(DEFAULT_PROFILES)})",
    )
    p.add_argument("--rig-id", default="demo", metavar="ID", help="id of the demo rig (default demo)")
    p.add_argument("--port", type=int, metavar="P", help="Zenoh port on 127.0.0.1 (default: a free one)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON (the stages go to stderr)")
    p.add_argument("--telemetry", metavar="FILE", help="also write the telemetry the demo received (.mf4 or .csv)")


def run(args: argparse.Namespace) -> int:
    from author.setargs import check_output_path, load_profile_arg
    from physics.errors import UsageError, UserError
    from profiles import wire

    if not (math.isfinite(args.seconds) and args.seconds > 0):
        raise UsageError(f"--seconds {args.seconds:g}: must be a positive number of seconds")
    try:
        wire.check_rig_id(args.rig_id)
    except UserError as e:
        raise UsageError(f"--rig-id: {e}") from None
    names = [n.strip() for n in args.profiles.split(",") if n.strip()]
    if not names:
        raise UsageError("--profiles: give at least one profile, like fwd-midsize,crisp-sport")
    profiles = [load_profile_arg(n) for n in names]
    need = OFFLINE_RESERVE_S + MIN_TURN_S * len(profiles)
    if args.seconds < need:
        raise UsageError(
            f"--seconds {args.seconds:g}: {len(profiles)} profiles need at least {need:g} s "
            f"({MIN_TURN_S:g} s each and {OFFLINE_RESERVE_S:g} s for the replay and the rig's stop)"
        )
    if args.port is not None and not 1 <= args.port <= 65535:
        raise UsageError(f"--port {args.port}: must be 1-65535")
    telemetry = check_output_path(args.telemetry, "--telemetry", (".mf4", ".csv")) if args.telemetry else None
    port = args.port or free_port()
    demo = DemoRun(args, profiles, port, sys.stderr if args.json else sys.stdout)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt  # the same clean-up as Ctrl-C

    old = signal.signal(signal.SIGTERM, on_term)
    try:
        summary = demo.run()
    except DemoError as e:
        raise UserError(f"demo: {e}{demo.rig_cause()}") from None
    finally:
        demo.close()
        signal.signal(signal.SIGTERM, old)
    if telemetry is not None:
        from author.rig_client import write_telemetry

        write_telemetry(demo.records, telemetry, args.rig_id)
        demo.stage(f"wrote the telemetry to {telemetry} ({len(demo.records)} records)")
    if args.json:
        print(json.dumps(summary))
    else:
        print(summary_text(summary))
    if summary["faults"]:
        print(f"error: demo: the rig faulted: {summary['fault'] or 'see its transitions'}", file=sys.stderr)
        return 3
    return 0
