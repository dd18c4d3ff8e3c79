"""Fixed-size records shared between the rig's processes through one `multiprocessing.shared_memory` segment.

The 1 kHz loop process never waits on a lock and never blocks on another process: every record here is
either a *seqlock* block (one writer; the sequence number is odd while a write is in progress, readers copy
and retry when it changed under them) or a *ring* of slots (one writer; each slot carries the sequence
number of the record in it, so a reader detects records that were overwritten before it got to them).

Blocks of the segment (who writes -> who reads):

| block | writer -> reader | what |
|---|---|---|
| `info` | loop -> supervisor | JSON text written once at start-up: signal names, real-time report, settings |
| `status` | loop -> supervisor | state, fault code and text, active profile hash, counters, loop statistics |
| `mailbox` | supervisor -> loop | the next profile or parameter set: kind, packed parameters, limits, hash, crossfade |
| `commands` | supervisor -> loop | ring of requests: fault reset, E-stop, stop, test hooks |
| `events` | loop -> supervisor | ring of state changes, shift completions, mailbox acks and rejections |
| `telemetry` | loop -> supervisor | ring of one record per tick (`TELEMETRY_BASE` columns then the model signals) |

Several threads of the supervisor may write the mailbox or the command ring: they serialise among themselves
with an ordinary lock (`RigShm.writer_lock`), which the loop never touches.

Ordering: a record is published by plain stores (seq odd, payload, seq even), which relies on the store order
of x86-64 (total store order); the rig computer is x86-64.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from physics import KINDS
from profiles.rig_state import RIG_STATES

MAGIC = 0x5346454C52494731  # "SFELRIG1"
MAX_PARAMS = 4096
MAX_SIGNALS = 64
INFO_BYTES = 32 * 1024
TEXT = 200

TELEMETRY_BASE = (
    "t_s",  # tick deadline, s (time.perf_counter, CLOCK_MONOTONIC)
    "tick",
    "state",  # index in RIG_STATES
    "kind",  # index in KINDS of the active renderer
    "x_m",
    "y_m",
    "vx_m_s",
    "vy_m_s",
    "load_x_N",
    "load_y_N",
    "feedback_age_s",
    "drive_status",
    "cmd_shift_force_N",
    "cmd_shift_stiffness_N_per_m",
    "cmd_shift_damping_Ns_per_m",
    "cmd_shift_ref_position_m",
    "cmd_shift_ref_velocity_m_s",
    "cmd_select_force_N",
    "cmd_select_stiffness_N_per_m",
    "cmd_select_damping_Ns_per_m",
    "cmd_select_ref_position_m",
    "cmd_select_ref_velocity_m_s",
    "model_shift_force_N",  # renderer output at the measured state, before the safety layer
    "model_select_force_N",
    "gear",  # engaged gear code, 0 = N, 1..6, 7 = R
    "output_scale",  # ramp-in / fault-ramp factor applied to the output, 0..1
    "crossfade",  # weight of the new renderer during a crossfade, 1 when none
    "elapsed_ticks",  # periods since the previous tick (1 on time)
    "model_ticks",  # renderer ticks run in this tick (0 when not rendering; catch-up after an overrun)
    "lateness_s",
    "compute_s",  # of this tick up to the telemetry write
)
TELEMETRY_COLUMNS = {name: i for i, name in enumerate(TELEMETRY_BASE)}
TELEMETRY_WIDTH = len(TELEMETRY_BASE) + MAX_SIGNALS

STATUS_INTS = (
    "pid",
    "ready",  # 1 once the renderers are compiled and the bus is open
    "finished",  # 1 once the loop has left (after TERMINATION or a start-up failure)
    "state",
    "fault_code",
    "kind",
    "ticks",
    "overruns",
    "faults",
    "state_changes",
    "shifts_completed",
    "gear",
    "mailbox_applied",  # request id of the last applied mailbox message
    "mailbox_rejected",  # request id of the last rejected one
    "commands_done",  # commands taken from the ring
    "bad_crc",
    "bad_counter",
    "bad_unknown_id",
    "bad_length",
    "bad_decode",
    "bad_other",
    "gc_collections",
    "clamped_ticks",  # overruns longer than the catch-up bound (model time held)
    "can_errors",
    "warm_ups",  # renderer warm-up ticks in the spin (`loop.warm_renderer`)
    "warm_ups_late",  # ... that ended after their deadline
    "implausible_feedback",  # feedback samples dropped as implausible (runtime.safety.FeedbackPlausibility)
)
STATUS_FLOATS = (
    "time_s",
    "state_since_s",
    "max_command_force_N",
    "feedback_age_s",
    "lateness_p50_us",
    "lateness_p99_us",
    "lateness_max_us",
    "compute_p50_us",
    "compute_p99_us",
    "compute_max_us",
    "command_latency_p50_us",  # tick start (feedback read) to the command frames sent
    "command_latency_p99_us",
    *(f"render_{kind}_{q}_us" for kind in KINDS for q in ("p50", "p99")),  # one renderer tick
    *(f"warm_lead_{kind}_us" for kind in KINDS),  # how long before a deadline a warm-up starts (WarmUpLead)
)
STATUS_TEXTS = ("fault_text", "active_hash", "active_id", "reject_text", "exit_text")

_STATUS_DTYPE = np.dtype(
    [("seq", np.int64), ("ints", np.int64, (len(STATUS_INTS),)), ("floats", np.float64, (len(STATUS_FLOATS),))]
    + [(name, f"S{TEXT}") for name in STATUS_TEXTS]
)
_MAILBOX_DTYPE = np.dtype(
    [
        ("seq", np.int64),
        ("request_id", np.int64),
        ("kind", np.int64),
        ("n_params", np.int64),
        ("max_force_N", np.float64),
        ("max_stiffness_N_per_m", np.float64),
        ("crossfade_s", np.float64),
        ("content_hash", "S64"),
        ("profile_id", "S64"),
        ("params", np.float64, (MAX_PARAMS,)),
    ]
)
_INFO_DTYPE = np.dtype([("seq", np.int64), ("length", np.int64), ("text", np.uint8, (INFO_BYTES,))])
_COMMAND_DTYPE = np.dtype([("seq", np.int64), ("code", np.int64), ("value", np.float64), ("text", f"S{TEXT}")])
_EVENT_DTYPE = np.dtype(
    [("seq", np.int64), ("t_s", np.float64), ("code", np.int64), ("a", np.int64), ("b", np.int64), ("text", f"S{TEXT}")]
)
_TELEMETRY_DTYPE = np.dtype([("seq", np.int64), ("data", np.float64, (TELEMETRY_WIDTH,))])
_HEADER_DTYPE = np.dtype(
    [
        ("magic", np.int64),
        ("telemetry_capacity", np.int64),
        ("command_capacity", np.int64),
        ("event_capacity", np.int64),
    ]
)

# command codes (supervisor -> loop)
CMD_FAULT_RESET = 1
CMD_ESTOP = 2
CMD_STOP = 3
CMD_INJECT_NAN = 4  # honoured only by a loop started with test hooks
CMD_PROCESS_DIED = 5  # the supervisor saw a process of the rig die; text = which and how
COMMAND_NAMES = {CMD_FAULT_RESET: "fault_reset", CMD_ESTOP: "estop", CMD_STOP: "stop", CMD_INJECT_NAN: "inject_nan",
                 CMD_PROCESS_DIED: "process_died"}  # fmt: skip

# event codes (loop -> supervisor)
EV_STATE = 1  # a = from state, b = to state, text = reason
EV_SHIFT = 2  # a = gear left (0 = N), b = gear engaged
EV_APPLIED = 3  # a = request id, b = kind, text = content hash
EV_REJECTED = 4  # a = request id, text = reason
EV_COMMAND = 5  # a = command code, text = what was done
EV_RESET = 6  # answer to a fault reset: a = the command's sequence number, b = 1 done / 0 refused, text = why
EVENT_NAMES = {
    EV_STATE: "state",
    EV_SHIFT: "shift",
    EV_APPLIED: "applied",
    EV_REJECTED: "rejected",
    EV_COMMAND: "command",
    EV_RESET: "reset",
}


def _align(n: int) -> int:
    return (n + 63) // 64 * 64


class SeqlockBlock:
    """One record of a structured dtype whose first field `seq` (int64) is even when the record is stable."""

    def __init__(self, buf: memoryview, offset: int, dtype: np.dtype):
        self._arr = np.ndarray((1,), dtype, buf, offset)
        self._seq = self._arr["seq"]
        self.dtype = dtype

    @property
    def seq(self) -> int:
        return int(self._seq[0])

    def write(self, record: np.ndarray) -> int:
        """Publish `record` (a 1-element array of the block's dtype; its `seq` is overwritten); the new seq."""
        s = int(self._seq[0]) + 1
        self._seq[0] = s
        record["seq"][0] = s
        self._arr[0] = record[0]
        self._seq[0] = s + 1
        record["seq"][0] = s + 1
        return s + 1

    def read(self, tries: int = 1000) -> np.ndarray | None:
        """A consistent copy (1-element array), or None when every try met a write in progress."""
        for _ in range(tries):
            s1 = int(self._seq[0])
            if s1 & 1:
                continue
            copy = self._arr.copy()
            if int(self._seq[0]) == s1:
                return copy
        return None

    def read_if_new(self, last_seq: int) -> np.ndarray | None:
        """One non-blocking try for the loop: a consistent copy when the seq moved past `last_seq`, else None."""
        s1 = int(self._seq[0])
        if s1 == last_seq or s1 & 1:
            return None
        copy = self._arr.copy()
        return copy if int(self._seq[0]) == s1 else None


class SeqRing:
    """A ring of `capacity` slots of a structured dtype with a `seq` field; one writer, any number of readers.

    The writer stamps each slot -1 while it fills it and then with the record's sequence number (0, 1, 2, ...);
    `head` (the next sequence number) follows. A reader keeps its own cursor and gets, for each read, the
    records it had not seen plus how many were overwritten before it could copy them.
    """

    def __init__(self, buf: memoryview, offset: int, dtype: np.dtype, capacity: int):
        self._head = np.ndarray((1,), np.int64, buf, offset)
        self.slots = np.ndarray((capacity,), dtype, buf, offset + 64)
        self._slot_seq = self.slots["seq"]
        self.capacity = capacity
        self.dtype = dtype

    @staticmethod
    def nbytes(dtype: np.dtype, capacity: int) -> int:
        return 64 + _align(dtype.itemsize * capacity)

    @property
    def head(self) -> int:
        """Sequence number the next record will get (= records written so far)."""
        return int(self._head[0])

    def init(self) -> None:
        self._slot_seq[:] = -1
        self._head[0] = 0

    def slot_for_write(self) -> tuple[int, int]:
        """(sequence number, slot index) of the next record; the slot is marked in progress. Then `commit`."""
        n = int(self._head[0])
        i = n % self.capacity
        self._slot_seq[i] = -1
        return n, i

    def commit(self, n: int, i: int) -> None:
        self._slot_seq[i] = n
        self._head[0] = n + 1

    def write(self, record: np.ndarray) -> int:
        """Append a 1-element record (its `seq` is set here); its sequence number."""
        n, i = self.slot_for_write()
        record["seq"][0] = -1
        self.slots[i] = record[0]
        self.commit(n, i)
        return n

    def read(self, cursor: int, max_records: int | None = None) -> tuple[np.ndarray, int, int]:
        """Records with sequence numbers from `cursor` on: (records, next cursor, records lost to overwriting)."""
        head = int(self._head[0])
        start = max(cursor, head - self.capacity, 0)
        lost = start - cursor if cursor < start else 0
        if max_records is not None:
            head = min(head, start + max_records)
        if head <= start:
            return self.slots[:0].copy(), max(cursor, start), lost
        idx = np.arange(start, head) % self.capacity
        copy = self.slots[idx]
        expected = np.arange(start, head)
        ok = (copy["seq"] == expected) & (self._slot_seq[idx] == expected)
        if not ok.all():
            # the oldest slots were overwritten (or are being written) while we copied: keep the newer tail
            first_good = int(np.nonzero(~ok)[0].max()) + 1
            lost += first_good
            copy = copy[first_good:]
        return copy, head, lost


@dataclass(frozen=True)
class MailboxMessage:
    """A profile or parameter set for the loop: `params` is the renderer's packed vector, (n,) float64."""

    request_id: int
    kind: str
    params: np.ndarray
    max_force_N: float
    max_stiffness_N_per_m: float
    crossfade_s: float
    content_hash: str
    profile_id: str


class Mailbox:
    """Latest-value mailbox (seqlock) from the supervisor to the loop."""

    def __init__(self, block: SeqlockBlock):
        self._block = block
        self._record = np.zeros(1, _MAILBOX_DTYPE)

    def post(self, msg: MailboxMessage) -> None:
        """Publish a message (supervisor side; callers serialise with `RigShm.writer_lock`)."""
        params = np.asarray(msg.params, np.float64).reshape(-1)
        if params.size > MAX_PARAMS:
            raise ValueError(f"packed parameter vector of {params.size} values exceeds the mailbox's {MAX_PARAMS}")
        r = self._record
        r["request_id"] = msg.request_id
        r["kind"] = KINDS.index(msg.kind)
        r["n_params"] = params.size
        r["max_force_N"] = msg.max_force_N
        r["max_stiffness_N_per_m"] = msg.max_stiffness_N_per_m
        r["crossfade_s"] = msg.crossfade_s
        r["content_hash"] = msg.content_hash.encode()[:64]
        r["profile_id"] = msg.profile_id.encode()[:64]
        r["params"][0, : params.size] = params
        r["params"][0, params.size :] = 0.0
        self._block.write(r)

    @property
    def seq(self) -> int:
        return self._block.seq

    def take(self, last_seq: int) -> tuple[int, MailboxMessage] | None:
        """Loop side, never blocks: (seq, message) when a new consistent message is there, else None."""
        rec = self._block.read_if_new(last_seq)
        if rec is None:
            return None
        r = rec[0]
        n = int(r["n_params"])
        msg = MailboxMessage(
            request_id=int(r["request_id"]),
            kind=KINDS[int(r["kind"])] if 0 <= int(r["kind"]) < len(KINDS) else "?",
            params=np.array(r["params"][: max(0, min(n, MAX_PARAMS))], np.float64),
            max_force_N=float(r["max_force_N"]),
            max_stiffness_N_per_m=float(r["max_stiffness_N_per_m"]),
            crossfade_s=float(r["crossfade_s"]),
            content_hash=bytes(r["content_hash"]).decode(errors="replace"),
            profile_id=bytes(r["profile_id"]).decode(errors="replace"),
        )
        return int(r["seq"]), msg


class StatusWriter:
    """The loop's side of the status block: set fields on a local record, `publish()` copies it under the seqlock."""

    def __init__(self, block: SeqlockBlock):
        self._block = block
        self.record = np.zeros(1, _STATUS_DTYPE)
        self.ints = self.record["ints"][0]
        self.floats = self.record["floats"][0]

    def set_text(self, name: str, text: str) -> None:
        self.record[name] = text.encode("utf-8", errors="replace")[:TEXT]

    def publish(self) -> None:
        self._block.write(self.record)


def decode_status(rec: np.ndarray) -> dict[str, object]:
    """A status record as a dictionary of named ints, floats and texts; `state_name` added."""
    r = rec[0]
    out: dict[str, object] = {name: int(v) for name, v in zip(STATUS_INTS, r["ints"], strict=True)}
    out.update({name: float(v) for name, v in zip(STATUS_FLOATS, r["floats"], strict=True)})
    for name in STATUS_TEXTS:
        out[name] = bytes(r[name]).decode("utf-8", errors="replace")
    state = int(out["state"])
    out["state_name"] = RIG_STATES[state] if 0 <= state < len(RIG_STATES) else "?"
    return out


NAME_PREFIX = "shiftfeel-rig-"
SHM_DIR = Path("/dev/shm")


def remove_orphans(directory: Path = SHM_DIR) -> list[str]:
    """Unlink rig segments whose creating process is gone (`shiftfeel-rig-<pid>-<token>`): what a kill -9 of a
    supervisor can leave behind is removed at the next start at the latest. The names removed."""
    removed: list[str] = []
    try:
        entries = list(directory.glob(f"{NAME_PREFIX}*"))
    except OSError:
        return removed
    for path in entries:
        pid_text = path.name[len(NAME_PREFIX) :].split("-", 1)[0]
        if not pid_text.isdigit() or _alive(int(pid_text)):
            continue
        with contextlib.suppress(FileNotFoundError, PermissionError):
            path.unlink()
            removed.append(path.name)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


class RigShm:
    """The rig's shared-memory segment: create it in the supervisor, attach by name in the loop process.

    Use as a context manager or call `close()`; the creator also `unlink()`s it (done by `close()` when
    created here).
    """

    def __init__(self, shm: shared_memory.SharedMemory, created: bool):
        self._shm = shm
        self.created = created
        self.name = shm.name
        buf = shm.buf
        header = np.ndarray((1,), _HEADER_DTYPE, buf, 0)
        if int(header["magic"][0]) != MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a shiftfeel rig segment")
        tel_cap = int(header["telemetry_capacity"][0])
        cmd_cap = int(header["command_capacity"][0])
        ev_cap = int(header["event_capacity"][0])
        off = 64
        self.info_block = SeqlockBlock(buf, off, _INFO_DTYPE)
        off += _align(_INFO_DTYPE.itemsize)
        self.status_block = SeqlockBlock(buf, off, _STATUS_DTYPE)
        off += _align(_STATUS_DTYPE.itemsize)
        self.mailbox = Mailbox(SeqlockBlock(buf, off, _MAILBOX_DTYPE))
        off += _align(_MAILBOX_DTYPE.itemsize)
        self.commands = SeqRing(buf, off, _COMMAND_DTYPE, cmd_cap)
        off += SeqRing.nbytes(_COMMAND_DTYPE, cmd_cap)
        self.events = SeqRing(buf, off, _EVENT_DTYPE, ev_cap)
        off += SeqRing.nbytes(_EVENT_DTYPE, ev_cap)
        self.telemetry = SeqRing(buf, off, _TELEMETRY_DTYPE, tel_cap)
        self.writer_lock = threading.Lock()
        self._command_record = np.zeros(1, _COMMAND_DTYPE)

    @staticmethod
    def size(telemetry_capacity: int, command_capacity: int, event_capacity: int) -> int:
        return (
            64
            + _align(_INFO_DTYPE.itemsize)
            + _align(_STATUS_DTYPE.itemsize)
            + _align(_MAILBOX_DTYPE.itemsize)
            + SeqRing.nbytes(_COMMAND_DTYPE, command_capacity)
            + SeqRing.nbytes(_EVENT_DTYPE, event_capacity)
            + SeqRing.nbytes(_TELEMETRY_DTYPE, telemetry_capacity)
        )

    @classmethod
    def create(cls, telemetry_capacity: int = 8192, command_capacity: int = 64, event_capacity: int = 512) -> RigShm:
        """A new, zeroed segment. `telemetry_capacity` records cover that many ticks of history (8.2 s at 1 kHz)."""
        size = cls.size(telemetry_capacity, command_capacity, event_capacity)
        remove_orphans()
        shm = shared_memory.SharedMemory(
            create=True, size=size, name=f"{NAME_PREFIX}{os.getpid()}-{secrets.token_hex(4)}"
        )
        shm.buf[:size] = bytes(size)
        header = np.ndarray((1,), _HEADER_DTYPE, shm.buf, 0)
        header["telemetry_capacity"] = telemetry_capacity
        header["command_capacity"] = command_capacity
        header["event_capacity"] = event_capacity
        header["magic"] = MAGIC
        del header
        self = cls(shm, created=True)
        for ring in (self.commands, self.events, self.telemetry):
            ring.init()
        return self

    @classmethod
    def attach(cls, name: str) -> RigShm:
        return cls(shared_memory.SharedMemory(name=name), created=False)

    # --- supervisor side ---------------------------------------------------------------------------------

    def send_command(self, code: int, value: float = 0.0, text: str = "") -> int:
        """Append a command for the loop; its sequence number (thread-safe among supervisor threads)."""
        with self.writer_lock:
            r = self._command_record
            r["code"] = code
            r["value"] = value
            r["text"] = text.encode("utf-8", errors="replace")[:TEXT]
            return self.commands.write(r)

    def post(self, msg: MailboxMessage) -> None:
        with self.writer_lock:
            self.mailbox.post(msg)

    def read_status(self) -> dict[str, object] | None:
        rec = self.status_block.read()
        return None if rec is None else decode_status(rec)

    def read_info(self) -> dict[str, object] | None:
        """The loop's start-up information, or None before it was written."""
        rec = self.info_block.read()
        if rec is None or int(rec["seq"][0]) == 0:
            return None
        n = int(rec["length"][0])
        return json.loads(bytes(rec["text"][0, :n]).decode())

    # --- loop side ---------------------------------------------------------------------------------------

    def write_info(self, info: dict[str, object]) -> None:
        data = json.dumps(info).encode()
        if len(data) > INFO_BYTES:
            raise ValueError(f"start-up information of {len(data)} bytes exceeds {INFO_BYTES}")
        rec = np.zeros(1, _INFO_DTYPE)
        rec["length"] = len(data)
        rec["text"][0, : len(data)] = np.frombuffer(data, np.uint8)
        self.info_block.write(rec)

    def status_writer(self) -> StatusWriter:
        return StatusWriter(self.status_block)

    def new_event_record(self) -> np.ndarray:
        return np.zeros(1, _EVENT_DTYPE)

    # --- lifetime ----------------------------------------------------------------------------------------

    def close(self) -> None:
        """Release this process's mapping (and unlink the segment when this process created it)."""
        for attr in ("info_block", "status_block", "mailbox", "commands", "events", "telemetry"):
            self.__dict__.pop(attr, None)
        with contextlib.suppress(BufferError):  # a numpy view a caller still holds; it goes with the process
            self._shm.close()
        if self.created:
            self.unlink()

    def unlink(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self._shm.unlink()
        self.created = False

    def __enter__(self) -> RigShm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def event_dict(rec: np.void) -> dict[str, object]:
    """One event record as a dictionary: `t_s`, `event` (name), `a`, `b`, `text`."""
    return {
        "t_s": float(rec["t_s"]),
        "event": EVENT_NAMES.get(int(rec["code"]), str(int(rec["code"]))),
        "a": int(rec["a"]),
        "b": int(rec["b"]),
        "text": bytes(rec["text"]).decode("utf-8", errors="replace"),
    }


def telemetry_names(signal_names: Sequence[str]) -> tuple[str, ...]:
    """Column names of a telemetry record whose signal columns hold `signal_names` (in that order)."""
    return TELEMETRY_BASE + tuple(signal_names)
