"""`shiftfeel author`: serve the authoring studio (a viser web UI) for feels, fits and rigs.

Binds to 127.0.0.1 unless `--host` says otherwise, prints the URL with the port it really got (a busy
port becomes the next free one; `--port 0` picks any), and talks to rigs over Zenoh (`--connect`, by
default tcp/127.0.0.1:7447). Stop it with Ctrl-C.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
import threading

from physics.errors import UserError


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    from profiles.wire import add_zenoh_arguments

    p = subparsers.add_parser(
        name,
        help="serve the authoring studio (web UI) for profiles, simulations, fits and rigs",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--host", default="127.0.0.1", help="address to serve on (default 127.0.0.1; 0.0.0.0: every one)")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (default 8080; 0: any free port)")
    p.add_argument(
        "--profile",
        default="fwd-midsize",
        metavar="PROFILE",
        help="profile every new browser tab starts with (file or library name)",
    )
    p.add_argument("--save-dir", default=".", metavar="DIR", help="where 'Save' writes ID.json (default: here)")
    p.add_argument(
        "--no-warm-up", action="store_true", help="do not compile the common simulations in the background at start"
    )
    add_zenoh_arguments(p)


def run(args: argparse.Namespace) -> int:
    from profiles import wire

    if not 0 <= args.port <= 65535:
        raise UserError(f"--port {args.port}: must be 0-65535")
    config = wire.config_from_args(args, "author")
    from author.studio import Studio
    from author.studio.app import DEFAULT_WARM_UP

    studio = Studio(
        host=args.host,
        port=args.port,
        zenoh_config=config,
        prefix=args.prefix,
        start_profile=args.profile,
        save_dir=args.save_dir,
        warm_up=() if args.no_warm_up else DEFAULT_WARM_UP,
    )
    stop = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        print(f"shiftfeel studio at {studio.url} (port {studio.port})", flush=True)
        if studio.link is None:
            print(f"no rigs: {studio.link_error}", file=sys.stderr, flush=True)
        else:
            endpoints = ", ".join(studio.link.endpoints) or "no endpoint"
            print(f"rigs over Zenoh via {endpoints}, prefix {args.prefix}", flush=True)
        with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C is the way to stop serving
            stop.wait()
    finally:
        signal.signal(signal.SIGTERM, previous)
        studio.close()
    return 0
