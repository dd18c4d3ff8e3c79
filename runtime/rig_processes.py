"""The rig's processes besides the supervisor: starting the socketcand hub, their real-time settings, watching
for deaths and stopping them within a bound.

A death of a watched process is a FAULT of the rig (`ProcessWatch`); a process stopped on purpose is no
longer watched. Every stop is bounded: the process gets its time to end by itself, then it is terminated,
then killed.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable
from multiprocessing.context import BaseContext
from multiprocessing.process import BaseProcess
from typing import Any

from physics.errors import RigError

from .config import RigConfig
from .rt_loop import auto_cpu, die_with_parent

log = logging.getLogger(__name__)

HUB_START_TIMEOUT_S = 30.0


def companion_cpus(cfg: RigConfig) -> set[int] | None:
    """The CPUs for the virtual rig's hub and actuator: those allowed here except the loop's (None when the loop
    is not pinned or has the only CPU)."""
    loop_cpu = cfg.loop.cpu_index(auto_cpu())
    others = set(os.sched_getaffinity(0)) - {loop_cpu}
    return others if loop_cpu is not None and others else None


def realtime_process(pid: int, priority: int, cpus: set[int] | None = None) -> str:
    """SCHED_FIFO for every thread of another process, pinned to `cpus` when given; one line saying what was
    done. The virtual rig's hub runs one step below the loop and the actuator two (so a busy machine does not
    stall the simulated drive, and the hub, the bus, forwards a frame even while the drive computes), both on
    the CPUs the loop does not use, so that no frame waits for the loop's next sleep."""
    if priority <= 0 and cpus is None:
        return f"process {pid}: left at SCHED_OTHER"
    done: list[str] = []
    tids: list[int] = []
    try:
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        if cpus is not None:
            for tid in tids:
                os.sched_setaffinity(tid, cpus)
            done.append(f"pinned to CPUs {','.join(map(str, sorted(cpus)))}")
        if priority > 0:
            for tid in tids:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
            done.insert(0, f"SCHED_FIFO priority {priority}")
    except PermissionError:
        done.append("SCHED_FIFO not permitted")
    except (FileNotFoundError, ProcessLookupError):
        return f"process {pid}: gone"
    except OSError as e:
        done.append(f"{e.strerror}")
    return f"process {pid}: {', '.join(done)} ({len(tids)} threads)"


def end_without_teardown(target: Callable[..., object], *args: object) -> None:
    """Target of a rig child process (spawn): run `target(*args)`, flush the logs and the standard streams, then
    end the process with `os._exit`, its exit code as `multiprocessing` gives it (0 on return, `SystemExit`'s code,
    1 after an uncaught exception, whose traceback is printed). The interpreter's teardown is skipped: with JAX
    loaded it takes 0.5-1.4 s, time the rig's stop after a fault cannot spare. The targets close what they opened
    (shared memory, the bus, recordings, pipes) before they return."""
    code = 0
    try:
        target(*args)
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):  # closed or gone: nothing left to write
                stream.flush()
    os._exit(code)


def hub_main(conn: Any, stop: Any, parent_pid: int) -> None:
    """Target of the hub process: a socketcand hub on 127.0.0.1, its port sent through `conn`; it runs until
    `stop` (the read end of a pipe) reads the end of file: the supervisor closed its end, or died. It dies with
    the supervisor in any case (`die_with_parent`). A pipe, not a `multiprocessing.Event`: an Event's `set()`
    waits for every waiter to wake, forever when a waiter was killed."""
    from .socketcand_hub import SocketcandHub

    die_with_parent(parent_pid, signal.SIGKILL)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with SocketcandHub() as hub:
        conn.send(hub.port)
        while not stop.poll(0.5):  # True at the end of file
            if os.getppid() != parent_pid:
                break


