"""`shiftfeel rig`: run the edge runtime, on a CAN actuator or on the virtual one (`--virtual`).

The CAN bus comes from the command line (`--can-interface`, `--can-channel`, `--can-bitrate`) or the rig
configuration file (`--config rig.toml`, see runtime/config/rig.example.toml), explicitly: python-can's own
configuration files and environment variables are not read. The resolved settings are logged at start.

With `--rig-id` (or `--listen`/`--connect`) the rig joins Zenoh: it takes profiles and live parameter changes,
publishes status and telemetry, and obeys an e-stop. `--duration S` ends the run after S seconds; with a
`--driver` sequence and no duration it ends when the hand has finished. `--json` prints one JSON summary at
exit. `--log FILE` records signals (`.mf4`, `.csv`) or raw CAN frames (`.blf`, `.asc`, `.trc`, `.log`).

Exit status: 0, 3 when the run had a fault, 1 or 2 for bad input (one line, `error: ...`).
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import threading
import time

log = logging.getLogger("shiftfeel.rig")

EXIT_WITHOUT_TEARDOWN = True  # `run` has stopped the rig, closed Zenoh and the recordings when it returns
STATUS_CHECK_S = 0.05
OVERRUN_WARNING_PERIOD_S = 5.0
DRIVER_SETTLE_S = 0.5


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    from profiles import DEFAULT_PROFILE, wire

    p = subparsers.add_parser(
        name,
        help="run the real-time rig (CAN actuator or --virtual)",
        description=__doc__.replace("`", ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "--profile",
        metavar="P",
        help=f"profile file or library name (default {DEFAULT_PROFILE})",
    )
    p.add_argument("--rate-hz", type=float, metavar="HZ", help="loop rate (default 1000, or the config's)")
    p.add_argument("--config", metavar="FILE", help="rig configuration (TOML)")
    can = p.add_argument_group("CAN bus (any python-can interface)")
    can.add_argument("--can-interface", metavar="I", help="socketcan, pcan, kvaser, vector, ...")
    can.add_argument("--can-channel", metavar="C", help="can0, PCAN_USBBUS1, 0, ...")
    can.add_argument("--can-bitrate", type=int, metavar="B", help="bit/s, e.g. 1000000")
    virt = p.add_argument_group("virtual actuator")
    virt.add_argument("--virtual", action="store_true", help="run the simulated actuator instead of a CAN bus")
    virt.add_argument("--driver", metavar="SEQUENCE", help="scripted hand's gear sequence, like N-1-2-3-4-5-4-3")
    virt.add_argument("--driver-force", type=float, metavar="N", help="force limit of the hand, N")
    virt.add_argument("--human", action="store_true", help="the hand varies force and timing (seeded)")
    virt.add_argument("--seed", type=int, help="seed of the hand and the load-cell noise (default 0)")
    run_g = p.add_argument_group("run")
    run_g.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    run_g.add_argument(
        "--log",
        action="append",
        default=[],
        metavar="FILE",
        help="record signals (.mf4, .csv) or raw CAN (.blf, .asc, .trc, .log); repeatable",
    )
    run_g.add_argument("--json", action="store_true", help="print a JSON summary at exit")
    run_g.add_argument(
        "--self-test",
        action="store_true",
        help="measure whether this machine holds the rate (bare loop, runtime loop, renderer ticks)",
    )
    run_g.add_argument(
        "--seconds",
        type=float,
        default=None,
        metavar="S",
        help="--self-test: seconds of each measurement (default 3 and 6)",
    )
    p.add_argument(
        "--rig-id", metavar="ID", help=f"join Zenoh as this rig (default endpoint: listen on {wire.DEFAULT_ENDPOINT})"
    )
    wire.add_zenoh_arguments(p)


def _overrides(args: argparse.Namespace) -> dict[str, object]:
    from .config import VIRTUAL_SAFETY

    out: dict[str, object] = {
        "loop.rate_hz": args.rate_hz,
        "can.interface": args.can_interface,
        "can.channel": args.can_channel,
        "can.bitrate": args.can_bitrate,
    }
    if args.virtual and args.config is None:
        out.update(VIRTUAL_SAFETY)
    return out


# the options a self-test does not use (it runs its own bare loop and virtual rig with the loop settings of
# --config and --rate-hz): (flag, attribute)
_NOT_WITH_SELF_TEST = (
    ("--profile", "profile"),
    ("--driver", "driver"),
    ("--driver-force", "driver_force"),
    ("--human", "human"),
    ("--seed", "seed"),
    ("--duration", "duration"),
    ("--log", "log"),
    ("--rig-id", "rig_id"),
    ("--listen", "listen"),
    ("--connect", "connect"),
    ("--zenoh-config", "zenoh_config"),
)


def _check_option_pairs(args: argparse.Namespace) -> None:
    """An option that applies only with another is a usage error naming both."""
    from physics.errors import UsageError

    if args.self_test:
        unused = [flag for flag, key in _NOT_WITH_SELF_TEST if getattr(args, key) not in (None, False, [])]
        if unused:
            raise UsageError(
                f"{', '.join(unused)}: not used by --self-test (it measures a bare loop and its own virtual rig "
                "with the loop settings of --config and --rate-hz)"
            )
    elif args.seconds is not None:
        raise UsageError("--seconds applies to --self-test (the time of each measurement); a rig runs --duration S")
    if args.seed is not None and not args.virtual:
        raise UsageError("--seed applies to --virtual (the scripted hand and the load-cell noise): add --virtual")


def run(args: argparse.Namespace) -> int:
    from physics.errors import DriverError, UsageError, UserError
    from profiles import DEFAULT_PROFILE, resolve_profile, wire

    from .config import load_config

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    _check_option_pairs(args)
    if args.rig_id is not None:
        try:
            wire.check_rig_id(args.rig_id)
        except UserError as e:
            raise UsageError(f"--rig-id: {e}") from None
    if args.duration is not None and not args.duration > 0:
        raise UserError(f"--duration {args.duration}: must be a positive number of seconds")
    if args.virtual and any(getattr(args, k) is not None for k in ("can_interface", "can_channel", "can_bitrate")):
        raise UserError(
            "--virtual runs the simulated actuator on its own bus; leave out --can-interface, "
            "--can-channel and --can-bitrate"
        )
    if not args.virtual and (args.driver or args.driver_force is not None or args.human):
        raise UserError("--driver, --driver-force and --human drive the virtual actuator: add --virtual")
    if not args.driver and (args.driver_force is not None or args.human):
        raise UserError("--driver-force and --human shape the scripted hand's shifts: add --driver SEQUENCE")
    cfg = load_config(args.config, _overrides(args))
    if args.self_test:
        from .selftest import run_self_test

        report = run_self_test(cfg, seconds=args.seconds)
        print(json.dumps(report, indent=2) if args.json else report["text"])
        return 0 if report["holds_rate"] else 3
    from profiles.stability import validate

    profile = resolve_profile(args.profile or DEFAULT_PROFILE)
    if args.driver:  # before the validation, which may compile for seconds
        from .driver_hand import gate_positions, parse_sequence

        try:
            parse_sequence(args.driver, gate_positions(profile.gate))
        except DriverError as e:
            raise UsageError(f"--driver: {e}") from None
    validate(profile)  # as `shiftfeel validate` and as every profile the rig receives over Zenoh
    return _run_rig(args, cfg, profile)


def _run_rig(args: argparse.Namespace, cfg, profile) -> int:
    from .supervisor import Rig, VirtualOptions

    virtual = None
    if args.virtual:
        seed = 0 if args.seed is None else args.seed
        virtual = VirtualOptions(driver=args.driver, driver_force_N=args.driver_force, human=args.human, seed=seed)
    stop = threading.Event()
    reason = ["duration reached"]

    def on_signal(signum: int, frame: object) -> None:
        reason[0] = signal.Signals(signum).name
        stop.set()

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    rig = Rig(cfg, profile, virtual=virtual, logs=args.log)
    node = session = None
    zenoh_side = bool(args.rig_id or args.listen or args.connect or args.zenoh_config)
    warm = None
    try:
        if zenoh_side:
            # the validator compiles (or loads) its simulation in this process while the loop process loads its
            # renderers on its own CPU: the two overlap instead of one after the other
            from profiles import wire

            from .zenoh_rig import ValidatorWarmUp

            warm = ValidatorWarmUp(wire.check_rig_id(args.rig_id or "rig"), profile).start()
        rig.start()
        if warm is not None:
            warm.wait()
            node, session = _start_zenoh(args, rig)
        _supervise(args, rig, stop, reason)
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        if node is not None:
            node.close()
            session.close()
        rig.stop()
    summary = rig.summary()
    if args.json:
        print(json.dumps(summary))
    else:
        print(_text_summary(summary))
    return 3 if summary["faults"] else 0


def _start_zenoh(args: argparse.Namespace, rig):
    """The rig's Zenoh node, its validator already warm (`ValidatorWarmUp`), and the session it runs on."""
    from profiles import wire

    from .zenoh_rig import RigNode

    rig_id = wire.check_rig_id(args.rig_id or "rig")
    config = wire.config_from_args(args, "rig")
    if warning := wire.open_rig_warning(config):
        log.warning("%s", warning)
    session = wire.open_session(config)
    node = RigNode(session, rig_id, rig, prefix=wire.check_prefix(args.prefix), warm_validator=False).start()
    log.info("rig %s on Zenoh (prefix %s)", rig_id, args.prefix)
    rig.on_event = lambda ev: node.status_changed() if ev["event"] == "state" else None
    return node, session


