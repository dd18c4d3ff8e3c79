"""Telemetry files: the records a rig sent, as MF4 (asammdf, one channel per field) or CSV."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from profiles import wire

RECORD_SUFFIXES = (".mf4", ".csv")


def write_telemetry(records: np.ndarray, path: Path, rig: str) -> None:
    """Write (n,) `wire.TELEMETRY_DTYPE` records: `.mf4` with one channel per field (unit and doc from
    `wire.TELEMETRY_FIELDS`, master `time_s`), or `.csv` with a header of the field names."""
    if path.suffix.lower() == ".csv":
        fmt = [
            "%d" if np.dtype(f.dtype).kind == "u" else "%.9g" if f.dtype == "<f4" else "%.17g"
            for f in wire.TELEMETRY_FIELDS
        ]
        np.savetxt(path, records, fmt=fmt, delimiter=",", header=",".join(records.dtype.names), comments="")
        return
    from asammdf import MDF, Signal  # heavy import, only when writing MF4

    t = records["time_s"]
    signals = [
        Signal(records[f.name], t, unit=f.unit, name=f.name, comment=f.doc)
        for f in wire.TELEMETRY_FIELDS
        if f.name != "time_s"
    ]
    with MDF(version="4.10") as mdf:
        mdf.append(signals, comment=f"shiftfeel telemetry of rig {rig}")
        mdf.save(path, overwrite=True)
