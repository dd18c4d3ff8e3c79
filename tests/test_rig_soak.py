"""Soak: `shiftfeel rig --virtual` at 1 kHz with a shifting hand, recording signals (.mf4) and raw CAN (.blf),
then a kill -9 of the supervisor.

Checks the memory of the supervisor, the loop and the actuator (RSS at the end within 20 MB of the value after
the first minute), that no telemetry was lost (every tick in the recording, in order), that the recordings
survive the kill (readable with asammdf and `can.BLFReader`, complete up to at most 1 s before it), and that no
process of the rig and no shared-memory segment outlives the supervisor.

`SHIFTFEEL_SOAK_S` sets the soak's length in seconds (default 120; the README's 60 min run is
`SHIFTFEEL_SOAK_S=3600 python -m pytest -q tests/test_rig_soak.py -s`). It waits on the rig's own output and
on the clock only: a soak is a length of time, and the machine's stalls are part of what it soaks.
"""

from __future__ import annotations

import glob
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import numpy as np
import pytest

pytestmark = pytest.mark.slow

SOAK_S = float(os.environ.get("SHIFTFEEL_SOAK_S", "120"))
FIRST_MINUTE_S = min(60.0, SOAK_S / 3)
RSS_DRIFT_BYTES = 20 * 2**20
START_TIMEOUT_S = 300.0  # compiling both renderers on a loaded 2-core machine (the persistent cache helps)
KILL_SURVIVAL_S = 1.0  # everything up to this long before the kill must be on disk
EXIT_TIMEOUT_S = 10.0
SHIFT_CYCLE = ["1", "2", "3", "4", "5", "4", "3", "2"]
CYCLE_MIN_S = 20.0  # a cycle of 8 shifts takes longer than this; the hand keeps shifting for the whole soak
DRIVER = "-".join(["N"] + SHIFT_CYCLE * max(40, math.ceil(SOAK_S / CYCLE_MIN_S)) + ["1", "N"])


def _rss(pid: int, out: Output) -> int:
    """Resident set size of a rig process, bytes; a process that is gone fails the soak with the rig's output."""
    try:
        text = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        raise AssertionError(f"rig process {pid} ended during the soak:\n" + "".join(out.lines[-30:])) from None
    return int(re.search(r"^VmRSS:\s+(\d+) kB", text, re.M).group(1)) * 1024


def children(pid: int) -> list[int]:
    out = []
    for stat in glob.glob("/proc/[0-9]*/stat"):
        try:
            fields = Path(stat).read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            out.append(int(stat.split("/")[2]))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


class Output:
    """The rig's stderr, read on a thread; `wait_for(pattern)` waits (bounded) for a line matching it."""

    def __init__(self, proc: subprocess.Popen):
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._proc = proc
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        for line in self._proc.stderr:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()

    def wait_for(self, pattern: str, timeout_s: float) -> re.Match:
        deadline = time.monotonic() + timeout_s
        rx = re.compile(pattern)
        with self._cond:
            while True:
                for line in self.lines:
                    if m := rx.search(line):
                        return m
                left = deadline - time.monotonic()
                assert left > 0 and self._proc.poll() is None, (
                    f"no {pattern!r} from the rig within {timeout_s} s:\n" + "".join(self.lines[-20:])
                )
                self._cond.wait(min(left, 0.5))


