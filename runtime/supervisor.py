"""The rig supervisor: the main process's `Rig`, which starts and watches the 1 kHz loop process.

`Rig` owns the shared-memory segment (`runtime.shm_segment`), spawns the loop process (`runtime.loop_process`) and,
for a virtual rig, a socketcand hub process and the virtual actuator process (`runtime.virtual_actuator`,
with its scripted driver hand) joined to it. It implements the `RigBackend` protocol of the Zenoh node
(`runtime.zenoh_rig`): a profile becomes a packed parameter vector in the mailbox, and the loop's
acknowledgement (or refusal, with its reason) comes back through the event ring. It records the signals of
every tick to MDF4 (`.mf4`, asammdf) or CSV (`.csv`) and builds the JSON summary at the end.

Packing needs `physics.render.Renderer.pack` only (plain numpy); the renderer is never compiled or run
here, so JAX is imported in this process but does no work in it.

Threads here (Zenoh callbacks, the node's publisher, the CLI's main thread) are harmless: the real-time loop
runs in its own process and never waits for this one.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from physics.errors import RigError
from profiles import GEAR_NAMES, Profile, wire
from profiles.rig_state import RIG_STATES

from .config import CanSettings, RigConfig, with_can
from .loop_process import LoopOptions, loop_main
from .rt_loop import auto_cpu, die_with_parent
from .shm import (
    CMD_ESTOP,
    CMD_FAULT_RESET,
    CMD_INJECT_NAN,
    CMD_PROCESS_DIED,
    CMD_STOP,
    KINDS,
    TELEMETRY_BASE,
    TELEMETRY_COLUMNS,
)
from .shm_blocks import MailboxMessage, event_dict
from .shm_segment import RigShm

log = logging.getLogger(__name__)

SIGNAL_SUFFIXES = (".mf4", ".csv")
RAW_CAN_SUFFIXES = (".blf", ".asc", ".trc", ".log")
ACK_TIMEOUT_S = 1.0
RESET_TIMEOUT_S = 1.0
ACTUATOR_START_TIMEOUT_S = 20.0
VIRTUAL_CHANNEL = "can0"


@dataclass(frozen=True)
class VirtualOptions:
    """A virtual rig: the virtual actuator process with an optional scripted driver hand.

    - `driver`: gear sequence such as `N-1-2-3` (None: nobody touches the knob).
    - `driver_force_N`: force limit of the hand (None: the hand's default).
    - `human`: the hand varies force and timing (seeded by `seed`).
    - `command_timeout_s`: the simulated drive's command watchdog. A real drive uses 10-20 ms; the virtual
      one shares the machine with the loop, and a virtual machine that stalls for 100 ms (measured here)
      would trip a short one, so it defaults to 0.25 s.
    """

    driver: str | None = None
    driver_force_N: float | None = None
    human: bool = False
    seed: int = 0
    command_timeout_s: float = 0.25


@dataclass
class _Logs:
    signals: list[Path] = field(default_factory=list)
    raw_can: str | None = None


def split_logs(paths: list[str]) -> _Logs:
    """Sort `--log` files by suffix: signals (`.mf4`, `.csv`) or raw CAN (`.blf`, `.asc`, `.trc`, `.log`)."""
    out = _Logs()
    for p in paths:
        suffix = Path(p).suffix.lower()
        if suffix in SIGNAL_SUFFIXES:
            out.signals.append(Path(p))
        elif suffix in RAW_CAN_SUFFIXES:
            if out.raw_can is not None:
                raise RigError(f"--log {p}: only one raw CAN recording at a time (already {out.raw_can})")
            out.raw_can = p
        else:
            raise RigError(
                f"--log {p}: unknown suffix {suffix or '(none)'}; signals: {', '.join(SIGNAL_SUFFIXES)}, "
                f"raw CAN: {', '.join(RAW_CAN_SUFFIXES)}"
            )
        parent = Path(p).resolve().parent
        if not parent.is_dir():
            raise RigError(f"--log {p}: directory {parent} does not exist")
    return out


_UNITS = (
    ("_N_per_m", "N/m"), ("_Ns_per_m", "N s/m"), ("_rad_s", "rad/s"), ("_m_s", "m/s"), ("_Nm", "N m"),
    ("_rad", "rad"), ("_us", "us"), ("_N", "N"), ("_m", "m"), ("_s", "s"),
)  # fmt: skip


def unit_of(name: str) -> str:
    """SI unit of a telemetry column from its name's suffix (`x_m` -> `m`), "" when it has none."""
    for suffix, unit in _UNITS:
        if name.endswith(suffix):
            return unit
    return ""


class Mf4Stream:
    """An MDF 4.10 file that grows as records come: every `append` is on disk at once (one `write`), and the file
    is readable with asammdf at any moment, also after a kill -9 of the writing process.

    The file is written *unfinalised* (MDF 4.10, section 4.3: identification `UnFinMF `, flags "update the cycle
    counter" and "update the length of the last DT block"): its one data block is the last block of the file and
    simply grows, and a reader (asammdf) takes the record count from the file's length. `close()` finalises it
    (block length, cycle count, identification), three writes in place. asammdf writes the header blocks (one
    data group: a master channel `time` in s and one float64 channel per name, with units), then this class
    moves the data block to the end of the file and learns the record layout from that first record.

    **Arguments:**

    - `path`: the `.mf4` file (overwritten).
    - `names`, `units`: the channels besides time, float64 each.
    - `first`: (1 + len(names),) the first record, time first.
    """

    def __init__(self, path: Path, names: tuple[str, ...], units: tuple[str, ...], first: np.ndarray):
        import struct

        from asammdf import MDF, Signal  # heavy import, only when recording MF4

        n = len(names)
        marker = np.arange(1.0, n + 1.0)  # the first record as written by asammdf: channel i holds i + 1
        t = np.zeros(1)
        signals = [
            Signal(marker[i : i + 1], t, name=nm, unit=u) for i, (nm, u) in enumerate(zip(names, units, strict=True))
        ]
        with MDF(version="4.10") as mdf:
            mdf.append(signals, comment="shiftfeel rig signals, one record per tick")
            mdf.save(path, overwrite=True, compression=0)
        head = path.read_bytes()
        (dg,) = struct.unpack_from("<Q", head, 64 + 24)  # HD's first link: the first data group
        next_dg, cg, old_dt = struct.unpack_from("<QQQ", head, dg + 24)
        (next_cg,) = struct.unpack_from("<Q", head, cg + 24)
        if next_dg or next_cg or head[old_dt : old_dt + 4] != b"##DT":
            raise RigError(f"--log {path}: asammdf wrote an unexpected layout (several groups or no DT block)")
        (old_len,) = struct.unpack_from("<Q", head, old_dt + 8)
        record = np.frombuffer(head, np.float64, (old_len - 24) // 8, old_dt + 24)
        if len(record) != n + 1 or sorted(record.tolist()) != [0.0, *marker.tolist()]:
            raise RigError(f"--log {path}: asammdf wrote an unexpected record layout")
        # column j of the file's record holds input column order[j] (input: time, then the names)
        self._order = np.array([0 if v == 0.0 else int(v) for v in record])
        self.record_bytes = 8 * (n + 1)
        self.path = path
        (cg_links,) = struct.unpack_from("<Q", head, cg + 16)
        self._cycles_at = cg + 24 + 8 * cg_links + 8  # cg_cycle_count follows cg_record_id
        self._dt = _align8(len(head))
        self._fd = os.open(path, os.O_WRONLY)
        self._struct = struct
        self.records = 0
        pad = self._dt - len(head)
        # the data block at the end of the file; the data group links to it; the file is now unfinalised
        os.pwrite(self._fd, bytes(pad) + b"##DT" + bytes(4) + struct.pack("<QQ", 24, 0), len(head))
        os.pwrite(self._fd, struct.pack("<Q", self._dt), dg + 24 + 16)
        os.pwrite(self._fd, b"UnFinMF ", 0)
        os.pwrite(self._fd, struct.pack("<HH", 0x1 | 0x4, 0), 60)
        os.lseek(self._fd, 0, os.SEEK_END)
        self.append(first.reshape(1, -1))

    def append(self, rows: np.ndarray) -> None:
        """(k, 1 + len(names)) records, time first, written with one system call."""
        if self._fd < 0 or len(rows) == 0:
            return
        data = np.ascontiguousarray(rows[:, self._order], dtype="<f8").tobytes()
        view = memoryview(data)
        while view:  # a regular file takes it in one write; the loop covers a signal's short write
            view = view[os.write(self._fd, view) :]
        self.records += len(rows)

    def close(self) -> None:
        """Finalise: the data block's length, the cycle count, then the identification."""
        if self._fd < 0:
            return
        pack = self._struct.pack
        os.pwrite(self._fd, pack("<Q", 24 + self.records * self.record_bytes), self._dt + 8)
        os.pwrite(self._fd, pack("<Q", self.records), self._cycles_at)
        os.pwrite(self._fd, pack("<HH", 0, 0), 60)
        os.pwrite(self._fd, b"MDF     ", 0)
        os.close(self._fd)
        self._fd = -1


def _align8(n: int) -> int:
    return (n + 7) // 8 * 8


class SignalRecorder:
    """Every telemetry column of every tick to `.mf4` (`Mf4Stream`) or `.csv`, streamed: each `add` is on disk
    when it returns (the supervisor calls it every poll, a few 10 ms), so a kill -9 of any rig process loses at
    most the records of the last poll interval, and memory stays flat however long the rig runs.

    Time is seconds since the first record; the rig's monotonic time is kept in column `t_s`.
    """

    def __init__(self, path: Path, names: tuple[str, ...]):
        self.path = path
        self.names = names
        self.records = 0
        self._t0: float | None = None
        self._mf4: Mf4Stream | None = None
        self._csv = None
        try:
            if path.suffix.lower() == ".csv":
                self._csv = open(path, "w", encoding="utf-8", buffering=1 << 16)  # noqa: SIM115 (closed in close())
                self._csv.write(",".join(("time_s", *names)) + "\n")
                self._csv.flush()
            else:
                path.write_bytes(b"")  # writable? (the file itself is written with the first records)
        except OSError as e:
            raise RigError(f"--log {path}: cannot write: {e.strerror}") from None

    def add(self, data: np.ndarray) -> None:
        """(n, len(names)) rows, on disk when this returns."""
        if len(data) == 0:
            return
        if self._t0 is None:
            self._t0 = float(data[0, 0])
        block = np.column_stack([data[:, 0] - self._t0, data])
        if self._csv is not None:
            np.savetxt(self._csv, block, fmt="%.9g", delimiter=",")
            self._csv.flush()
        elif self._mf4 is None:
            self._mf4 = Mf4Stream(self.path, self.names, tuple(unit_of(n) for n in self.names), block[0])
            self._mf4.append(block[1:])
        else:
            self._mf4.append(block)
        self.records += len(block)

    def close(self) -> None:
        if self._csv is not None:
            self._csv.close()
            self._csv = None
        if self._mf4 is not None:
            self._mf4.close()
            self._mf4 = None
        elif self._t0 is None and self.path.suffix.lower() == ".mf4":
            from asammdf import MDF  # no record at all: an empty but valid file

            with MDF(version="4.10") as mdf:
                mdf.save(self.path, overwrite=True)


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
    the CPUs the loop does not use: unpinned and at one priority, the hub stayed on the loop's CPU and each
    frame waited for the loop's next sleep (feedback 50 ms stale, rig faults, in test runs here)."""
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


def _hub_main(conn: Any, stop: Any, parent_pid: int) -> None:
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


class Rig:
    """A running rig: the loop process, optionally the virtual actuator, and their shared memory.

    **Arguments:**

    - `cfg`: the resolved rig configuration (for a virtual rig its CAN settings are replaced by the hub's).
    - `profile`: the first profile.
    - `virtual`: run the virtual actuator (None: the CAN bus of `cfg`).
    - `logs`: `--log` files (signals `.mf4`/`.csv`, raw CAN `.blf`/`.asc`/...).
    - `test_hooks`: let `inject_nan()` poison the renderer (fault-injection tests only).
    - `start_timeout_s`: bound for the loop's start-up (compiling the renderers takes seconds to a minute).
    - `kinds`: renderer kinds the loop compiles (all by default; fewer start faster).

    Use as a context manager, or `start()` and `stop()`.
    """

    def __init__(
        self,
        cfg: RigConfig,
        profile: Profile,
        *,
        virtual: VirtualOptions | None = None,
        logs: list[str] | None = None,
        test_hooks: bool = False,
        start_timeout_s: float = 300.0,
        kinds: tuple[str, ...] = KINDS,
    ):
        if not virtual and not cfg.can.complete:
            raise RigError(
                "no CAN bus configured: give --can-interface and --can-channel (or [can] in --config), "
                "or --virtual for the simulated actuator"
            )
        self.cfg = cfg
        self.virtual = virtual
        self.logs = split_logs(logs or [])
        self.test_hooks = test_hooks
        self.kinds = tuple(kinds)
        if profile.kind not in self.kinds:
            raise RigError(f"profile {profile.id} is {profile.kind}; this rig compiles {', '.join(self.kinds)}")
        self.start_timeout_s = start_timeout_s
        self._ctx = multiprocessing.get_context("spawn")
        self._shm: RigShm | None = None
        self._loop: multiprocessing.process.BaseProcess | None = None
        self._hub: multiprocessing.process.BaseProcess | None = None
        self._hub_stop = None
        self.hub_port = 0
        self.actuator = None  # VirtualActuatorProcess
        self._lock = threading.Lock()
        self._request = 0
        self._pending: dict[int, Profile] = {}
        self._active: Profile | None = None
        self._first = profile
        self._renderers: dict[str, Any] = {}
        self._event_cursor = 0
        self._tel_cursor = 0
        self._rec_cursor = 0
        self._events: list[dict[str, object]] = []
        self._recorders: list[SignalRecorder] = []
        self.info: dict[str, object] = {}
        self.final_status: dict[str, object] | None = None
        self.actuator_final: dict[str, object] | None = None
        self.lost_records = 0
        self.process_exits: list[str] = []  # deaths of the rig's processes, in words, in the order noticed
        self._whole_from = 0  # index in process_exits of the first death since every process last ran
        self.loop_death = ""
        self._dead: dict[str, str] = {}  # name -> reason, of processes dead now (restart_actuator revives one)
        self._loop_ready = False  # the loop ticks (and so takes commands)
        self._watched: dict[str, Any] = {}  # name -> process whose death is a FAULT (cleared when stopped on purpose)
        self.on_event: Callable[[dict[str, object]], None] | None = None

    # ------------------------------------------------------------------------------------------ lifetime

    def __enter__(self) -> Rig:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def start(self) -> None:
        """Start everything; returns once the loop runs (raises `RigError` with the loop's reason if not)."""
        cfg = self.cfg
        self._shm = RigShm.create()
        try:
            if self.virtual is not None:
                self._start_hub()
                cfg = with_can(cfg, CanSettings("socketcand", VIRTUAL_CHANNEL, None,
                                                {"host": "127.0.0.1", "port": self.hub_port}))  # fmt: skip
                self.cfg = cfg
            log.info("rig settings: %s", cfg.to_dict())
            for kind in self.kinds:  # packers ready before a profile arrives over Zenoh (its reply is timed)
                self._packer(kind)
            self._post(self._first, wait=False)
            options = LoopOptions(kinds=self.kinds, can_log=self.logs.raw_can, test_hooks=self.test_hooks,
                                  parent_pid=os.getpid(), log_level=log.getEffectiveLevel())  # fmt: skip
            # not a daemon: the raw CAN recorder is a child of the loop process; the loop ends by itself when
            # this process is gone (it checks its parent)
            self._loop = self._ctx.Process(target=loop_main, args=(self._shm.name, cfg, options), name="rig-loop")
            self._loop.start()
            self._watched["rig loop"] = self._loop
            self._wait_ready()
            self.info = self._shm.read_info() or {}
            rt = self.info.get("realtime", {})
            log.info("loop real-time settings applied: %s", ", ".join(rt.get("applied", [])) or "none")
            for refused in rt.get("refused", []):
                log.warning("loop real-time setting refused: %s", refused)
            names = TELEMETRY_BASE + tuple(self.info.get("signal_columns", ()))
            self._recorders = [SignalRecorder(p, names) for p in self.logs.signals]
            if self.virtual is not None:
                self._start_actuator()
        except BaseException:
            self.stop()
            raise

    def _start_hub(self) -> None:
        parent, child = self._ctx.Pipe(duplex=False)
        stop_reader, self._hub_stop = self._ctx.Pipe(duplex=False)
        self._hub = self._ctx.Process(target=_hub_main, args=(child, stop_reader, os.getpid()),
                                      name="socketcand-hub", daemon=True)  # fmt: skip
        self._hub.start()
        stop_reader.close()
        child.close()
        deadline = time.monotonic() + 30.0
        while not parent.poll(0.05):
            if not self._hub.is_alive():
                raise RigError(f"the socketcand hub process exited with code {self._hub.exitcode} at start-up")
            if time.monotonic() > deadline:
                raise RigError("the socketcand hub process did not start within 30 s")
        self.hub_port = int(parent.recv())
        self._watched["socketcand hub"] = self._hub
        log.info("socketcand hub on 127.0.0.1:%d, %s", self.hub_port,
                 realtime_process(self._hub.pid, self.cfg.loop.realtime_priority - 1, companion_cpus(self.cfg)))  # fmt: skip

    def _start_actuator(self) -> None:
        from .driver_hand import DriverParams, gate_positions
        from .virtual_actuator import VirtualActuatorConfig, VirtualActuatorProcess

        v = self.virtual
        assert v is not None
        kw: dict[str, object] = {"human": v.human, "seed": v.seed}
        if v.driver_force_N is not None:
            kw["force_limit_N"] = v.driver_force_N
        gate = gate_positions(self._first.gate)
        va_cfg = VirtualActuatorConfig(
            connect_port=self.hub_port,
            channel=VIRTUAL_CHANNEL,
            driver_sequence=v.driver,
            driver=DriverParams(**kw),  # type: ignore[arg-type]
            gate=gate,
            seed=v.seed,
            command_timeout_s=v.command_timeout_s,
        )
        self.actuator = VirtualActuatorProcess(va_cfg, self._ctx)
        # as long as the loop waits for its first feedback: a loaded machine takes 20 s and more to start it
        self.actuator.start(timeout_s=max(ACTUATOR_START_TIMEOUT_S, self.cfg.safety.setup_timeout_s))
        self._watched["virtual actuator"] = self.actuator
        log.info(
            "virtual actuator %s",
            realtime_process(self.actuator._process.pid, self.cfg.loop.realtime_priority - 2, companion_cpus(self.cfg)),
        )

    def restart_actuator(self) -> None:
        """Start a new virtual actuator process on the same hub (after `actuator.kill()`, for fault tests)."""
        if self.virtual is None:
            raise RigError("not a virtual rig")
        if self.actuator is not None and self.actuator.is_alive():
            self.actuator.stop()
        self._watched.pop("virtual actuator", None)
        self._dead.pop("virtual actuator", None)
        self._start_actuator()
        if not self._dead:
            self._whole_from = len(self.process_exits)

    def _wait_ready(self) -> None:
        deadline = time.monotonic() + self.start_timeout_s
        while True:
            st = self._shm.read_status() if self._shm is not None else None
            if st is not None and st["finished"]:
                raise RigError(f"rig loop did not start: {st['exit_text'] or 'unknown reason'}")
            if st is not None and st["ready"]:
                self._loop_ready = True
                return
            assert self._loop is not None
            if not self._loop.is_alive():
                raise RigError(f"rig loop process exited with code {self._loop.exitcode} during start-up")
            if time.monotonic() > deadline:
                raise RigError(f"rig loop not ready within {self.start_timeout_s:g} s")
            self._loop.join(0.05)

    def check_processes(self) -> str:
        """Notice the death of a rig process (`poll()` calls it): the first one noticed is a FAULT with its reason
        (the loop is told; a dead loop is the rig's FAULT itself, `summary()` says so). The new deaths' reasons
        ("" when none); all of them stay in `process_exits`."""
        new: list[str] = []
        for name, proc in list(self._watched.items()):
            if proc.is_alive():
                continue
            del self._watched[name]
            reason = exit_reason(name, proc.exitcode)
            self._dead[name] = reason
            self.process_exits.append(reason)
            new.append(reason)
            log.error("%s", reason)
            if name == "rig loop":
                self.loop_death = reason
            elif self._shm is not None and self.loop_alive:
                self._shm.send_command(CMD_PROCESS_DIED, text=reason)
        return "; ".join(new)

    @property
    def pids(self) -> dict[str, int]:
        """Process ids of the rig's processes that were started (name -> pid)."""
        procs = {"socketcand hub": self._hub, "rig loop": self._loop, "virtual actuator": self.actuator}
        return {name: p.pid for name, p in procs.items() if p is not None and p.pid is not None}

    @property
    def dead_processes(self) -> dict[str, str]:
        """The rig's processes dead now (name -> how it ended), as far as the last `poll()` saw."""
        return dict(self._dead)

    @property
    def process_fault(self) -> str:
        """The first death of a rig process noticed since all of them last ran ("" while all run)."""
        return self.process_exits[self._whole_from] if len(self.process_exits) > self._whole_from else ""

    def stop(self, timeout_s: float = 10.0) -> None:
        """TERMINATION (ramp down, disable), then stop the processes and release the shared memory. Bounded:
        each process gets `timeout_s` (the loop) or 5 s to end by itself, then it is terminated and killed."""
        shm = self._shm
        if shm is not None:
            self.check_processes()
        self._watched.clear()  # from here on the processes end on purpose
        if self._loop is not None and self._loop.pid is not None and self._loop.is_alive() and shm is not None:
            shm.send_command(CMD_STOP, text="rig stopped")
            self._loop.join(timeout_s if self._loop_ready else 0.0)  # one that never ticked takes no command
            if self._loop.is_alive():
                log.error("rig loop did not stop within %g s; terminating it", timeout_s)
                self._loop.terminate()
                self._loop.join(2.0)
            if self._loop.is_alive():
                self._loop.kill()
                self._loop.join(2.0)
        if shm is not None:
            self.poll()
            self.final_status = shm.read_status()
        if self.actuator is not None:
            self.actuator_final = self._actuator_snapshot()
            self.actuator.stop()
            self.actuator = None
        if self._hub is not None and self._hub.pid is not None:
            self._hub_stop.close()  # the hub reads the end of file and stops
            self._hub.join(5.0)
            if self._hub.is_alive():
                self._hub.terminate()
                self._hub.join(2.0)
            self._hub = None
        for rec in self._recorders:
            rec.close()
            log.info("recorded %d ticks of signals to %s", rec.records, rec.path)
        self._recorders = []
        if shm is not None:
            shm.close()
            self._shm = None

    def _actuator_snapshot(self) -> dict[str, object] | None:
        if self.actuator is None:
            return None
        try:
            snap = self.actuator.snapshot()
        except RuntimeError:
            return None
        return {"shifts_completed": snap.shifts_completed, "steps_done": snap.steps_done,
                "driver_finished": snap.driver_finished, "stalls": snap.stalls,
                "lost_time_s": round(snap.lost_time_s, 4), "bad_frames": snap.bad_frames, "cpu_fraction": round(snap.cpu_s / max(snap.wall_s, 1e-9), 3),
                "drive_state": snap.drive_state.name, "fault_code": snap.fault_code.name}  # fmt: skip

    @property
    def loop_alive(self) -> bool:
        return self._loop is not None and self._loop.is_alive()

    @property
    def shm(self) -> RigShm:
        if self._shm is None:
            raise RigError("the rig is not running")
        return self._shm

    # ------------------------------------------------------------------------------------------ mailbox

    def _packer(self, kind: str) -> Any:
        r = self._renderers.get(kind)
        if r is None:
            from physics.render import Renderer  # packing only: never compiled or ticked here

            r = self._renderers[kind] = Renderer(kind)
        return r

    def _pack(self, profile: Profile) -> np.ndarray:
        return self._packer(profile.kind).pack(profile)

    def _post(self, profile: Profile, *, wait: bool, crossfade_s: float = 0.0) -> None:
        if profile.kind not in self.kinds:
            raise RigError(f"kind {profile.kind!r} is not compiled on this rig (compiled: {', '.join(self.kinds)})")
        packed = self._pack(profile)
        limits = profile.limits
        max_force = float(limits["limits.max_force"])
        max_stiffness = float(limits["limits.max_stiffness"])
        rig_force = max(self.cfg.shift.max_force_N, self.cfg.select.max_force_N)
        if max_force > rig_force:
            log.info("profile %s: limits.max_force %g N is above the rig's %g N; the rig's limit wins",
                     profile.id, max_force, rig_force)  # fmt: skip
        with self._lock:
            self._request += 1
            request = self._request
            self._pending[request] = profile
        self.shm.post(MailboxMessage(request, profile.kind, packed, max_force, max_stiffness, crossfade_s,
                                     profile.content_hash, profile.id))  # fmt: skip
        if not wait:
            self._active = profile
            return
        timeout_s = ACK_TIMEOUT_S + 2.0 * self.cfg.safety.crossfade_s
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            st = self.shm.read_status()
            if st is not None:
                if st["mailbox_applied"] >= request:
                    self._active = self._pending.get(st["mailbox_applied"], profile)
                    self._forget(st["mailbox_applied"])
                    return
                if st["mailbox_rejected"] == request:
                    self._forget(request)
                    raise RigError(f"rig refused the profile: {st['reject_text']}")
                if st["finished"]:
                    raise RigError("the rig loop has stopped")
            time.sleep(0.002)  # polling shared memory for the loop's acknowledgement, bounded above
        raise RigError(f"the rig loop did not take the profile within {timeout_s:.1f} s")

    def _forget(self, upto: int) -> None:
        with self._lock:
            for k in [k for k in self._pending if k <= upto]:
                del self._pending[k]

    # ------------------------------------------------------------------------------------------ RigBackend

    def load_profile(self, profile: Profile, crossfade_s: float = 0.0) -> None:
        """Hand a validated profile to the loop and wait (bounded) for its acknowledgement; it crossfades.
        Refused while the rig is in FAULT (the reason says so and how to reset): a profile takes effect on a
        rig that renders, never silently after a later reset."""
        self._refuse_in_fault()
        self._post(profile, wait=True, crossfade_s=crossfade_s)

    def _refuse_in_fault(self) -> None:
        st = self.shm.read_status()
        if st is not None and st["state_name"] == "FAULT":
            why = f" ({st['fault_text']})" if st["fault_text"] else ""
            raise RigError(f"the rig is in FAULT{why}: reset it first (shiftfeel reset --rig ID)")

    def set_params(self, updates: dict[str, object]) -> Profile:
        """Apply `{dotted name: value}` to the active profile and load the result (same kind: new data only)."""
        active = self._active
        if active is None:
            raise RigError("no active profile to change")
        self._refuse_in_fault()
        profile = active.with_values(updates, where="params")
        self.load_profile(profile)
        return profile

    def active_profile(self) -> Profile | None:
        return self._active

    def status(self) -> dict:
        """The Zenoh status body: state, active profile, faults, flat loop statistics."""
        st = self.shm.read_status() if self._shm is not None else None
        if st is None:
            return {"state": "TERMINATION", "active": None, "faults": [], "loop": {}}
        active = self._active
        faults = [st["fault_text"]] if st["state_name"] == "FAULT" and st["fault_text"] else []
        loop = {k: st[k] for k in ("ticks", "overruns", "faults", "state_changes", "shifts_completed",
                                   "clamped_ticks", "can_errors", "lateness_p50_us", "lateness_p99_us",
                                   "compute_p50_us", "compute_p99_us", "max_command_force_N", "feedback_age_s")}  # fmt: skip
        loop["gear"] = _gear_name(int(st["gear"]))
        loop["bad_frames"] = sum(int(st[k]) for k in _BAD_FRAME_KEYS)
        loop["feedback_age_s"] = min(float(loop["feedback_age_s"]), 1e6)
        return {
            "state": st["state_name"] if st["state_name"] in wire.RIG_STATES else "FAULT",
            "active": None if active is None else wire.ActiveProfile.of(active).to_dict(),
            "faults": faults,
            "loop": loop,
        }

    def read_telemetry(self) -> np.ndarray:
        """Records since the previous call as `wire.TELEMETRY_DTYPE` (for the Zenoh node)."""
        recs, self._tel_cursor, lost = self.shm.telemetry.read(self._tel_cursor)
        self.lost_records += lost
        return to_wire(recs["seq"], recs["data"], self._signal_index())

    def estop(self, reason: str) -> None:
        self.shm.send_command(CMD_ESTOP, text=reason)

    # ------------------------------------------------------------------------------------------ more controls

    def fault_reset(self) -> int:
        """Explicit fault reset, not waited for: the loop leaves FAULT through SETUP and INIT (only this
        re-enables) when the cause is gone. The command's sequence number (its answer: `reset_answer`)."""
        return self.shm.send_command(CMD_FAULT_RESET, text="fault reset")

    def reset_fault(self, timeout_s: float = RESET_TIMEOUT_S) -> str:
        """Clear a latched FAULT once its cause is gone, through SETUP and INIT with the ramp-in: the loop's
        answer, in words. Raises `RigError` with the reason when it refuses (not in FAULT, the cause remains,
        a process of the rig is dead) or does not answer within `timeout_s`."""
        self.check_processes()
        dead = [name for name in self._dead if name != "rig loop"]
        if self._dead:
            raise RigError(f"reset refused: {self._dead[dead[0] if dead else 'rig loop']}; restart the rig")
        seq = self.fault_reset()
        deadline = time.monotonic() + timeout_s
        while True:
            self.poll()
            for ev in reversed(self._events):
                if ev["event"] == "reset" and int(ev["a"]) == seq:
                    if int(ev["b"]):
                        return f"FAULT cleared ({ev['text']}); SETUP, then INIT with the ramp-in"
                    raise RigError(f"reset refused: {ev['text']}")
            if not self.loop_alive:
                raise RigError("reset refused: the rig loop is not running")
            if time.monotonic() > deadline:
                raise RigError(f"the rig loop did not answer the reset within {timeout_s:g} s")
            time.sleep(0.002)  # polling shared memory for the loop's answer, bounded above

    def inject_nan(self) -> None:
        """Test hook: the active renderer's next tick returns NaN (refused by a loop without test hooks)."""
        self.shm.send_command(CMD_INJECT_NAN)

    def read_status(self) -> dict[str, object]:
        st = self.shm.read_status()
        if st is None:
            raise RigError("the rig status stayed busy")
        return st

    def wait_for(self, predicate: Callable[[dict[str, object]], bool], timeout_s: float, what: str) -> dict:
        """Poll the status (and record telemetry) until `predicate(status)`; raises `RigError` after `timeout_s`."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.read_status()
            self.poll()  # after the status: every event the loop emitted before it is in `events` on return
            if predicate(st):
                return st
            if not self.loop_alive:
                raise RigError(f"the rig loop ended while waiting for {what}")
            if time.monotonic() > deadline:
                why = f": {st['fault_text']}" if st["state_name"] == "FAULT" and st["fault_text"] else ""
                raise RigError(f"timed out after {timeout_s:g} s waiting for {what} (state {st['state_name']}{why})")
            time.sleep(0.01)

    def _signal_index(self) -> dict[str, int]:
        cols = self.info.get("signal_columns", ())
        return {n: len(TELEMETRY_BASE) + i for i, n in enumerate(cols)}

    def poll(self) -> None:
        """Notice dead processes, move new telemetry to the recorders and new events to `events` (call every
        few 10 ms: a death is a FAULT within one call's interval)."""
        if self._shm is None:
            return
        if self._watched:
            self.check_processes()
        recs, self._event_cursor, _ = self._shm.events.read(self._event_cursor)
        for rec in recs:
            ev = event_dict(rec)
            if ev["event"] == "state":
                ev["from"], ev["to"] = RIG_STATES[int(ev["a"])], RIG_STATES[int(ev["b"])]
                log.info("rig state %s -> %s: %s", ev["from"], ev["to"], ev["text"])
            elif ev["event"] == "shift":
                ev["gear"] = _gear_name(int(ev["b"]))
            self._events.append(ev)
            if self.on_event is not None:
                self.on_event(ev)
        if self._recorders:
            while True:
                recs, self._rec_cursor, lost = self._shm.telemetry.read(self._rec_cursor, max_records=4096)
                if lost:
                    log.warning("signal recording lost %d ticks (the ring was overwritten)", lost)
                if len(recs) == 0:
                    break
                for r in self._recorders:
                    r.add(recs["data"][:, : len(r.names)])

    @property
    def events(self) -> list[dict[str, object]]:
        return list(self._events)

    def telemetry(self, since: int = 0) -> tuple[np.ndarray, np.ndarray, int]:
        """Raw telemetry from sequence number `since`: (seq (n,), data (n, width), next cursor)."""
        recs, cursor, _ = self.shm.telemetry.read(since)
        return recs["seq"], recs["data"], cursor

    def column(self, name: str) -> int:
        """Index of a telemetry column (base column or model signal)."""
        if name in TELEMETRY_COLUMNS:
            return TELEMETRY_COLUMNS[name]
        return self._signal_index()[name]

    # ------------------------------------------------------------------------------------------ summary

    def summary(self) -> dict[str, object]:
        """The JSON summary of the run (after `stop()`, from the final status)."""
        st = self.final_status or (self._shm.read_status() if self._shm is not None else None)
        if st is None:
            raise RigError("no status to summarise")
        bad = {k.removeprefix("bad_"): int(st[k]) for k in _BAD_FRAME_KEYS}
        out: dict[str, object] = {
            "ticks": int(st["ticks"]),
            "overruns": int(st["overruns"]),
            "faults": int(st["faults"]),
            "state_changes": int(st["state_changes"]),
            "shifts_completed": int(st["shifts_completed"]),
            "gear": _gear_name(int(st["gear"])),
            "max_command_force_N": round(float(st["max_command_force_N"]), 3),
            "bad_frames": sum(bad.values()),
            "tick_compute_us": {"p50": st["compute_p50_us"], "p99": st["compute_p99_us"]},
            "lateness_us": {"p50": st["lateness_p50_us"], "p99": st["lateness_p99_us"]},
            "command_latency_us": {"p50": st["command_latency_p50_us"], "p99": st["command_latency_p99_us"]},
            "bad_frames_by_cause": bad,
            "state": st["state_name"],
            "fault": next((str(e["text"]) for e in reversed(self._events) if e["event"] == "state" and e["to"] == "FAULT"),
                          ""),  # fmt: skip
            "clamped_ticks": int(st["clamped_ticks"]),
            "implausible_feedback": int(st["implausible_feedback"]),
            "warm_ups": {"count": int(st["warm_ups"]), "late": int(st["warm_ups_late"]),
                         "lead_us": {k: round(float(st[f"warm_lead_{k}_us"]), 1) for k in KINDS}},  # fmt: skip
            "render_us": {k: {"p50": st[f"render_{k}_p50_us"], "p99": st[f"render_{k}_p99_us"]} for k in KINDS},
            "lateness_max_us": round(float(st["lateness_max_us"]), 1),
            "transitions": [
                {"t_s": round(float(e["t_s"]), 4), "from": e["from"], "to": e["to"], "reason": e["text"]}
                for e in self._events if e["event"] == "state"
            ],
            "realtime": self.info.get("realtime", {}),
        }  # fmt: skip
        if out["state"] == "TERMINATION" and any(e["to"] == "TERMINATION" and e["from"] == "FAULT"
                                                  for e in self._events if e["event"] == "state"):  # fmt: skip
            out["state"] = "FAULT"  # stopped while in FAULT: what the rig was in, not how it was shut down
        if self.process_exits:
            out["process_exits"] = list(self.process_exits)
            first_fault = out["fault"]  # the latest FAULT the loop entered
            if self.loop_death:
                # the loop's last status still says what it was doing; the rig itself is in FAULT
                out["state"] = "FAULT"
                out["faults"] = int(out["faults"]) + 1
            cause = self.process_fault or self.process_exits[-1]
            extra = f"; the loop's fault: {first_fault}" if first_fault and first_fault != cause else ""
            out["fault"] = cause + extra
        if self.actuator_final:
            out["driver"] = self.actuator_final
        return out


_BAD_FRAME_KEYS = ("bad_crc", "bad_counter", "bad_unknown_id", "bad_length", "bad_decode", "bad_other")


def _gear_name(code: int) -> str:
    return GEAR_NAMES[code] if 0 <= code < len(GEAR_NAMES) else str(code)


_WIRE_SIGNALS = {"sleeve_m": "sleeve_position_m", "slip_rad_s": "slip_speed_rad_s",
                 "cone_torque_Nm": "cone_torque_Nm"}  # fmt: skip


def to_wire(seq: np.ndarray, data: np.ndarray, signal_index: Mapping[str, int]) -> np.ndarray:
    """Telemetry rows (n, width) as (n,) `wire.TELEMETRY_DTYPE` records."""
    out = wire.empty_telemetry(len(seq))
    if len(seq) == 0:
        return out
    c = TELEMETRY_COLUMNS
    out["seq"] = seq
    out["time_s"] = data[:, c["t_s"]]
    for field_name, col in (("x_m", "x_m"), ("y_m", "y_m"), ("vx_m_s", "vx_m_s"), ("vy_m_s", "vy_m_s"),
                            ("force_x_N", "cmd_shift_force_N"), ("force_y_N", "cmd_select_force_N"),
                            ("load_x_N", "load_x_N"), ("load_y_N", "load_y_N")):  # fmt: skip
        out[field_name] = data[:, c[col]]
    out["compute_us"] = data[:, c["compute_s"]] * 1e6
    out["lateness_us"] = data[:, c["lateness_s"]] * 1e6
    out["state"] = data[:, c["state"]].astype(np.uint8)
    out["gear"] = np.clip(np.nan_to_num(data[:, c["gear"]]), 0, 255).astype(np.uint8)
    out["model_ticks"] = np.clip(np.nan_to_num(data[:, c["model_ticks"]]), 0, 255).astype(np.uint8)
    for field_name, sig_name in _WIRE_SIGNALS.items():
        if sig_name in signal_index:
            out[field_name] = data[:, signal_index[sig_name]]
    if "phase" in signal_index:
        out["phase"] = np.clip(np.nan_to_num(data[:, signal_index["phase"]]), 0, 255).astype(np.uint8)
    return out
