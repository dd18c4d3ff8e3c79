"""The virtual actuator process: the simulated drive (`runtime.virtual_drive`) on its own socketcand bus.

**Transport.** By default the process hosts a `SocketcandHub` on 127.0.0.1 (port 0: a free one) and joins it
as a python-can socketcand client, as the runtime does; `connect_port` joins an existing hub instead.

**Progress to the parent.** The driver hand lives in this process; its progress and the drive's state go to
the parent through `SharedStatus` (`runtime.actuator_status`). `VirtualActuatorProcess` wraps the spawn, the
ready wait and the clean stop.

`python -m runtime.virtual_actuator --help` runs it stand-alone.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from types import TracebackType

from physics.errors import BusOpenError, LinkError, UserError, VirtualActuatorError
from runtime.actuator_status import ActuatorSnapshot, SharedStatus
from runtime.can_link import open_bus
from runtime.driver_hand import DriverParams
from runtime.rig_processes import end_without_teardown
from runtime.rt_loop import die_with_parent
from runtime.socketcand_hub import SocketcandHub
from runtime.virtual_drive import VirtualActuator, VirtualActuatorConfig

GO_POLL_S = 0.005  # how often a spawned, waiting process looks for its `go` (s)


def run(
    config: VirtualActuatorConfig,
    status: SharedStatus | None = None,
    on_ready: Callable[[int], None] | None = None,
    stop_signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM),
    parent_pid: int = 0,
) -> dict[str, float]:
    """Host or join the hub, open the bus, run the drive until stopped; returns the final status values.

    Stops on `status.request_stop()`, when the parent is no longer `parent_pid` (0: not checked), on one of
    `stop_signals` (handlers are installed when called in the main thread) or after `config.duration_s`.
    `on_ready(port)` is called once the bus is open. Raises `BusOpenError` when the hub cannot be reached and
    `LinkError` when the bus fails while running.
    """
    signalled = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in stop_signals:
            signal.signal(signum, lambda *_: signalled.set())
    hub = None
    if config.connect_port is None:
        hub = SocketcandHub(port=config.port)
        try:
            hub.start()
        except OSError as exc:
            raise BusOpenError(f"virtual actuator: cannot listen on 127.0.0.1:{config.port}: {exc.strerror}") from exc
    port = hub.port if hub is not None else config.connect_port
    try:
        with open_bus("socketcand", config.channel, None, host="127.0.0.1", port=port) as bus:
            actuator = VirtualActuator(config, bus)
            publish = (lambda values: status.write(values)) if status is not None else None
            if status is not None:
                status.write({"port": port, **actuator.status_values()})
                status.set_ready()
            if on_ready is not None:
                on_ready(port)
            end = math.inf if config.duration_s is None else time.monotonic() + config.duration_s

            def should_stop() -> bool:
                if parent_pid and os.getppid() != parent_pid:
                    return True
                return signalled.is_set() or time.monotonic() >= end or (status is not None and status.stop_requested)

            final: dict[str, float] = {}

            def keep(values: dict[str, float]) -> None:
                final.update(values)
                if publish is not None:
                    publish(values)

            actuator.run(should_stop, keep)
            if hub is not None:
                final.update(hub_frames_relayed=hub.frames_relayed, hub_frames_dropped=hub.frames_dropped)
            final["port"] = port
            return final
    finally:
        if hub is not None:
            hub.stop()


def process_main(config: VirtualActuatorConfig, status: SharedStatus, parent_pid: int = 0) -> None:
    """Target of the actuator process (`multiprocessing`, spawn): `run()`, exit code 2 on a user error.

    Ctrl-C in a terminal reaches the whole process group; this process ignores SIGINT so that its parent
    can still ramp down and disable the drive before it asks this process to stop. SIGTERM stops it cleanly.
    The process dies with its parent (`parent_pid`, `runtime.rt_loop.die_with_parent`), and stops when it sees
    another parent (a check every cycle).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid:
        die_with_parent(parent_pid, signal.SIGKILL)
    while not status.go:  # spawned early: imported, waiting for the parent's `start()`
        if status.stop_requested or (parent_pid and os.getppid() != parent_pid):
            return
        time.sleep(GO_POLL_S)
    try:
        run(config, status, stop_signals=(signal.SIGTERM,), parent_pid=parent_pid)
    except (UserError, LinkError) as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


