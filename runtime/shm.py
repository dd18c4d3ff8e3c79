"""The layout of the rig's shared-memory segment: its blocks' fields, sizes and codes.

The 1 kHz loop process never waits on a lock and never blocks on another process: every block is a seqlock
block or a ring of sequence-stamped slots (`runtime.seqlock`), one writer each. `runtime.shm_segment.RigShm`
places the blocks in one `multiprocessing.shared_memory` segment; `runtime.shm_blocks` reads and writes the
mailbox, the status and the events by name.

Blocks of the segment (who writes -> who reads):

| block | writer -> reader | what |
|---|---|---|
| `info` | loop -> supervisor | JSON text written once at start-up: signal names, real-time report, settings |
| `status` | loop -> supervisor | state, fault code and text, active profile hash, counters, loop statistics |
| `mailbox` | supervisor -> loop | the next profile or parameter set: kind, packed parameters, limits, hash, crossfade |
| `commands` | supervisor -> loop | ring of requests: fault reset, E-stop, stop, test hooks |
| `events` | loop -> supervisor | ring of state changes, shift completions, mailbox acks and rejections |
| `telemetry` | loop -> supervisor | ring of one record per tick (`TELEMETRY_BASE` columns then the model signals) |
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from physics import KINDS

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
STATUS_INT_INDEX = {name: i for i, name in enumerate(STATUS_INTS)}
STATUS_FLOAT_INDEX = {name: i for i, name in enumerate(STATUS_FLOATS)}

STATUS_DTYPE = np.dtype(
    [("seq", np.int64), ("ints", np.int64, (len(STATUS_INTS),)), ("floats", np.float64, (len(STATUS_FLOATS),))]
    + [(name, f"S{TEXT}") for name in STATUS_TEXTS]
)
MAILBOX_DTYPE = np.dtype(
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
INFO_DTYPE = np.dtype([("seq", np.int64), ("length", np.int64), ("text", np.uint8, (INFO_BYTES,))])
COMMAND_DTYPE = np.dtype([("seq", np.int64), ("code", np.int64), ("value", np.float64), ("text", f"S{TEXT}")])
EVENT_DTYPE = np.dtype(
    [("seq", np.int64), ("t_s", np.float64), ("code", np.int64), ("a", np.int64), ("b", np.int64), ("text", f"S{TEXT}")]
)
TELEMETRY_SLOT_DTYPE = np.dtype([("seq", np.int64), ("data", np.float64, (TELEMETRY_WIDTH,))])
HEADER_DTYPE = np.dtype(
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
COMMAND_NAMES = {
    CMD_FAULT_RESET: "fault_reset",
    CMD_ESTOP: "estop",
    CMD_STOP: "stop",
    CMD_INJECT_NAN: "inject_nan",
    CMD_PROCESS_DIED: "process_died",
}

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


def telemetry_names(signal_names: Sequence[str]) -> tuple[str, ...]:
    """Column names of a telemetry record whose signal columns hold `signal_names` (in that order)."""
    return TELEMETRY_BASE + tuple(signal_names)
