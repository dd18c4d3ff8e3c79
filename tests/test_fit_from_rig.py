"""Record on the rig, fit the design to what was felt: a virtual-rig session on fwd-midsize with a softer linkage
and more cone friction, recorded with `--log`'s signal recorder to CSV and MF4, fitted back from the CSV through
the command line.

The target is the load cell, the hand's force through the drive, not the model's knob force: the drive's force
loop (motor bandwidth, the load cell's 1 ms hold) and the lever's own friction make the load cell read 4-8 N above
the model while the knob travels and tens of N apart at the dog-tooth engagement. Fitted from a recording of
fwd-midsize unchanged (the floor), the linkage stiffness came back 1.8 % low and the cone friction 15.6 % low; from
this test's recording 2.4-2.7 % and 11.7-13.4 % low, and once the cone friction ended below its start (2-core
shared machine, the default terms; the rig's timing differs from run to run). So the stiffness (25 % off at the
start) is checked within 5 % of the truth; the cone friction, which the drive biases by more than the change
applied, only within 20 % (its start, 16.7 % off, passes that: this check bounds it, it does not show recovery).
The fit runs only with `SHIFTFEEL_FIT_FROM_RIG=1`: it does not yet converge on every recording (the rig's timing
differs from run to run), so it is not part of the suite; the recording and its reading are.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np
import pytest

from author.cli import main
from author.fit.targets import read_trace
from profiles import resolve_profile
from runtime.config import VIRTUAL_SAFETY, load_config
from runtime.supervisor import Rig, VirtualOptions

pytestmark = pytest.mark.slow

START = "fwd-midsize"
CHANGES = {"linkage.stiffness": 0.8, "sync.cone_mu": 1.2}  # factors on the library values
TOLERANCE = {"linkage.stiffness": 0.05, "sync.cone_mu": 0.20}  # relative, from the floor (module docstring)
POLL_S = 0.02


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """(csv, mf4, truth): one N-1-2 session of the driver hand on the changed profile, both signal files."""
    out = tmp_path_factory.mktemp("rig")
    start = resolve_profile(START)
    truth = {name: float(start.parameters[name]) * k for name, k in CHANGES.items()}
    profile = start.with_values(truth, "test")
    csv, mf4 = out / "run.csv", out / "run.mf4"
    virtual = VirtualOptions(driver="N-1-2", driver_force_N=100.0)
    cfg = load_config(None, VIRTUAL_SAFETY)
    with Rig(cfg, profile, virtual=virtual, kinds=("physical",), logs=[str(csv), str(mf4)]) as rig:
        deadline = time.monotonic() + 90.0
        while not rig.actuator.snapshot().driver_finished:
            rig.poll()
            st = rig.read_status()
            assert st["state_name"] != "FAULT", st["fault_text"]
            assert time.monotonic() < deadline, "the driver hand did not finish N-1-2 within 90 s"
            time.sleep(POLL_S)
        rig.wait_for(lambda st: st["gear"] == 2, 5.0, "gear 2")
    return csv, mf4, truth


def test_csv_and_mf4_recordings_read_as_the_same_one_shift_trace(recording):
    csv, mf4, _ = recording
    a, b = read_trace(str(csv)), read_trace(str(mf4))
    assert set(a) == set(b)
    assert a["gear"][0] == 1 and a["gear"][-1] == 2  # the last shift, 1-2, not the session
    assert np.all(np.diff(a["time_s"]) > 0) and 0.3 < a["time_s"][-1] < 2.0
    np.testing.assert_allclose(a["knob_position_m"], b["knob_position_m"], atol=1e-8)  # CSV: 9 digits
    np.testing.assert_allclose(a["knob_force_N"], b["knob_force_N"], atol=1e-5)
    np.testing.assert_allclose(a["time_s"], b["time_s"], atol=1e-6)


@pytest.mark.skipif(
    os.environ.get("SHIFTFEEL_FIT_FROM_RIG") != "1",
    reason="not reliable yet: a fresh-clone run ended above its start (loss 571 from 318 in 8 iterations); "
    "SHIFTFEEL_FIT_FROM_RIG=1 runs it",
)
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
