"""Recordings that survive a kill -9 of the process writing them: the signals' MF4 (`SignalRecorder`, read
with asammdf) and the raw CAN BLF (`CanRecorder`, read with `can.BLFReader`); and memory that stays flat."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import can
import numpy as np
import pytest
from asammdf import MDF

from runtime.can_link import BLF_CONTAINER_BYTES, CanRecorder
from runtime.signal_recording import SignalRecorder

NAMES = ("t_s", "tick", "x_m", "cmd_shift_force_N", "sleeve_position_m")
WAIT_S = 60.0


def _rows(start: int, n: int) -> np.ndarray:
    i = np.arange(start, start + n, dtype=float)
    return np.column_stack([100.0 + i * 1e-3, i, 0.05 * np.sin(i / 50), 3.0 * np.cos(i / 70), np.full(n, np.nan)])


def test_mf4_is_written_as_it_goes_and_finalised_at_close(tmp_path):
    path = tmp_path / "s.mf4"
    rec = SignalRecorder(path, NAMES)
    rec.add(_rows(0, 1))
    rec.add(_rows(1, 999))
    with MDF(path) as m:  # readable while it is being written
        assert len(m.get("tick").samples) == 1000
    rec.add(_rows(1000, 500))
    rec.close()
    assert path.read_bytes()[:8] == b"MDF     "
    with MDF(path) as m:
        x = m.get("x_m")
        assert x.unit == "m" and m.get("cmd_shift_force_N").unit == "N"
        np.testing.assert_array_equal(x.samples, _rows(0, 1500)[:, 2])
        np.testing.assert_allclose(x.timestamps, np.arange(1500) * 1e-3, atol=1e-9)
        assert np.all(np.isnan(m.get("sleeve_position_m").samples))


def test_an_empty_mf4_recording_is_still_a_valid_file(tmp_path):
    path = tmp_path / "empty.mf4"
    SignalRecorder(path, NAMES).close()
    with MDF(path) as m:
        assert len(m.groups) == 0


WRITER = textwrap.dedent(
    """
    import sys
    from pathlib import Path

    import numpy as np

    from runtime.signal_recording import SignalRecorder

    def _rows(start, n):
        i = np.arange(start, start + n, dtype=float)
        return np.column_stack([100.0 + i * 1e-3, i, np.sin(i), np.cos(i), np.full(n, np.nan)])

    rec = SignalRecorder(Path(sys.argv[1]), ("t_s", "tick", "x_m", "cmd_shift_force_N", "sleeve_position_m"))
    start = 0
    while True:
        rec.add(_rows(start, 40))  # one poll of the supervisor: 40 ticks
        start += 40
        print(start, flush=True)
    """
)


@pytest.mark.parametrize("suffix", [".mf4", ".csv"])
def test_signals_survive_a_kill_9_of_the_writer(tmp_path, suffix):
    path = tmp_path / f"killed{suffix}"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True, cwd=root)
    try:
        written = 0
        deadline = time.monotonic() + WAIT_S
        while written < 8_000:  # 8 s of a 1 kHz rig
            line = proc.stdout.readline()
            assert line and time.monotonic() < deadline, "the writer stopped"
            written = int(line)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(WAIT_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(WAIT_S)
    if suffix == ".mf4":
        with MDF(path) as m:
            ticks = m.get("tick").samples
    else:
        ticks = np.genfromtxt(path, delimiter=",", names=True)["tick"]
    # every record the writer had finished before the kill is there, in order, exactly
    assert len(ticks) >= written
    np.testing.assert_array_equal(ticks[:written], np.arange(written))


def test_raw_can_survives_a_kill_9_of_the_recorder_up_to_one_container(tmp_path):
    path = tmp_path / "killed.blf"
    recorder = CanRecorder(str(path))
    frames = [
        can.Message(timestamp=1000.0 + i * 2e-4, arbitration_id=0x181, is_extended_id=False, data=bytes([i % 256] * 8))
        for i in range(10_000)
    ]
    for i in range(0, len(frames), 64):  # batches as the link hands them over, at the rig's pace (5 per ms)
        recorder.write(frames[i : i + 64])
        time.sleep(64 / 5000)
    sent = len(frames) - recorder.dropped  # on a loaded machine the recorder may fall behind: counted, not sent
    per_container = BLF_CONTAINER_BYTES // 48  # a CAN message object in BLF: 48 bytes
    deadline = time.monotonic() + WAIT_S
    while len(list(can.BLFReader(str(path)))) < sent - per_container:  # all but the open container is on disk
        assert time.monotonic() < deadline, "the recorder did not write its containers"
        time.sleep(0.05)
    recorder._process.kill()
    recorder.close()
    got = list(can.BLFReader(str(path)))
    assert sent > len(frames) // 2 and len(got) >= sent - per_container  # at most one container: 0.25 s at 1 kHz
