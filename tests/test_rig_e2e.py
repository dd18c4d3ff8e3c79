"""The whole rig with real processes: the 1 kHz loop process, the socketcand hub and the virtual actuator with
its scripted driver hand, talking CAN frames of runtime/actuator.dbc.

Every wait is on a condition of the rig's status or telemetry with a bound; nothing sleeps to synchronise.
"""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

from author.demo_compare import replay_ticks
from physics.errors import RigError
from profiles import resolve_profile
from profiles.rig_state import RigState
from runtime.can_codec import DRIVE, ActuatorCodec
from runtime.can_link import open_bus
from runtime.config import VIRTUAL_SAFETY, load_config
from runtime.shm import TELEMETRY_COLUMNS
from runtime.states import FaultCode
from runtime.supervisor import Rig, VirtualOptions

pytestmark = pytest.mark.slow

C = TELEMETRY_COLUMNS
TIMEOUT_S = 0.05
FAULT_RAMP_S = 0.1
PERIOD_S = 1e-3
DRIVER_FORCE_N = 100.0
IN_FLIGHT_S = 0.01  # frames sent before a kill, still on their way through the socketcand hub's process
POLL_S = 0.02  # poll interval of the waits below (each bounded by its own timeout)


def rig_config():
    # the virtual rig's settings, with the feedback timeout and fault ramp these tests check against
    return load_config(
        None, {**VIRTUAL_SAFETY, "safety.feedback_timeout_s": TIMEOUT_S, "safety.fault_ramp_s": FAULT_RAMP_S}
    )


def virtual_rig_config():
    # what `shiftfeel rig --virtual` runs with: a watchdog that rides out this shared machine's stalls
    return load_config(None, VIRTUAL_SAFETY)