def start_hub(ctx: BaseContext) -> tuple[BaseProcess, Any, int]:
    """Start the hub process: (the process, the write end of its stop pipe, its TCP port on 127.0.0.1).
    Raises `RigError` when it exits or does not report its port within `HUB_START_TIMEOUT_S`."""
    parent, child = ctx.Pipe(duplex=False)
    stop_reader, stop_writer = ctx.Pipe(duplex=False)
    hub = ctx.Process(
        target=end_without_teardown,
        args=(hub_main, child, stop_reader, os.getpid()),
        name="socketcand-hub",
        daemon=True,
    )
    hub.start()
    stop_reader.close()
    child.close()
    deadline = time.monotonic() + HUB_START_TIMEOUT_S
    try:
        while not parent.poll(0.05):
            if not hub.is_alive():
                raise RigError(f"the socketcand hub process exited with code {hub.exitcode} at start-up")
            if time.monotonic() > deadline:
                raise RigError(f"the socketcand hub process did not start within {HUB_START_TIMEOUT_S:g} s")
    except RigError:
        stop_writer.close()  # the hub reads the end of file and stops
        end_process(hub, "the socketcand hub", 5.0)
        raise
    return hub, stop_writer, int(parent.recv())


def end_process(proc: BaseProcess, name: str, join_s: float) -> None:
    """Wait `join_s` for `proc` to end by itself, then terminate it (2 s), then kill it (2 s)."""
    proc.join(join_s)
    if proc.is_alive():
        log.error("%s did not stop within %g s; terminating it", name, join_s)
        proc.terminate()
        proc.join(2.0)
    if proc.is_alive():
        proc.kill()
        proc.join(2.0)


def exit_reason(name: str, exitcode: int | None) -> str:
    """`name` process died ... : how a process ended, in words (`exitcode` as `multiprocessing` gives it)."""
    if exitcode is None:
        return f"the {name} process is gone"
    if exitcode < 0:
        try:
            how = f"killed by {signal.Signals(-exitcode).name}"
        except ValueError:
            how = f"killed by signal {-exitcode}"
        return f"the {name} process died ({how})"
    return f"the {name} process exited with code {exitcode}"


class ProcessWatch:
    """The rig's processes whose death is a FAULT, and the deaths noticed.

    - `exits`: every death, in words, in the order noticed.
    - `dead`: name -> how it ended, of the processes dead now (`forget` revives one that is restarted).
    """

    def __init__(self) -> None:
        self._watched: dict[str, Any] = {}
        self.dead: dict[str, str] = {}
        self.exits: list[str] = []
        self._whole_from = 0  # index in `exits` of the first death since every process last ran

    def watch(self, name: str, proc: Any) -> None:
        """Watch `proc` (anything with `is_alive()` and `exitcode`) under `name`."""
        self._watched[name] = proc

    def forget(self, name: str) -> None:
        """`name` is stopped on purpose, to be restarted: neither watched nor dead."""
        self._watched.pop(name, None)
        self.dead.pop(name, None)

    def revived(self) -> None:
        """A restarted process runs: when none is dead, the next death is a new fault."""
        if not self.dead:
            self._whole_from = len(self.exits)

    def clear(self) -> None:
        """From here on the processes end on purpose: none is watched."""
        self._watched.clear()

    @property
    def watching(self) -> bool:
        return bool(self._watched)

    def check(self) -> list[tuple[str, str]]:
        """The processes found dead since the last call, as (name, how it ended); they are no longer watched."""
        new: list[tuple[str, str]] = []
        for name, proc in list(self._watched.items()):
            if proc.is_alive():
                continue
            del self._watched[name]
            reason = exit_reason(name, proc.exitcode)
            self.dead[name] = reason
            self.exits.append(reason)
            new.append((name, reason))
            log.error("%s", reason)
        return new

    @property
    def fault(self) -> str:
        """The first death noticed since all of them last ran ("" while all run)."""
        return self.exits[self._whole_from] if len(self.exits) > self._whole_from else ""
