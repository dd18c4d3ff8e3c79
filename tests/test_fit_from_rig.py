"""Record on the rig, fit the design to what was felt: a virtual-rig session on fwd-midsize with a softer linkage
(stiffness x0.8) and more cone friction (x1.2), recorded with `--log`'s signal recorder to CSV and MF4, fitted back
from the CSV through the command line.

The target is the load cell, the hand's force through the drive, not the model's knob force. What bounds the fit
is the drive and the replay, not the load cell's noise (0.02 N steps): at the true parameters the model stays
28-35 N below the load cell through the dog-tooth engagement (20-40 % of the loss there), 3-6 N below while the
knob travels in neutral, and within 0.5 N while the ring blocks (3 % of the loss), the only phase the cone
friction acts in; passing the model's force through the drive's force loop (`demo_compare.drive_force_filter`,
0.66 ms) lowers that loss by 1.4-1.7 % only. So the fit moves the cone friction to shift the engagement's misfit
in time. Measured (docs/performance.md, "Fitting back from a rig recording"): from ten recordings of this test's
profile the stiffness came back within 6.5 % of the truth (25 % off at the start), the cone friction 1-24 % low
(16.7 % low at the start); from six recorded beside busy loops and other work (load 4-19) the stiffness within
7.5 %, the cone friction from 26.2 % low to 0.2 % high. So the stiffness is checked within 12 %; the cone friction
only within 35 % (a bound on where the fit may throw it, not a recovery). The fit must end below its start on its own final objective.

A session that faults on a stall of the machine (the loop not run for the drive's 0.25 s command watchdog: the
rig's honest safety reaction) or has a gap in its last shift is recorded again, then the tests skip naming why.
"""

from __future__ import annotations

import json
import os
import signal
import time

import numpy as np
import pytest

from author.cli import main
from author.fit.targets import read_trace
from physics.errors import TraceError
from profiles import resolve_profile
from runtime.config import VIRTUAL_SAFETY, load_config
from runtime.supervisor import Rig, VirtualOptions

pytestmark = pytest.mark.slow

START = "fwd-midsize"
CHANGES = {"linkage.stiffness": 0.8, "sync.cone_mu": 1.2}  # factors on the library values
TOLERANCE = {"linkage.stiffness": 0.12, "sync.cone_mu": 0.35}  # relative, from the measurements (module docstring)
POLL_S = 0.02


RECORD_TRIES = 2  # sessions recorded at most, until one neither faults on a stall nor has a gap in its last shift
# faults of this machine's stalls, not of the profile (as in tests/test_rig_hostile.py): the loop's feedback watchdog
# and the virtual drive's command watchdog (0.25 s without a command: the loop did not run for that long)
MACHINE_FAULTS = ("no valid feedback", "drive reports FAULT (COMMAND_TIMEOUT)")


def _record(out, profile, stall_s: float = 0.0) -> tuple:
    """(csv, mf4, fault): one N-1-2 session of the driver hand on `profile`, both signal files under `out`, and
    the rig's fault text if it faulted on one of `MACHINE_FAULTS` ("" if not; any other fault fails).
    `stall_s` > 0: the loop process is stopped (SIGSTOP) that long once the hand has taken the knob, a stall of
    the machine made on purpose."""
    csv, mf4 = out / "run.csv", out / "run.mf4"
    virtual = VirtualOptions(driver="N-1-2", driver_force_N=100.0)
    cfg = load_config(None, VIRTUAL_SAFETY)
    with Rig(cfg, profile, virtual=virtual, kinds=("physical",), logs=[str(csv), str(mf4)]) as rig:
        deadline = time.monotonic() + 90.0
        while not rig.actuator.snapshot().driver_finished:
            if stall_s > 0 and rig.actuator.snapshot().steps_done >= 1:
                stall(rig.pids["rig loop"], stall_s)
                stall_s = 0.0
            rig.poll()
            st = rig.read_status()
            if st["state_name"] == "FAULT":
                assert str(st["fault_text"]).startswith(MACHINE_FAULTS), st["fault_text"]
                return csv, mf4, str(st["fault_text"])
            assert time.monotonic() < deadline, "the driver hand did not finish N-1-2 within 90 s"
            time.sleep(POLL_S)
        rig.wait_for(lambda st: st["gear"] == 2, 5.0, "gear 2")
    return csv, mf4, ""


def stall(pid: int, seconds: float) -> None:
    """Stop process `pid` for `seconds` (SIGSTOP, then SIGCONT): the machine not running it."""
    os.kill(pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)  # the stall itself, not a wait for a condition
    finally:
        os.kill(pid, signal.SIGCONT)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """(csv, mf4, truth): a session on the changed profile whose last shift is a fit target. A machine too
    loaded to hold the rate loses the drive's feedback for tens of ms (`targets.MAX_SAMPLE_GAP_S`, refused as
    a target), or stalls the loop past a watchdog (the rig's honest FAULT, `MACHINE_FAULTS`): then it records
    again, and after `RECORD_TRIES` such sessions the tests skip, naming the gap or the fault."""
    start = resolve_profile(START)
    truth = {name: float(start.parameters[name]) * k for name, k in CHANGES.items()}
    profile = start.with_values(truth, "test")
    for _ in range(RECORD_TRIES):
        csv, mf4, fault = _record(tmp_path_factory.mktemp("rig"), profile)
        if fault:
            lost = f"the rig faulted: {fault}"
            continue
        try:
            read_trace(str(csv))
        except TraceError as e:
            lost = str(e)
            continue
        return csv, mf4, truth
    pytest.skip(f"this machine did not hold the rig's rate in {RECORD_TRIES} sessions: {lost}")


def test_csv_and_mf4_recordings_read_as_the_same_one_shift_trace(recording):
    csv, mf4, _ = recording
    a, b = read_trace(str(csv)), read_trace(str(mf4))
    assert set(a) == set(b)
    assert a["gear"][0] == 1 and a["gear"][-1] == 2  # the last shift, 1-2, not the session
    assert np.all(np.diff(a["time_s"]) > 0) and 0.3 < a["time_s"][-1] < 2.0
    np.testing.assert_allclose(a["knob_position_m"], b["knob_position_m"], atol=1e-8)  # CSV: 9 digits
    np.testing.assert_allclose(a["knob_force_N"], b["knob_force_N"], atol=1e-5)
    np.testing.assert_allclose(a["time_s"], b["time_s"], atol=1e-6)


def test_fit_from_the_rig_recording_recovers_the_changed_parameters(recording, tmp_path, capsys):
    csv, _, truth = recording
    argv = ["fit", str(csv), "--start", START, "--free", ",".join(CHANGES), "--out", str(tmp_path / "fitted.json")]
    assert main([*argv, "--max-iterations", "8", "--no-progress", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["final_loss"] < data["initial_loss"]
    fitted = {name: data["params"][name]["fitted"] for name in CHANGES}
    print(json.dumps({"truth": truth, "fitted": fitted}))
    for name, tol in TOLERANCE.items():
        assert fitted[name] == pytest.approx(truth[name], rel=tol), name


def test_a_loop_stalled_past_the_drives_command_watchdog_is_a_machine_fault_that_records_again(tmp_path):
    """The loop stopped for 0.6 s (the virtual drive's command watchdog: 0.25 s): the drive faults and the rig
    with it, and `_record` returns that fault (the fixture records again) instead of failing the test."""
    _, _, fault = _record(tmp_path, resolve_profile(START), stall_s=0.6)
    assert fault.startswith(MACHINE_FAULTS), fault
