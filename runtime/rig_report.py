"""What the supervisor reports of the loop's records: the Zenoh status body, the JSON summary of a run, and
telemetry rows as wire records (`profiles.wire.TELEMETRY_DTYPE`).

Every function here is pure: it reads a decoded status (`runtime.shm_blocks.decode_status`), the event
dictionaries the supervisor collected (`runtime.supervisor.Rig.events`) and telemetry rows.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np

from profiles import GEAR_NAMES, wire

from .shm import KINDS, TELEMETRY_COLUMNS

BAD_FRAME_KEYS = ("bad_crc", "bad_counter", "bad_unknown_id", "bad_length", "bad_decode", "bad_other")
_STATUS_LOOP_KEYS = (
    "ticks",
    "overruns",
    "faults",
    "state_changes",
    "shifts_completed",
    "clamped_ticks",
    "can_errors",
    "lateness_p50_us",
    "lateness_p99_us",
    "compute_p50_us",
    "compute_p99_us",
    "max_command_force_N",
    "feedback_age_s",
)
# wire telemetry field <- telemetry column
_WIRE_COLUMNS = (
    ("x_m", "x_m"), ("y_m", "y_m"), ("vx_m_s", "vx_m_s"), ("vy_m_s", "vy_m_s"),
    ("force_x_N", "cmd_shift_force_N"), ("force_y_N", "cmd_select_force_N"),
    ("load_x_N", "load_x_N"), ("load_y_N", "load_y_N"),
)  # fmt: skip
# wire telemetry field <- model signal
_WIRE_SIGNALS = {"sleeve_m": "sleeve_position_m", "slip_rad_s": "slip_speed_rad_s", "cone_torque_Nm": "cone_torque_Nm"}


def gear_name(code: int) -> str:
    """The name of a gear code (`profiles.GEAR_NAMES`), the number itself when it is none."""
    return GEAR_NAMES[code] if 0 <= code < len(GEAR_NAMES) else str(code)


def status_body(st: dict | None, active: dict | None) -> dict:
    """The Zenoh status body from a decoded status (None: the loop is gone) and the active profile's
    `wire.ActiveProfile` dictionary: state, active profile, faults, flat loop statistics."""
    if st is None:
        return {"state": "TERMINATION", "active": None, "faults": [], "loop": {}}
    faults = [st["fault_text"]] if st["state_name"] == "FAULT" and st["fault_text"] else []
    loop = {k: st[k] for k in _STATUS_LOOP_KEYS}
    loop["gear"] = gear_name(int(st["gear"]))
    loop["bad_frames"] = sum(int(st[k]) for k in BAD_FRAME_KEYS)
    loop["feedback_age_s"] = min(float(loop["feedback_age_s"]), 1e6)
    return {
        "state": st["state_name"] if st["state_name"] in wire.RIG_STATES else "FAULT",
        "active": active,
        "faults": faults,
        "loop": loop,
    }


def summary(st: dict, events: Sequence[dict], realtime: object) -> dict[str, object]:
    """The JSON summary of a run from the loop's final status, every event of the run and the loop's real-time
    report (`runtime.rt_loop.apply_realtime`). Process deaths are added by `with_process_exits`."""
    bad = {k.removeprefix("bad_"): int(st[k]) for k in BAD_FRAME_KEYS}
    transitions = [e for e in events if e["event"] == "state"]
    out: dict[str, object] = {
        "ticks": int(st["ticks"]),
        "overruns": int(st["overruns"]),
        "faults": int(st["faults"]),
        "state_changes": int(st["state_changes"]),
        "shifts_completed": int(st["shifts_completed"]),
        "gear": gear_name(int(st["gear"])),
        "max_command_force_N": round(float(st["max_command_force_N"]), 3),
        "bad_frames": sum(bad.values()),
        "tick_compute_us": {"p50": st["compute_p50_us"], "p99": st["compute_p99_us"]},
        "lateness_us": {"p50": st["lateness_p50_us"], "p99": st["lateness_p99_us"]},
        "command_latency_us": {"p50": st["command_latency_p50_us"], "p99": st["command_latency_p99_us"]},
        "bad_frames_by_cause": bad,
        "state": st["state_name"],
        "fault": next((str(e["text"]) for e in reversed(transitions) if e["to"] == "FAULT"), ""),
        "clamped_ticks": int(st["clamped_ticks"]),
        "implausible_feedback": int(st["implausible_feedback"]),
        "warm_ups": {
            "count": int(st["warm_ups"]),
            "late": int(st["warm_ups_late"]),
            "lead_us": {k: round(float(st[f"warm_lead_{k}_us"]), 1) for k in KINDS},
        },
        "render_us": {k: {"p50": st[f"render_{k}_p50_us"], "p99": st[f"render_{k}_p99_us"]} for k in KINDS},
        "lateness_max_us": round(float(st["lateness_max_us"]), 1),
        "transitions": [
            {"t_s": round(float(e["t_s"]), 4), "from": e["from"], "to": e["to"], "reason": e["text"]}
            for e in transitions
        ],
        "realtime": realtime,
    }
    if out["state"] == "TERMINATION" and any(e["to"] == "TERMINATION" and e["from"] == "FAULT" for e in transitions):
        out["state"] = "FAULT"  # stopped while in FAULT: what the rig was in, not how it was shut down
    return out


def with_process_exits(out: dict[str, object], exits: Sequence[str], process_fault: str, loop_died: bool) -> None:
    """Add the deaths of the rig's processes to a `summary` (in place): `exits` in the order noticed, the first
    since all ran (`process_fault`) becomes the fault; a dead loop is the rig's FAULT itself."""
    if not exits:
        return
    out["process_exits"] = list(exits)
    loop_fault = out["fault"]  # the latest FAULT the loop entered
    if loop_died:
        # the loop's last status still says what it was doing; the rig itself is in FAULT
        out["state"] = "FAULT"
        out["faults"] = int(out["faults"]) + 1
    cause = process_fault or exits[-1]
    extra = f"; the loop's fault: {loop_fault}" if loop_fault and loop_fault != cause else ""
    out["fault"] = cause + extra


def to_wire(seq: np.ndarray, data: np.ndarray, signal_index: Mapping[str, int]) -> np.ndarray:
    """Telemetry rows (n, width) as (n,) `wire.TELEMETRY_DTYPE` records."""
    out = wire.empty_telemetry(len(seq))
    if len(seq) == 0:
        return out
    c = TELEMETRY_COLUMNS
    out["seq"] = seq
    out["time_s"] = data[:, c["t_s"]]
    for field_name, col in _WIRE_COLUMNS:
        out[field_name] = data[:, c[col]]
    out["compute_us"] = data[:, c["compute_s"]] * 1e6
    out["lateness_us"] = data[:, c["lateness_s"]] * 1e6
    out["state"] = data[:, c["state"]].astype(np.uint8)
    out["gear"] = np.clip(np.nan_to_num(data[:, c["gear"]]), 0, 255).astype(np.uint8)
    out["model_ticks"] = np.clip(np.nan_to_num(data[:, c["model_ticks"]]), 0, 255).astype(np.uint8)
    for field_name, sig_name in _WIRE_SIGNALS.items():
        if sig_name in signal_index:
            out[field_name] = data[:, signal_index[sig_name]]
    if "phase" in signal_index:
        out["phase"] = np.clip(np.nan_to_num(data[:, signal_index["phase"]]), 0, 255).astype(np.uint8)
    return out
