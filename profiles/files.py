"""Reading files that users name (profiles, traces, configurations): regular files only, with a size cap.

A path given on the command line may be a symlink to a device (`/dev/zero`), a FIFO or a sparse file of
gigabytes. `read_regular_file` opens it without blocking (a FIFO never waits for a writer), refuses anything
but a regular file after following symlinks, checks the size before reading, and reads at most the cap: the
cost of a hostile path is one `open` and one `fstat`.
"""

from __future__ import annotations

import errno
import os
import stat
from pathlib import Path

from physics.errors import FileError


def _kind(mode: int) -> str:
    for test, name in (
        (stat.S_ISDIR, "a directory"),
        (stat.S_ISFIFO, "a FIFO"),
        (stat.S_ISCHR, "a character device"),
        (stat.S_ISBLK, "a block device"),
        (stat.S_ISSOCK, "a socket"),
    ):
        if test(mode):
            return name
    return "not a regular file"


def check_regular_file(path: str | Path, limit: int, what: str | None = None) -> int:
    """The size of the regular file at `path` (symlinks followed), for a reader that opens it itself (asammdf).

    Raises `FileError` as `read_regular_file` does; reads nothing.
    """
    label = what or str(path)
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise FileError(label, "no such file") from None
    except OSError as e:
        raise FileError(label, f"cannot read: {e.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise FileError(label, f"{_kind(st.st_mode)}, not a regular file")
    if st.st_size > limit:
        raise FileError(label, f"{st.st_size} bytes is larger than the limit of {limit}")
    return st.st_size


def read_regular_file(path: str | Path, limit: int, what: str | None = None) -> bytes:
    """The bytes of the regular file at `path` (symlinks followed), at most `limit` bytes.

    `what` names the file in messages (default: the path). Raises `FileError` (one line) when the file is
    missing, a directory, device, FIFO or socket, larger than `limit`, or unreadable.
    """
    label = what or str(path)
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0) | getattr(os, "O_NOCTTY", 0))
    except FileNotFoundError:
        raise FileError(label, "no such file") from None
    except OSError as e:
        if e.errno == errno.ENXIO:  # a Unix socket cannot be opened as a file
            raise FileError(label, "a socket, not a regular file") from None
        raise FileError(label, f"cannot read: {e.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise FileError(label, f"{_kind(st.st_mode)}, not a regular file")
        if st.st_size > limit:
            raise FileError(label, f"{st.st_size} bytes is larger than the limit of {limit}")
        chunks: list[bytes] = []
        size = 0
        while size <= limit:  # the file may grow after fstat: never read more than limit + 1 bytes
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                break
            chunks.append(chunk)
            size += len(chunk)
        if size > limit:
            raise FileError(label, f"larger than the limit of {limit} bytes")
        return b"".join(chunks)
    except OSError as e:
        raise FileError(label, f"cannot read: {e.strerror}") from None
    finally:
        os.close(fd)
