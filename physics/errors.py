"""Every exception shiftfeel raises on purpose, in one tree.

::

    Exception
    +-- UserError                 the user caused it and can fix it: the CLI prints one line, no traceback
    |   +-- UsageError            a command line that cannot be run as given (exit 2)
    |   +-- ProfileError          a profile, payload or edit that cannot be accepted; lists its Problems (exit 2)
    |   +-- FileError             a named file that cannot be read
    |   +-- WireError             a message from the other side that breaks the wire contract
    |   +-- ConfigError           a rig configuration value missing, mistyped or out of range (exit 2)
    |   +-- DriverError           a driver-hand sequence or parameter that cannot be used
    |   +-- BusOpenError          a CAN bus that cannot be opened
    |   +-- RecordingError        a raw CAN recording that cannot be started
    |   +-- VirtualActuatorError  the virtual actuator process did not come up
    |   +-- RigError              the rig cannot start or do what was asked
    |   +-- NoRigError            no rig (or not the named one) answered in time (exit 4)
    |   +-- TraceError            a trace file that cannot be used
    |   +-- TargetError           a fit target that cannot be used
    |   +-- FreeError             a `--free` name that cannot be fitted
    |   +-- LossError             a loss set-up that cannot work
    |   +-- StudyError            a study request that cannot run
    |   +-- ClusterError          a Ray cluster that cannot be used
    |   +-- StudyCancelled        Ctrl-C during a cluster study (exit 130)
    +-- LinkError                 the CAN bus failed while running; the caller goes to a safe state
    +-- ProtocolError (ValueError)  a value the CAN protocol cannot carry; names the signal
    +-- IllegalTransition (RuntimeError)  a state transition the rig's state machine forbids (a caller's bug)
    +-- DemoError                 a fault inside the demo; the demo turns it into a one-line UserError

`exit_code` on a `UserError` is what the CLI returns for it (1 unless the class says otherwise). This module is a
leaf: it imports nothing from shiftfeel, so every package can raise from it.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass


@dataclass(frozen=True)
class Problem:
    """One validation finding: which field, what is wrong, what is allowed."""

    field: str
    message: str

    def __str__(self) -> str:
        return f"{self.field}: {self.message}"


class UserError(Exception):
    """An error the user caused and can fix (bad input, missing file or rig): printed as one line, no traceback.

    `exit_code` is what the CLI returns for it.
    """

    exit_code = 1


class UsageError(UserError):
    """A command line that cannot be run as given (a bad option value or combination): exit status 2, as
    argparse's own usage errors. (The CLI also gives 2 to any `UserError` whose message names an option first.)"""

    exit_code = 2


class ProfileError(UserError, ValueError):
    """A profile (file, payload or edit) that cannot be accepted.

    `problems` lists every finding; `str()` gives one line per problem, `field: message`.
    """

    exit_code = 2

    def __init__(self, problems: Iterable[Problem]):
        self.problems = list(problems) or [Problem("profile", "invalid")]
        super().__init__("\n".join(str(p) for p in self.problems))

    @property
    def first_line(self) -> str:
        more = len(self.problems) - 1
        return str(self.problems[0]) + (f" (and {more} more)" if more else "")


class FileError(UserError):
    """A named file that cannot be read: missing, not a regular file, too large, unreadable.

    `where` is the file's label, `reason` what is wrong with it; `str()` is `"where: reason"`.
    """

    def __init__(self, where: str, reason: str):
        self.where = where
        self.reason = reason
        super().__init__(f"{where}: {reason}")


class WireError(UserError):
    """A message from the other side that does not follow the wire contract (corrupt, truncated, other version)."""


class ConfigError(UserError):
    """A rig configuration value that is missing, of the wrong type or out of range: exit status 2, as an
    invalid profile."""

    exit_code = 2


class DriverError(UserError):
    """A driver sequence or driver parameter that cannot be used; names the token or the field."""


class BusOpenError(UserError):
    """The CAN bus cannot be opened: unknown interface name, missing driver or device, no socketcand server."""


class RecordingError(UserError):
    """The raw CAN recording cannot be started: unknown file suffix or a path that cannot be written."""


class VirtualActuatorError(UserError):
    """The actuator process did not come up (or ended early); says its exit code."""


class RigError(UserError):
    """The rig cannot start or do what was asked (loop process failed, no hub, profile refused)."""


class NoRigError(UserError):
    """No rig (or not the named one) answered in time."""

    exit_code = 4


class TraceError(UserError):
    """A trace file that cannot be used: names the file, the column or the row."""


class TargetError(UserError):
    """A target that cannot be used: names the target and the cause."""


class FreeError(UserError):
    """A `--free` name that cannot be fitted: unknown, or a fixed part of the model's structure."""


class LossError(UserError):
    """A loss set-up that cannot work: names the option and the cause."""


class StudyError(UserError):
    """A study request that cannot run: names the option and the cause."""


class ClusterError(UserError):
    """The cluster cannot be used (not installed, not reachable): one line naming the address."""


class StudyCancelled(UserError):
    """Ctrl-C during a cluster study: the outstanding tasks were cancelled."""

    exit_code = 130

    def __init__(self, finished: int, total: int, cancelled: int):
        self.finished, self.total, self.cancelled = finished, total, cancelled
        super().__init__(
            f"interrupted: {finished} of {total} Ray tasks had finished; cancelled {cancelled} outstanding"
        )


class LinkError(Exception):
    """The bus failed while running (connection lost, transmit buffer full); the cause is chained.

    The caller goes to a safe state: it can no longer command the drive.
    """


class ProtocolError(ValueError):
    """A value that the CAN protocol cannot carry (non-finite, or outside the DBC range); names the signal."""


class IllegalTransition(RuntimeError):
    """A transition the state machine does not allow (a bug in the caller, not a user error)."""


class DemoError(Exception):
    """Raised inside the demo; turned into a one-line `UserError` naming the fault."""


MAX_SUGGEST_LENGTH = 80
"""Longest unknown name that gets a did-you-mean search (difflib's cost grows with the product of lengths)."""


def suggest_names(name: str, known: Iterable[str], n: int = 3) -> str:
    """A hint for a misspelt `name`: `" (did you mean a, b?)"` with up to `n` of the closest of `known`, or ''."""
    import difflib

    if len(name) > MAX_SUGGEST_LENGTH:
        return ""
    close = difflib.get_close_matches(name, list(known), n=n, cutoff=0.6)
    return f" (did you mean {', '.join(close)}?)" if close else ""
