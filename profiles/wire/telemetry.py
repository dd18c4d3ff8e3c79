"""The telemetry codec: fixed-size records, field by field, in batches with a header that names the layout."""

from __future__ import annotations

import json
import zlib
from dataclasses import dataclass

import numpy as np
import zenoh

from physics.errors import WireError

MAX_TELEMETRY_RECORDS = 512
"""Most records in one telemetry batch (about 50 KiB)."""


@dataclass(frozen=True)
class TelemetryField:
    """One field of a telemetry record: numpy dtype (little-endian), SI unit, what it is."""

    name: str
    dtype: str
    unit: str
    doc: str


TELEMETRY_FIELDS: tuple[TelemetryField, ...] = (
    TelemetryField("seq", "<u8", "1", "record sequence number, +1 per tick; a gap is a lost record"),
    TelemetryField("time_s", "<f8", "s", "rig monotonic time of the tick"),
    TelemetryField("x_m", "<f8", "m", "lever position, shift axis, at the knob"),
    TelemetryField("y_m", "<f8", "m", "lever position, select axis, at the knob"),
    TelemetryField("vx_m_s", "<f8", "m/s", "lever velocity, shift axis"),
    TelemetryField("vy_m_s", "<f8", "m/s", "lever velocity, select axis"),
    TelemetryField("force_x_N", "<f8", "N", "commanded force, shift axis"),
    TelemetryField("force_y_N", "<f8", "N", "commanded force, select axis"),
    TelemetryField("load_x_N", "<f8", "N", "load cell (force of the hand), shift axis"),
    TelemetryField("load_y_N", "<f8", "N", "load cell (force of the hand), select axis"),
    TelemetryField("compute_us", "<f4", "us", "compute time of the tick"),
    TelemetryField("lateness_us", "<f4", "us", "start of the tick after its deadline"),
    TelemetryField("state", "u1", "1", "rig state, index into RIG_STATES"),
    TelemetryField("gear", "u1", "1", "engaged gear, index into GEAR_NAMES"),
    TelemetryField("sleeve_m", "<f8", "m", "model signal: sleeve position (NaN where the kind has none)"),
    TelemetryField("slip_rad_s", "<f8", "rad/s", "model signal: synchronizer slip speed (NaN where none)"),
    TelemetryField("cone_torque_Nm", "<f8", "N m", "model signal: synchronizer cone torque (NaN where none)"),
    TelemetryField("phase", "u1", "1", "model signal: shift phase code of the model (0 where none)"),
    TelemetryField("model_ticks", "u1", "1", "model ticks run in this tick: 1, 0 when held, more in catch-up"),
)
"""The telemetry record, field by field: the one definition used by the rig, the wire and the recorder."""

TELEMETRY_DTYPE = np.dtype([(f.name, f.dtype) for f in TELEMETRY_FIELDS])
"""Packed structured dtype of one record (no padding)."""
TELEMETRY_SCHEMA = zlib.crc32(json.dumps(TELEMETRY_DTYPE.descr).encode())
"""Fingerprint of the record layout: a batch from a rig with another field list is refused, not misread."""
_TELEMETRY_MAGIC = b"SFTM"
TELEMETRY_HEADER_DTYPE = np.dtype([("magic", "S4"), ("schema", "<u4"), ("count", "<u4")])
"""Header of a batch: magic `SFTM`, `TELEMETRY_SCHEMA`, record count; the records follow it."""


def empty_telemetry(n: int = 0) -> np.ndarray:
    """(n,) zeroed telemetry records (model signals NaN)."""
    rec = np.zeros(n, TELEMETRY_DTYPE)
    for name in ("sleeve_m", "slip_rad_s", "cone_torque_Nm"):
        rec[name] = np.nan
    return rec


def encode_telemetry(records: np.ndarray) -> bytes:
    """One batch: header + (n,) records of `TELEMETRY_DTYPE`, 0 < n <= MAX_TELEMETRY_RECORDS."""
    if records.dtype != TELEMETRY_DTYPE or records.ndim != 1:
        raise ValueError(f"telemetry records must be a 1-d array of TELEMETRY_DTYPE, got {records.dtype}")
    if not 0 < len(records) <= MAX_TELEMETRY_RECORDS:
        raise ValueError(f"a telemetry batch holds 1..{MAX_TELEMETRY_RECORDS} records, got {len(records)}")
    header = np.array([(_TELEMETRY_MAGIC, TELEMETRY_SCHEMA, len(records))], TELEMETRY_HEADER_DTYPE)
    return header.tobytes() + np.ascontiguousarray(records).tobytes()


def decode_telemetry(payload: object) -> np.ndarray:
    """(n,) records of `TELEMETRY_DTYPE` from one batch. Raises `WireError` on anything that is not one."""
    size = 0 if payload is None else len(payload)  # type: ignore[arg-type]
    hsize, rsize = TELEMETRY_HEADER_DTYPE.itemsize, TELEMETRY_DTYPE.itemsize
    if size < hsize or size > hsize + MAX_TELEMETRY_RECORDS * rsize:
        raise WireError(f"telemetry: batch of {size} bytes is outside {hsize}..{hsize + MAX_TELEMETRY_RECORDS * rsize}")
    raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else bytes(payload)  # type: ignore[arg-type]
    header = np.frombuffer(raw, TELEMETRY_HEADER_DTYPE, count=1)[0]
    if header["magic"] != _TELEMETRY_MAGIC:
        raise WireError("telemetry: not a telemetry batch (bad magic)")
    if int(header["schema"]) != TELEMETRY_SCHEMA:
        raise WireError(
            f"telemetry: record layout {int(header['schema']):#010x} differs from this shiftfeel's "
            f"{TELEMETRY_SCHEMA:#010x} (author and rig run different versions)"
        )
    count = int(header["count"])
    if count < 1 or size != hsize + count * rsize:
        raise WireError(f"telemetry: header says {count} records but the batch holds {(size - hsize) / rsize:g}")
    return np.frombuffer(raw, TELEMETRY_DTYPE, count=count, offset=hsize).copy()


def count_lost(seq: np.ndarray) -> tuple[int, int]:
    """`(lost, duplicates)` in received sequence numbers: lost are the numbers missing between the first and
    the last received; duplicates are numbers received more than once."""
    if len(seq) == 0:
        return 0, 0
    unique = np.unique(seq)
    return int(unique[-1] - unique[0] + 1 - len(unique)), int(len(seq) - len(unique))
