"""The rig's shared-memory segment (`RigShm`): created by the supervisor, attached by name in the loop process.

The segment holds, after a header, the blocks that `runtime.shm` lays out, each on its own cache lines:
`info`, `status`, `mailbox` (seqlock blocks) and the `commands`, `events` and `telemetry` rings
(`runtime.seqlock`). Several threads of the supervisor may write the mailbox or the command ring: they
serialise among themselves with an ordinary lock (`RigShm.writer_lock`), which the loop never touches.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import threading
from multiprocessing import shared_memory
from pathlib import Path

import numpy as np

from .seqlock import SeqlockBlock, SeqRing, align64
from .shm import (
    COMMAND_DTYPE,
    EVENT_DTYPE,
    HEADER_DTYPE,
    INFO_BYTES,
    INFO_DTYPE,
    MAGIC,
    MAILBOX_DTYPE,
    STATUS_DTYPE,
    TELEMETRY_SLOT_DTYPE,
    TEXT,
)
from .shm_blocks import Mailbox, MailboxMessage, StatusWriter, decode_status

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
        header = np.ndarray((1,), HEADER_DTYPE, buf, 0)
        if int(header["magic"][0]) != MAGIC:
            raise ValueError(f"shared memory {shm.name!r} is not a shiftfeel rig segment")
        tel_cap = int(header["telemetry_capacity"][0])
        cmd_cap = int(header["command_capacity"][0])
        ev_cap = int(header["event_capacity"][0])
        off = 64
        self.info_block = SeqlockBlock(buf, off, INFO_DTYPE)
        off += align64(INFO_DTYPE.itemsize)
        self.status_block = SeqlockBlock(buf, off, STATUS_DTYPE)
        off += align64(STATUS_DTYPE.itemsize)
        self.mailbox = Mailbox(SeqlockBlock(buf, off, MAILBOX_DTYPE))
        off += align64(MAILBOX_DTYPE.itemsize)
        self.commands = SeqRing(buf, off, COMMAND_DTYPE, cmd_cap)
        off += SeqRing.nbytes(COMMAND_DTYPE, cmd_cap)
        self.events = SeqRing(buf, off, EVENT_DTYPE, ev_cap)
        off += SeqRing.nbytes(EVENT_DTYPE, ev_cap)
        self.telemetry = SeqRing(buf, off, TELEMETRY_SLOT_DTYPE, tel_cap)
        self.writer_lock = threading.Lock()
        self._command_record = np.zeros(1, COMMAND_DTYPE)

    @staticmethod
    def size(telemetry_capacity: int, command_capacity: int, event_capacity: int) -> int:
        return (
            64
            + align64(INFO_DTYPE.itemsize)
            + align64(STATUS_DTYPE.itemsize)
            + align64(MAILBOX_DTYPE.itemsize)
            + SeqRing.nbytes(COMMAND_DTYPE, command_capacity)
            + SeqRing.nbytes(EVENT_DTYPE, event_capacity)
            + SeqRing.nbytes(TELEMETRY_SLOT_DTYPE, telemetry_capacity)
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
        header = np.ndarray((1,), HEADER_DTYPE, shm.buf, 0)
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
        rec = np.zeros(1, INFO_DTYPE)
        rec["length"] = len(data)
        rec["text"][0, : len(data)] = np.frombuffer(data, np.uint8)
        self.info_block.write(rec)

    def status_writer(self) -> StatusWriter:
        return StatusWriter(self.status_block)

    def new_event_record(self) -> np.ndarray:
        return np.zeros(1, EVENT_DTYPE)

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