class Trace:
    """Telemetry collected from a running rig into one array (the ring holds only the last seconds)."""

    def __init__(self, rig: Rig):
        self.rig = rig
        self.cursor = 0
        self.chunks: list[np.ndarray] = []
        self.lost = 0

    def pull(self) -> np.ndarray:
        recs, self.cursor, lost = self.rig.shm.telemetry.read(self.cursor)
        self.lost += lost
        if len(recs):
            self.chunks.append(recs["data"].copy())
        return recs["data"]

    @property
    def data(self) -> np.ndarray:
        return np.concatenate(self.chunks) if self.chunks else np.zeros((0, 1))

    def wait(self, predicate, timeout_s: float, what: str) -> np.ndarray:
        """Pull until `predicate(new rows)` holds for some pulled chunk; the rows where it first held."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            rows = self.pull()
            self.rig.poll()
            if len(rows) and predicate(rows):
                return rows
            time.sleep(POLL_S)
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")


def run_driver(rig: Rig, trace: Trace | None, timeout_s: float, what: str) -> None:
    """Until the driver hand has finished its sequence; the rig must not fault meanwhile."""
    deadline = time.monotonic() + timeout_s
    while not rig.actuator.snapshot().driver_finished:
        if trace is not None:
            trace.pull()
        rig.poll()
        st = rig.read_status()
        assert st["state_name"] != "FAULT", st["fault_text"]
        assert time.monotonic() < deadline, f"the driver did not finish {what} within {timeout_s} s"
        time.sleep(POLL_S)


def wait_state(rig: Rig, state: RigState, timeout_s: float = 30.0) -> dict:
    return rig.wait_for(lambda st: st["state_name"] == state.name, timeout_s, f"state {state.name}")


def after_stalls(data: np.ndarray, settle_s: float = 0.02) -> np.ndarray:
    """Records during and `settle_s` after a stall of this machine: a tick that came more than a period late
    (skipped deadlines) or feedback more than two periods old. The model is held while the loop does not run."""
    stalled = (data[:, C["elapsed_ticks"]] > 1) | (data[:, C["feedback_age_s"]] > 2 * PERIOD_S)
    out = np.zeros(len(data), bool)
    for i in np.nonzero(stalled)[0]:
        out[i : i + round(settle_s / PERIOD_S)] = True
    return out


SESSIONS = 2  # a session the machine stalled through most of is recorded again, at most this many in all


def _one_two_session(profile) -> np.ndarray:
    """One N-1-2 session on the virtual rig: its records from INIT on (checked: no fault, both shifts, none lost)."""
    virtual = VirtualOptions(driver="N-1-2", driver_force_N=DRIVER_FORCE_N)
    with Rig(virtual_rig_config(), profile, virtual=virtual, kinds=("physical",)) as rig:
        trace = Trace(rig)
        run_driver(rig, trace, 90.0, "N-1-2")
        st = rig.wait_for(lambda st: st["gear"] == 2, 5.0, "gear 2")
        trace.pull()
        assert st["faults"] == 0 and st["shifts_completed"] >= 2
    data = trace.data
    live = data[np.isin(data[:, C["state"]], (RigState.INIT, RigState.RUNNING))]
    init_start = np.nonzero(live[:, C["state"]] == RigState.INIT)[0][0]
    live = live[init_start:]
    assert np.all(np.diff(live[:, C["tick"]]) == 1), "telemetry records were lost"
    return live


def test_one_two_on_fwd_midsize_ends_in_gear_2_and_the_load_cell_matches_the_model(physical_renderer):
    profile = resolve_profile("fwd-midsize")
    # Within a stall the drive holds a command the model has moved on from (the loop did not run): the error of
    # those ticks measures the machine, not the runtime (a stall across a synchronizer release gave 15 % over
    # all ticks with 3.0 % on the rest), so the acceptance is taken on the rest, which must be most of the run. A
    # session this machine stalled through most of is recorded again, then the test skips naming the share.
    for _ in range(SESSIONS):
        live = _one_two_session(profile)
        running = live[:, C["state"]] == RigState.RUNNING
        steady = running & ~after_stalls(live)
        if steady[1:].sum() >= 0.5 * running[1:].sum():
            break
    else:
        pytest.skip(
            f"this machine stalled through most of {SESSIONS} sessions (the last: {steady.sum()} of "
            f"{running.sum()} running ticks more than 20 ms from a stall)"
        )
    # the model's mechanism force at each recorded state, replayed offline as the loop ticked it
    packed = physical_renderer.pack(profile)
    lever = live[:, [C["x_m"], C["y_m"], C["vx_m_s"], C["vy_m_s"]]]
    mechanism, _ = replay_ticks(physical_renderer, packed, lever, live[:, C["model_ticks"]])
    # the knob's own inertia, which the drive renders: knob mass times the recorded acceleration
    knob_mass = physical_renderer.knob_mass(packed)
    inertia = knob_mass * np.gradient(live[:, C["vx_m_s"]], live[:, C["t_s"]])
    peak = np.max(np.abs(live[running, C["load_x_N"]]))
    assert peak > 10.0, "the shift produced no force to compare"

    def rms(a: np.ndarray, b: np.ndarray, where: np.ndarray) -> float:
        return float(np.sqrt(np.mean((a[where] - b[where]) ** 2)))

    # The load cell measures the hand's force: the rendered mechanism force plus the knob's inertia, as the offline
    # simulation of a position manoeuvre has it. The command the loop renders at a record's state acts on the
    # knob from the drive's next cycle on, which the loop reads with the next record: the load cell and the
    # knob's inertia of record i + 1 against the mechanism's force at record i.
    measured, rendered = live[1:, C["load_x_N"]], -live[:-1, C["cmd_shift_force_N"]] + inertia[1:]
    model, steady, running = mechanism[:-1] + inertia[1:], steady[1:], running[1:]
    steady_rms, all_rms = rms(measured, model, steady), rms(measured, model, running)
    print(
        f"load cell vs offline model: RMS {steady_rms:.2f} N = {100 * steady_rms / peak:.1f} % of the peak "
        f"{peak:.1f} N over {steady.sum()} of {running.sum()} running ticks (the rest within 20 ms of a stall of "
        f"this machine; over all: {100 * all_rms / peak:.1f} %); load cell vs command "
        f"{rms(measured, rendered, steady):.2f} N"
    )
    assert steady_rms <= 0.05 * peak, f"load cell vs offline model: RMS {steady_rms:.2f} N over 5 % of {peak:.1f} N"


def test_full_sequence_completes_with_no_fault():
    virtual = VirtualOptions(driver="N-1-2-3-4-5-4-3", driver_force_N=DRIVER_FORCE_N)
    with Rig(virtual_rig_config(), resolve_profile("fwd-midsize"), virtual=virtual, kinds=("physical",)) as rig:
        run_driver(rig, None, 180.0, "N-1-2-3-4-5-4-3")
        st = rig.wait_for(lambda st: st["gear"] == 3, 5.0, "gear 3")
        assert st["faults"] == 0 and st["shifts_completed"] >= 7


@pytest.fixture(scope="module")
def fault_rig():
    """One rig for the fault tests, with the test hook that lets a renderer return NaN; each test leaves it
    RUNNING again (the fault reset is part of what they check)."""
    virtual = VirtualOptions(driver="N-1-2-1-2-1-2-1-2-1-2-1-2-1-2", driver_force_N=DRIVER_FORCE_N)
    with Rig(
        rig_config(), resolve_profile("fwd-midsize"), virtual=virtual, test_hooks=True, kinds=("physical",)
    ) as rig:
        wait_state(rig, RigState.RUNNING, 60.0)
        yield rig


def _reset_to_running(rig: Rig) -> dict:
    assert "FAULT cleared" in rig.reset_fault(timeout_s=10.0)
    return wait_state(rig, RigState.RUNNING, 20.0)


def test_reset_only_in_fault_and_a_profile_is_refused_while_in_fault(fault_rig):
    rig = fault_rig
    with pytest.raises(RigError, match=r"reset refused: not in FAULT \(state RUNNING\)"):
        rig.reset_fault(timeout_s=10.0)
    rig.estop("test e-stop")
    st = wait_state(rig, RigState.FAULT, 5.0)
    assert st["fault_code"] == FaultCode.ESTOP
    before = rig.active_profile()
    with pytest.raises(RigError, match=r"the rig is in FAULT \(test e-stop\): reset it first"):
        rig.load_profile(resolve_profile("rwd-sports"))
    with pytest.raises(RigError, match="the rig is in FAULT"):
        rig.set_params({"limits.max_force": 90.0})
    assert rig.active_profile() is before
    trace = Trace(rig)
    trace.cursor = rig.shm.telemetry.head
    seen = len(rig.events)
    st = _reset_to_running(rig)
    assert st["active_hash"] == before.content_hash[:64]
    # back through SETUP and INIT: the output ramps in from zero again
    steps = [(e["from"], e["to"]) for e in rig.events[seen:] if e["event"] == "state"]
    assert steps[-3:] == [("FAULT", "SETUP"), ("SETUP", "INIT"), ("INIT", "RUNNING")], steps
    trace.pull()
    scale = trace.data[:, C["output_scale"]]
    states = trace.data[:, C["state"]]
    assert scale[states == RigState.INIT].min() < 0.1 and scale[-1] == 1.0


def test_live_parameter_change_is_acknowledged_and_crossfades(fault_rig):
    rig = fault_rig
    trace = Trace(rig)
    trace.cursor = rig.shm.telemetry.head
    before = rig.active_profile()
    after = rig.set_params({"limits.max_force": 80.0})
    assert after.content_hash != before.content_hash and rig.active_profile() is after
    st = rig.read_status()
    assert st["active_hash"] == after.content_hash[:64] and st["state_name"] == "RUNNING"

    def fade_of(data: np.ndarray) -> np.ndarray | None:
        """The crossfade weights from the first tick below 1 to the first tick back at 1 (None: not yet)."""
        w = data[:, C["crossfade"]]
        start = np.nonzero(w < 1.0)[0]
        if not len(start):
            return None
        end = np.nonzero(w[start[0] :] == 1.0)[0]
        return w[start[0] : start[0] + end[0] + 1] if len(end) else None

    trace.wait(lambda rows: fade_of(trace.data) is not None, 5.0, "a complete crossfade")
    fade = fade_of(trace.data)
    assert np.all(np.diff(fade) > 0), "the crossfade weight must rise monotonically"
    assert fade[0] <= 0.05 and 2 <= len(fade) <= 201  # from ~0 to 1 in 0.2 s: 200 ticks, fewer if some skipped
    t_start = trace.data[np.argmax(trace.data[:, C["crossfade"]] < 1.0), C["t_s"]]
    # more than 50 ticks from 0.25 s after the change: counted, not timed (a stall of the machine skips ticks)
    trace.wait(lambda rows: np.sum(trace.data[:, C["t_s"]] > t_start + 0.25) > 50, 5.0, "50 ticks after the fade")
    data = trace.data
    settled = data[data[:, C["t_s"]] > t_start + 0.25]
    assert len(settled) > 50
    assert np.all(np.abs(settled[:, C["cmd_shift_force_N"]]) <= 80.0 + 1e-9), "the new profile's limit holds"
    assert rig.read_status()["faults"] == st["faults"]
    rig.load_profile(before)


def test_corrupted_frames_are_counted_and_ignored(fault_rig):
    rig = fault_rig
    before = rig.read_status()
    codec = ActuatorCodec(DRIVE)
    good = codec.encode("Feedback_Shift", {"Position": 0.0, "Velocity": 0.0, "LoadCellForce": 0.0, "DriveState": 1})
    import can

    bad_crc = can.Message(
        arbitration_id=good.arbitration_id,
        is_extended_id=False,
        data=bytes([good.data[0] ^ 0x5A]) + bytes(good.data[1:]),
    )
    unknown = can.Message(arbitration_id=0x555, is_extended_id=False, data=bytes(8))
    short = can.Message(arbitration_id=0x182, is_extended_id=False, data=bytes(4))
    with open_bus("socketcand", "can0", None, host="127.0.0.1", port=rig.hub_port) as bus:
        for msg in (bad_crc, bad_crc, bad_crc, unknown, unknown, short, short):
            bus.send(msg)
        st = rig.wait_for(
            lambda st: (
                st["bad_crc"] >= before["bad_crc"] + 3
                and st["bad_unknown_id"] >= before["bad_unknown_id"] + 2
                and st["bad_length"] >= before["bad_length"] + 2
            ),
            10.0,
            "the bad frames to be counted",
        )
    assert st["state_name"] == "RUNNING" and st["faults"] == before["faults"]
    assert st["bad_crc"] - before["bad_crc"] == 3
    assert st["bad_unknown_id"] - before["bad_unknown_id"] == 2
    assert st["bad_length"] - before["bad_length"] == 2


def test_a_renderer_returning_nan_faults_and_does_not_crash(fault_rig):
    rig = fault_rig
    trace = Trace(rig)
    trace.cursor = rig.shm.telemetry.head
    faults = rig.read_status()["faults"]
    rig.inject_nan()
    st = wait_state(rig, RigState.FAULT, 5.0)
    assert st["fault_code"] == FaultCode.NON_FINITE_OUTPUT and "non-finite" in st["fault_text"]
    assert st["faults"] == faults + 1
    # the force ramps to zero from the last good command; the loop keeps running
    rows = trace.wait(
        lambda rows: np.any((rows[:, C["state"]] == RigState.FAULT) & (np.abs(rows[:, C["cmd_shift_force_N"]]) == 0.0)),
        5.0,
        "the commanded force to reach zero",
    )
    assert np.all(np.isfinite(trace.data[:, C["cmd_shift_force_N"]]))
    assert rig.loop_alive and len(rows)
    _reset_to_running(rig)


def test_actuator_killed_mid_shift_faults_within_the_timeout_and_feedback_does_not_re_enable(fault_rig):
    rig = fault_rig
    trace = Trace(rig)
    trace.cursor = rig.shm.telemetry.head
    # mid-shift: the knob moving along the shift axis in the running state
    trace.wait(
        lambda rows: np.any((rows[:, C["state"]] == RigState.RUNNING) & (np.abs(rows[:, C["vx_m_s"]]) > 0.05)),
        60.0,
        "the hand to move the knob along the shift axis",
    )
    t_kill = time.perf_counter()
    rig.actuator.kill()
    st = wait_state(rig, RigState.FAULT, 5.0)
    # whichever comes first: the supervisor sees the process die (its poll), or the feedback goes stale
    assert st["fault_code"] in (FaultCode.FEEDBACK_STALE, FaultCode.PROCESS_DIED), st["fault_text"]
    fault = [e for e in rig.events if e["event"] == "state" and e["to"] == "FAULT"][-1]
    t_fault = fault["t_s"]
    trace.wait(lambda rows: rows[-1, C["t_s"]] > t_fault + FAULT_RAMP_S + 0.05, 5.0, "the fault ramp")
    data = trace.data
    window = data[(data[:, C["t_s"]] >= t_kill) & (data[:, C["t_s"]] <= t_fault)]
    # the last feedback the loop took (frames already on their way when the process died count too): from the
    # record of the fault's tick, whose feedback age runs from it
    at_fault = data[np.nonzero(data[:, C["t_s"]] >= t_fault)[0][0]]
    t_last = at_fault[C["t_s"]] - at_fault[C["feedback_age_s"]]
    # the loop's own stalls (a virtual machine that does not run) count neither as feedback nor as ticks; frames
    # sent before the kill may reach the loop that much later, and up to IN_FLIGHT_S through the hub's process
    stalled_s = float(np.sum(window[:, C["elapsed_ticks"]] - 1)) * PERIOD_S
    assert t_last <= t_kill + stalled_s + IN_FLIGHT_S, (
        "feedback went on after the actuator was killed",
        t_last - t_kill,
        stalled_s,
    )
    assert t_fault - t_last <= TIMEOUT_S + stalled_s + 2 * PERIOD_S, (t_fault - t_last, stalled_s)
    after = data[data[:, C["t_s"]] >= t_fault]
    force = np.abs(after[:, C["cmd_shift_force_N"]]) + np.abs(after[:, C["cmd_select_force_N"]])
    zero = np.nonzero(force == 0.0)[0]
    assert len(zero), "the commanded force never reached zero"
    assert after[zero[0], C["t_s"]] - t_fault <= FAULT_RAMP_S + 2 * PERIOD_S + stalled_s + 0.05
    assert np.all(force[zero[0] :] == 0.0)
    # the actuator comes back: feedback is valid again, but the rig stays in FAULT with the drive disabled
    t_restart = time.perf_counter()
    rig.restart_actuator()
    st = rig.wait_for(lambda st: st["feedback_age_s"] < 0.02, 30.0, "feedback to return")
    ticks = st["ticks"]
    st = rig.wait_for(lambda st: st["ticks"] > ticks + 500, 10.0, "500 ticks with feedback")
    assert st["state_name"] == "FAULT"  # fresh feedback over those ticks is checked on the telemetry below
    trace.pull()
    data = trace.data
    assert np.all(data[data[:, C["t_s"]] >= t_fault, C["state"]] == RigState.FAULT)
    back = data[(data[:, C["t_s"]] >= t_restart) & (data[:, C["feedback_age_s"]] < 0.02)]
    assert len(back) > 400
    assert np.all(back[:, C["drive_status"]] == 0), "the drive was enabled again without a fault reset"
    rig.actuator.kill()  # dead again: a reset is refused while a process of the rig is dead
    rig.wait_for(lambda st: "virtual actuator" in rig.dead_processes, 5.0, "the supervisor to see the actuator die")
    with pytest.raises(RigError, match=r"reset refused: the virtual actuator process died \(killed by SIGKILL\)"):
        rig.reset_fault()
    rig.restart_actuator()
    rig.wait_for(lambda st: st["feedback_age_s"] < 0.02, 30.0, "feedback to return")
    st = _reset_to_running(rig)
    assert st["faults"] >= 1


def _watch_death(rig: Rig, name: str, timeout_s: float) -> float:
    """Poll as the rig CLI does until the supervisor has seen process `name` die; the longest gap between two
    polls beyond POLL_S (this process's own stalls, which delay what it notices)."""
    deadline = time.monotonic() + timeout_s
    last, late = time.monotonic(), 0.0
    while name not in rig.dead_processes:
        rig.poll()
        now = time.monotonic()
        late, last = max(late, now - last - POLL_S), now
        assert now < deadline, f"the supervisor did not see the {name} die within {timeout_s} s"
        time.sleep(POLL_S)
    return late


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


def test_a_dead_hub_faults_within_100_ms_and_the_rig_shuts_down(fault_rig, capsys):
    # the last test on fault_rig: the hub (the rig's CAN bus) does not come back
    rig = fault_rig
    if rig.dead_processes:  # a test before this one failed with the actuator dead
        rig.restart_actuator()
    st = rig.wait_for(lambda st: st["feedback_age_s"] < 0.02, 30.0, "fresh feedback")
    if st["state_name"] == "FAULT":
        _reset_to_running(rig)
    wait_state(rig, RigState.RUNNING, 20.0)
    trace = Trace(rig)
    trace.cursor = rig.shm.telemetry.head
    pids, shm_name = rig.pids, rig.shm.name
    t_kill = time.perf_counter()
    os.kill(pids["socketcand hub"], signal.SIGKILL)
    late = _watch_death(rig, "socketcand hub", 10.0)
    st = wait_state(rig, RigState.FAULT, 5.0)
    fault = [e for e in rig.events if e["event"] == "state" and e["to"] == "FAULT"][-1]
    trace.pull()
    data = trace.data
    window = data[(data[:, C["t_s"]] >= t_kill) & (data[:, C["t_s"]] <= fault["t_s"])]
    stalled_s = float(np.sum(window[:, C["elapsed_ticks"]] - 1)) * PERIOD_S
    # the loop's bus fails at once, or the supervisor's next poll tells it; stalls of either delay it
    assert fault["t_s"] - t_kill <= 0.1 + stalled_s + late, (fault["t_s"] - t_kill, stalled_s, late)
    assert st["fault_code"] in (FaultCode.PROCESS_DIED, FaultCode.CAN_ERROR), st["fault_text"]
    # the actuator, whose bus the hub was, may end after it (a broken pipe): the hub's death is the first noticed
    assert rig.process_fault == "the socketcand hub process died (killed by SIGKILL)", rig.process_exits
    t0 = time.monotonic()
    rig.stop()
    stop_s = time.monotonic() - t0
    assert all(_gone(pid) for pid in pids.values()), pids
    assert not (Path("/dev/shm") / shm_name).exists()
    summary = rig.summary()
    assert summary["state"] == "FAULT" and summary["fault"].startswith("the socketcand hub process died")
    with capsys.disabled():
        print(
            f"\nhub death: FAULT {(fault['t_s'] - t_kill) * 1e3:.1f} ms after the kill, rig stopped in {stop_s:.2f} s"
        )


def test_a_dead_loop_is_the_rigs_fault_and_nothing_outlives_the_rig(capsys):
    virtual = VirtualOptions(driver="N-1-2", driver_force_N=DRIVER_FORCE_N)
    rig = Rig(virtual_rig_config(), resolve_profile("crisp-sport"), virtual=virtual, kinds=("behavioural",))
    with rig:
        wait_state(rig, RigState.RUNNING, 60.0)
        pids, shm_name = rig.pids, rig.shm.name
        os.kill(pids["rig loop"], signal.SIGKILL)
        _watch_death(rig, "rig loop", 10.0)
        assert rig.process_fault == "the rig loop process died (killed by SIGKILL)"
        t0 = time.monotonic()
    stop_s = time.monotonic() - t0
    assert all(_gone(pid) for pid in pids.values()), pids
    assert not (Path("/dev/shm") / shm_name).exists()
    summary = rig.summary()
    assert summary["state"] == "FAULT" and summary["faults"] >= 1
    assert summary["fault"] == "the rig loop process died (killed by SIGKILL)"
    with capsys.disabled():
        print(f"\nloop death: rig stopped in {stop_s:.2f} s")