class VirtualActuatorProcess:
    """The actuator in its own process, seen from the parent.

    `spawn()` starts the process, which imports its modules (seconds) and waits; `start()` spawns it if need
    be, lets it open its bus and waits (bounded) until it has; `port` is then the hub's port, `snapshot()` reads
    its status, `stop()` ends it cleanly (then terminates, then kills, each bounded).
    """

    def __init__(self, config: VirtualActuatorConfig, ctx: multiprocessing.context.BaseContext | None = None):
        self.config = config
        self._ctx = ctx if ctx is not None else multiprocessing.get_context("spawn")
        self.status = SharedStatus(self._ctx)
        self._process = self._ctx.Process(
            target=end_without_teardown,
            args=(process_main, config, self.status, os.getpid()),
            name="virtual-actuator",
            daemon=True,
        )
        self.port = 0

    def spawn(self) -> None:
        """Start the process without letting it run: its imports overlap the caller's other start-up work."""
        if self._process.pid is None:
            self._process.start()

    def start(self, timeout_s: float = 20.0) -> int:
        self.spawn()
        self.status.let_go()
        deadline = time.monotonic() + timeout_s
        while not self.status.ready:
            self._process.join(0.02)  # returns at once when the process ends
            if not self._process.is_alive():
                raise VirtualActuatorError(
                    f"virtual actuator process exited with code {self._process.exitcode} before it was ready"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise VirtualActuatorError(f"virtual actuator process not ready within {timeout_s} s")
        self.port = self.status.snapshot().port
        return self.port

    def snapshot(self) -> ActuatorSnapshot:
        return self.status.snapshot()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def join(self, timeout_s: float) -> int | None:
        """Wait up to `timeout_s` for the process to end by itself; its exit code, None if still running."""
        self._process.join(timeout_s)
        return self._process.exitcode

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode

    def is_alive(self) -> bool:
        return self._process.is_alive()

    def kill(self) -> None:
        """SIGKILL, as a crashed drive (for fault tests)."""
        self._process.kill()
        self._process.join(5.0)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Ask the process to stop and wait; returns its exit code."""
        if self._process.pid is None:
            return None
        self.status.request_stop()
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(2.0)
        return self._process.exitcode

    def __enter__(self) -> VirtualActuatorProcess:
        if self._process.pid is None:
            self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """`python -m runtime.virtual_actuator`: run the drive stand-alone until SIGINT/SIGTERM or --duration."""
    parser = argparse.ArgumentParser(
        prog="python -m runtime.virtual_actuator",
        description="Simulated two-axis lever drive on a socketcand loopback bus (runtime/actuator.dbc).",
    )
    parser.add_argument("--port", type=int, default=0, help="port of the hub to host on 127.0.0.1 (0: a free one)")
    parser.add_argument("--connect", type=int, metavar="PORT", help="join the socketcand hub at 127.0.0.1:PORT")
    parser.add_argument("--channel", default="can0", help="socketcand channel name (default can0)")
    parser.add_argument("--driver", metavar="SEQUENCE", help="gear sequence of the scripted hand, like N-1-2-3")
    parser.add_argument(
        "--driver-force",
        type=float,
        default=DriverParams.force_limit_N,
        metavar="N",
        help="force limit of the hand, N (default %(default)s)",
    )
    parser.add_argument(
        "--driver-speed",
        type=float,
        default=DriverParams.speed_m_s,
        metavar="M_S",
        help="hand speed along the gate, m/s (default %(default)s)",
    )
    parser.add_argument(
        "--dwell",
        type=float,
        default=DriverParams.dwell_s,
        metavar="S",
        help="time in each gear, s (default %(default)s)",
    )
    parser.add_argument("--human", action="store_true", help="vary force, timing and overshoot (seeded)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the hand and the load-cell noise")
    parser.add_argument(
        "--command-timeout-ms", type=float, default=50.0, help="drive command timeout, ms (default %(default)s)"
    )
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--json", action="store_true", help="print a JSON summary at exit")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        driver = DriverParams(
            force_limit_N=args.driver_force,
            speed_m_s=args.driver_speed,
            dwell_s=args.dwell,
            human=args.human,
            seed=args.seed,
        )
        config = VirtualActuatorConfig(
            port=args.port,
            connect_port=args.connect,
            channel=args.channel,
            driver_sequence=args.driver,
            driver=driver,
            seed=args.seed,
            command_timeout_s=args.command_timeout_ms * 1e-3,
            duration_s=args.duration,
        )
        final = run(
            config,
            on_ready=lambda port: print(
                f"virtual actuator on socketcand 127.0.0.1:{port} channel {args.channel}", flush=True
            ),
        )
    except (UserError, LinkError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", 2)
    if args.json:
        final["cpu_fraction"] = final["cpu_s"] / final["wall_s"] if final.get("wall_s") else 0.0
        print(json.dumps(final, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
