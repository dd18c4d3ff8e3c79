"""Reading recorded knob traces (CSV) with clear errors for the user."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from profiles.errors import UserError

REQUIRED = ("time_s", "knob_position_m")


class TraceError(UserError):
    """A trace file that cannot be used: names the file, the column or the row."""


def read_csv_trace(path: str | Path, required: tuple[str, ...] = REQUIRED) -> dict[str, np.ndarray]:
    """Columns of a CSV trace as float64 arrays. Requires `required` columns, finite values, increasing time."""
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise TraceError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise TraceError(f"{path}: cannot read ({e})") from None
    reader = csv.reader(line for line in text.splitlines() if line.strip() and not line.startswith("#"))
    try:
        header = [h.strip() for h in next(reader)]
    except StopIteration:
        raise TraceError(f"{path}: empty file") from None
    missing = [c for c in required if c not in header]
    if missing:
        raise TraceError(f"{path}: missing column {', '.join(missing)} (has {', '.join(header)})")
    rows = []
    for lineno, row in enumerate(reader, start=2):
        if len(row) != len(header):
            raise TraceError(f"{path}: row {lineno} has {len(row)} values, the header has {len(header)}")
        try:
            values = [float(v) for v in row]
        except ValueError:
            raise TraceError(f"{path}: row {lineno} has a value that is not a number") from None
        bad = [header[i] for i, v in enumerate(values) if not math.isfinite(v) and header[i] in required]
        if bad:
            raise TraceError(f"{path}: row {lineno} has a non-finite {bad[0]}")
        rows.append(values)
    if len(rows) < 2:
        raise TraceError(f"{path}: needs at least two rows of data")
    data = np.asarray(rows, dtype=np.float64)
    columns = {name: data[:, i] for i, name in enumerate(header)}
    t = columns["time_s"]
    step = np.diff(t)
    if np.any(step <= 0):
        i = int(np.argmax(step <= 0))
        raise TraceError(f"{path}: time_s is not increasing at row {i + 3} ({t[i + 1]} after {t[i]})")
    return columns
