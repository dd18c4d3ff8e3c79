"""The run's signal recordings: every telemetry column of every tick, streamed to `.mf4` or `.csv`.

`split_logs` sorts the `--log` files by suffix (signals here, raw CAN to the loop's `CanRecorder`);
`RecordingPump` drains the telemetry ring into them on a thread of its own; `SignalRecorder` writes each batch,
on disk when each call returns; `Mf4Stream` is the growing, always readable MDF4 file under it.
"""

from __future__ import annotations

import logging
import os
import struct
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from physics.errors import RigError

log = logging.getLogger("shiftfeel.rig")

SIGNAL_SUFFIXES = (".mf4", ".csv")
RAW_CAN_SUFFIXES = (".blf", ".asc", ".trc", ".log")


@dataclass
class LogFiles:
    """The `--log` files of a run, sorted by what they record."""

    signals: list[Path] = field(default_factory=list)
    raw_can: str | None = None


def split_logs(paths: list[str]) -> LogFiles:
    """Sort `--log` files by suffix: signals (`.mf4`, `.csv`) or raw CAN (`.blf`, `.asc`, `.trc`, `.log`)."""
    out = LogFiles()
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


# longest suffix first: `_N_per_m` before `_m`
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
        pack = struct.pack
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
    when it returns (`RecordingPump` calls it every 20 ms), so a kill -9 of any rig process loses at most the
    records of the last interval, and memory stays flat however long the rig runs.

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


# (records, next cursor, records lost to overwriting) from a cursor, as `runtime.seqlock.SeqRing.read`
RingReader = Callable[[int, int], tuple[np.ndarray, int, int]]


class RecordingPump:
    """Moves the telemetry ring's records to `recorders` every `period_s` on a thread of its own, from the
    loop's first tick on: a supervisor busy elsewhere (starting the actuator, answering Zenoh) never lets the
    ring (8.2 s at 1 kHz) overwrite records before they are written. `lost` counts those it did overwrite;
    `error` says why the recording stopped early ("" while it runs)."""

    BATCH = 4096  # records per read: bounded work per call, whatever the backlog

    def __init__(self, read: RingReader, recorders: list[SignalRecorder], period_s: float = 0.02):
        self.recorders = recorders
        self.lost = 0
        self._read = read
        self._cursor = 0
        self._period_s = period_s
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="rig-signal-recorder", daemon=True)
        self.error = ""

    def start(self) -> RecordingPump:
        if self.recorders:
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self._period_s) and self._drain_or_stop():
            pass

    def _drain_or_stop(self) -> bool:
        """`drain()`; False once the recording has stopped on an error (a full disk, say: the rig goes on and
        its summary says so)."""
        if self.error:
            return False
        try:
            self.drain()
        except (OSError, RigError) as e:
            self.error = str(e)
            log.error("signal recording stopped: %s", e)
        return not self.error

    def drain(self) -> int:
        """Write every record not yet written; how many it wrote."""
        written = 0
        while True:
            recs, self._cursor, lost = self._read(self._cursor, self.BATCH)
            if lost:
                self.lost += lost
                log.warning("signal recording lost %d ticks (the ring was overwritten)", lost)
            if len(recs) == 0:
                return written
            for r in self.recorders:
                r.add(recs["data"][:, : len(r.names)])
            written += len(recs)

    def close(self) -> None:
        """Stop the thread, write what is left (call it once the loop has stopped) and close the files."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
        if self.recorders:
            self._drain_or_stop()
        for rec in self.recorders:
            try:
                rec.close()
            except OSError as e:
                self.error = self.error or str(e)
                log.error("signal recording %s not closed: %s", rec.path, e)
            else:
                log.info("recorded %d ticks of signals to %s", rec.records, rec.path)
        self.recorders = []
