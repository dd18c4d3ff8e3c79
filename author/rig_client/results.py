"""What the rig client's queries return (`PushResult`, `RigInfo`, `RecordSummary`) and how a push's replies are
reported, one line per rig."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from profiles import wire

Reply = wire.Ack | wire.Rejection


@dataclass(frozen=True)
class RigInfo:
    """An online rig and its last status (None when none arrived in time); `warnings` when another Zenoh node
    than the one whose liveliness token announces the rig answered in its name (or several announce it)."""

    rig: str
    status: wire.Status | None
    warnings: tuple[str, ...] = ()


@dataclass(frozen=True)
class PushResult:
    """Replies to a push or parameter change, and the online rigs that did not answer in time."""

    replies: tuple[Reply, ...]
    silent: tuple[str, ...]
    warnings: tuple[str, ...] = ()

    @property
    def exit_code(self) -> int:
        """0 every answer is an ack, 3 a rig rejected, 4 no answer from some rig (or from any)."""
        if any(not r.ok for r in self.replies):
            return 3
        return 4 if self.silent or not self.replies else 0


@dataclass(frozen=True)
class RecordSummary:
    """What `record` wrote: records kept (sorted by seq, duplicates removed), lost ones counted from seq gaps."""

    path: Path
    records: int
    lost: int
    duplicates: int
    bad_batches: int
    first_seq: int
    last_seq: int
    duration_s: float

    def __str__(self) -> str:
        text = (
            f"recorded {self.records} records (seq {self.first_seq}..{self.last_seq}, {self.duration_s:.3f} s "
            f"of rig time) to {self.path}; lost {self.lost}"
        )
        if self.duplicates:
            text += f", {self.duplicates} duplicates dropped"
        if self.bad_batches:
            text += f", {self.bad_batches} unreadable batches"
        return text


def report_lines(result: PushResult, timeout_s: float, hint: str) -> list[str]:
    """One line per rig: its ack or reason, then the online rigs that said nothing."""
    lines = [str(r) for r in result.replies] + list(result.warnings)
    lines += [f"{r}: no answer within {timeout_s:g} s" for r in result.silent]
    if not result.replies and not result.silent:
        lines.append(f"no rig answered within {timeout_s:g} s{hint}")
    return lines
