"""Reading recorded knob traces (CSV) with clear errors for the user."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from physics.errors import FileError, TraceError
from profiles import check_regular_file, read_regular_file

REQUIRED = ("time_s", "knob_position_m")
MAX_TRACE_BYTES = 256 * 1024 * 1024
"""Largest trace file read (a minute at 10 kHz is about 25 MB)."""


def read_csv_trace(path: str | Path, required: tuple[str, ...] = REQUIRED) -> dict[str, np.ndarray]:
    """Columns of a CSV trace as float64 arrays. Requires `required` columns, finite values, increasing time."""
    try:
        text = read_regular_file(path, MAX_TRACE_BYTES).decode("utf-8")
    except FileError as e:  # missing, a device or FIFO, larger than the limit
        raise TraceError(str(e)) from None
    except UnicodeDecodeError as e:
        raise TraceError(f"{path}: cannot read (not UTF-8 text at byte {e.start})") from None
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


# Units an MDF channel may carry, per trace column: unit text -> factor to the column's SI unit.
_TAU = 2.0 * math.pi
MDF_UNITS: dict[str, dict[str, float]] = {
    "knob_position_m": {"m": 1.0, "mm": 1.0e-3},
    "knob_force_N": {"N": 1.0, "kN": 1.0e3},
    "input_speed_rad_s": {"rad/s": 1.0, "rpm": _TAU / 60.0, "1/min": _TAU / 60.0},
    "countershaft_speed_rad_s": {"rad/s": 1.0, "rpm": _TAU / 60.0, "1/min": _TAU / 60.0},
    "feedback_age_s": {"s": 1.0, "ms": 1.0e-3},
    "gear": {"1": 1.0},  # a code; `shiftfeel record` writes unit "1"
    "vehicle_speed_m_s": {"m/s": 1.0, "km/h": 1.0 / 3.6},
}


def read_mdf_trace(path: str | Path, channels: dict[str, str], optional: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Columns of an MDF4 recording (asammdf), aligned on one time base, in SI units.

    `channels` maps trace columns (`knob_position_m`, `knob_force_N`, optionally `input_speed_rad_s`,
    `vehicle_speed_m_s`) to channel names in the file. Each channel is read with its own time stamps and
    converted by its unit (`MDF_UNITS`; no unit means SI); all are resampled linearly onto the time stamps of
    the knob position channel inside the span every channel covers. `optional`: channels read under their own
    names when the file has them (a rig recording's `gear`, ...); their samples may be non-finite. Returns the columns
    plus `time_s`, starting at 0.
    """
    from asammdf import MDF
    from asammdf.blocks.utils import MdfException

    p = Path(path)
    try:
        check_regular_file(p, MAX_TRACE_BYTES, str(path))  # asammdf opens it itself: no device or FIFO
    except FileError as e:
        raise TraceError(str(e)) from None
    try:
        mdf = MDF(p)
    except MdfException as e:
        raise TraceError(f"{path}: not an MDF file ({e})") from None
    read: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    with mdf:
        wanted = {**channels, **{n: n for n in optional if n not in channels and n in mdf.channels_db}}
        for column, name in wanted.items():
            try:
                signal = mdf.get(name)
            except MdfException:
                raise TraceError(f"{path}: no channel {name!r} (for {column})") from None
            unit = (signal.unit or "").strip()
            scales = MDF_UNITS.get(column, {})
            if unit and unit not in scales:
                raise TraceError(f"{path}: channel {name!r} has unit {unit!r}; {column} takes {', '.join(scales)}")
            t = np.asarray(signal.timestamps, np.float64)
            v = np.asarray(signal.samples, np.float64) * scales.get(unit, 1.0)
            if t.size < 2:
                raise TraceError(f"{path}: channel {name!r} has fewer than two samples")
            bad = np.flatnonzero((~np.isfinite(v) & (column in channels)) | ~np.isfinite(t))
            if bad.size:
                raise TraceError(f"{path}: channel {name!r} has a non-finite sample at index {bad[0]}")
            step = np.diff(t)
            if np.any(step <= 0):
                i = int(np.argmax(step <= 0))
                raise TraceError(f"{path}: channel {name!r}: time is not increasing at index {i + 1}")
            read[column] = (t, v)
    start = max(t[0] for t, _ in read.values())
    stop = min(t[-1] for t, _ in read.values())
    base_t = read["knob_position_m"][0]
    base = base_t[(base_t >= start) & (base_t <= stop)]
    if base.size < 2:
        raise TraceError(f"{path}: the channels share no common time span")
    out = {"time_s": base - base[0]}
    for column, (t, v) in read.items():
        out[column] = np.interp(base, t, v)
    return out