@pytest.mark.timeout(SOAK_S + START_TIMEOUT_S + 120.0)  # the suite's 300 s per test would cut a soak short
def test_soak_memory_flat_no_telemetry_loss_and_recordings_survive_a_kill_of_the_supervisor(tmp_path, capsys):
    mf4, blf = tmp_path / "soak.mf4", tmp_path / "soak.blf"
    # a command line reads best as one
    cmd = [sys.executable, "-m", "author.cli", "rig", "--virtual", "--driver", DRIVER, "--duration",
           str(SOAK_S + START_TIMEOUT_S), "--json", "--log", str(mf4), "--log", str(blf)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out = Output(proc)
        hub = int(out.wait_for(r"socketcand hub on 127\.0\.0\.1:\d+, process (\d+)", START_TIMEOUT_S).group(1))
        out.wait_for(r"rig state INIT -> RUNNING", START_TIMEOUT_S)
        actuator = int(out.wait_for(r"virtual actuator process (\d+)", 10.0).group(1))
        t_running = time.monotonic()
        helpers = [p for p in children(proc.pid) if "resource_tracker" in Path(f"/proc/{p}/cmdline").read_text()]
        (loop,) = [p for p in children(proc.pid) if p not in (hub, actuator, *helpers)]
        watched = {"supervisor": proc.pid, "loop": loop, "actuator": actuator}
        samples: dict[str, list[tuple[float, int]]] = {k: [] for k in watched}
        while (elapsed := time.monotonic() - t_running) < SOAK_S:
            for name, pid in watched.items():
                samples[name].append((elapsed, _rss(pid, out)))
            assert proc.poll() is None, "the rig ended during the soak:\n" + "".join(out.lines[-20:])
            time.sleep(min(5.0, max(0.0, SOAK_S - elapsed)))
        for name, pid in watched.items():
            samples[name].append((time.monotonic() - t_running, _rss(pid, out)))
        family = [pid for pid in children(proc.pid) if pid not in helpers]
        grandchildren = [c for pid in family for c in children(pid)]  # the loop's raw CAN recorder
        shm = glob.glob(f"/dev/shm/shiftfeel-rig-{proc.pid}-*")
        assert shm, "the rig's shared memory segment is not where it should be"
        t_kill, t_kill_wall = time.perf_counter(), time.time()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(EXIT_TIMEOUT_S)
        deadline = time.monotonic() + EXIT_TIMEOUT_S
        while any(alive(p) for p in family + grandchildren) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in family + grandchildren if alive(p)], "rig processes outlived the supervisor"
        while any(Path(p).exists() for p in shm) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not [p for p in shm if Path(p).exists()], "the shared memory outlived the rig"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(EXIT_TIMEOUT_S)

    # memory: flat after the first minute
    drift = {}
    for name, series in samples.items():
        t = np.array([s[0] for s in series])
        rss = np.array([s[1] for s in series], float)
        after = rss[t >= FIRST_MINUTE_S]
        drift[name] = (float(rss[np.argmax(t >= FIRST_MINUTE_S)]), float(after.max()), float(rss[-1]))
    # the recording: readable after the kill, every tick in order, up to at most 1 s before the kill
    from asammdf import MDF

    with MDF(mf4) as m:
        ticks = m.get("tick").samples
        t_s = m.get("t_s").samples
    frames = list(can.BLFReader(str(blf)))
    first_tick, last_t = (ticks[0], t_s[-1]) if len(ticks) else (np.nan, np.nan)
    last_frame = frames[-1].timestamp if frames else np.nan
    with capsys.disabled():  # the figures first: a soak is too long to run again for them
        mb = {k: tuple(round(v / 2**20, 1) for v in d) for k, d in drift.items()}
        print(
            f"\nsoak {SOAK_S:.0f} s: RSS MB (after the first minute, max after it, end): {mb}; "
            f"{len(ticks)} ticks recorded (first {first_tick:.0f}, gaps {np.count_nonzero(np.diff(ticks) != 1)}), "
            f"the last {t_kill - last_t:.3f} s before the kill; "
            f"{len(frames)} CAN frames, the last {t_kill_wall - last_frame:.3f} s before the kill"
        )
    assert len(ticks) > 0.5 * SOAK_S * 1000, len(ticks)
    assert np.all(np.diff(ticks) == 1), f"telemetry lost: {np.count_nonzero(np.diff(ticks) != 1)} gaps"
    assert not [line for line in out.lines if "signal recording lost" in line]
    assert t_s[-1] >= t_kill - KILL_SURVIVAL_S, (t_kill - t_s[-1], "s of signals lost before the kill")
    ids = {f.arbitration_id for f in frames}
    assert {0x101, 0x102, 0x103, 0x181, 0x182} <= ids
    assert frames[-1].timestamp >= t_kill_wall - KILL_SURVIVAL_S, t_kill_wall - frames[-1].timestamp
    for name, (first, peak, _) in drift.items():
        assert peak - first <= RSS_DRIFT_BYTES, (name, "grew", (peak - first) / 2**20, "MB after the first minute")