def _supervise(args: argparse.Namespace, rig, stop: threading.Event, reason: list[str]) -> None:
    end = time.monotonic() + args.duration if args.duration is not None else None
    driver_done_at = None
    last_warn, last_overruns = time.monotonic(), 0
    while not stop.wait(STATUS_CHECK_S):
        rig.poll()
        now = time.monotonic()
        if end is not None and now >= end:
            break
        if rig.process_fault:
            reason[0] = f"FAULT: {rig.process_fault}"  # the rest shuts down (Rig.stop, bounded)
            break
        if end is None and args.driver and rig.actuator is not None:
            try:
                snap = rig.actuator.snapshot()
            except RuntimeError as e:  # the actuator died mid-write: the next poll sees it gone
                log.warning("%s", e)
                continue
            if snap.driver_finished and driver_done_at is None:
                driver_done_at = now
            if driver_done_at is not None and now - driver_done_at > DRIVER_SETTLE_S:
                reason[0] = "driver sequence finished"
                break
        if now - last_warn >= OVERRUN_WARNING_PERIOD_S:
            st = rig.read_status()
            if st["overruns"] > last_overruns:
                log.warning(
                    "%d missed deadlines in the last %.0f s (lateness p99 %.0f us)",
                    st["overruns"] - last_overruns,
                    now - last_warn,
                    st["lateness_p99_us"],
                )
            last_warn, last_overruns = now, int(st["overruns"])
    log.info("stopping: %s", reason[0])


def _text_summary(s: dict) -> str:
    lines = [
        f"ticks {s['ticks']}, missed deadlines {s['overruns']}, faults {s['faults']}, state {s['state']}",
        f"gear {s['gear']}, shifts completed {s['shifts_completed']}, max command force {s['max_command_force_N']} N",
        f"tick compute p50 {s['tick_compute_us']['p50']:.0f} us, p99 {s['tick_compute_us']['p99']:.0f} us; "
        f"lateness p50 {s['lateness_us']['p50']:.0f} us, p99 {s['lateness_us']['p99']:.0f} us",
        f"bad frames {s['bad_frames']}",
    ]
    if s.get("fault"):
        lines.append(f"fault: {s['fault']}")
    lines += [f"process: {text}" for text in s.get("process_exits", ()) if text != s.get("fault")]
    return "\n".join(lines)
