"""The rig's command line and recordings on the virtual rig, with real processes: `shiftfeel rig --virtual
--duration ... --json`, `--self-test`, `--log` of signals and raw CAN frames, and the CLI's exit after a kill -9
of one of the rig's processes."""

from __future__ import annotations

import argparse
import glob
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import can
import numpy as np
import pytest
from test_rig_e2e import wait_state

from profiles import resolve_profile
from profiles.rig_state import RigState
from runtime import rig_cli
from runtime.config import VIRTUAL_SAFETY, load_config
from runtime.shm import TELEMETRY_BASE
from runtime.supervisor import Rig, VirtualOptions

pytestmark = pytest.mark.slow


def test_cli_duration_json_prints_one_summary(capsys):
    p = argparse.ArgumentParser()
    rig_cli.add_parser(p.add_subparsers(dest="command"), "rig")
    args = p.parse_args(["rig", "--virtual", "--duration", "3", "--json"])
    code = rig_cli.run(args)
    out = capsys.readouterr().out.strip().splitlines()
    assert len(out) == 1
    summary = json.loads(out[0])
    for key in (
        "ticks",
        "overruns",
        "faults",
        "state_changes",
        "shifts_completed",
        "gear",
        "max_command_force_N",
        "bad_frames",
    ):
        assert key in summary
    assert set(summary["tick_compute_us"]) == {"p50", "p99"} and set(summary["lateness_us"]) == {"p50", "p99"}
    # the command goes out before the tick's telemetry: its latency is part of the tick's compute time
    assert 0.0 < summary["command_latency_us"]["p50"] <= summary["tick_compute_us"]["p50"]
    assert summary["ticks"] > 1000 and summary["gear"] == "N"
    assert code == (3 if summary["faults"] else 0)


def test_zenoh_rig_warms_its_validator_while_the_rig_starts(monkeypatch, capsys):
    # the validator's warm-up (seconds: it compiles or loads the stability check's simulation) overlaps the rig's
    # start-up instead of following it; the node then goes online without warming it a second time
    from runtime import zenoh_rig

    calls: list[str] = []
    original_warm, original_start = zenoh_rig.warm_validator, Rig.start

    def warm(rig_id, active):
        calls.append("warm-up begins")
        return original_warm(rig_id, active)

    def start(self):
        original_start(self)
        calls.append("rig started")

    monkeypatch.setattr(zenoh_rig, "warm_validator", warm)
    monkeypatch.setattr(Rig, "start", start)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    p = argparse.ArgumentParser()
    rig_cli.add_parser(p.add_subparsers(dest="command"), "rig")
    args = p.parse_args(
        ["rig", "--virtual", "--duration", "1", "--json", "--rig-id", "warm", "--listen", f"tcp/127.0.0.1:{port}"]
    )
    rig_cli.run(args)
    assert calls == ["warm-up begins", "rig started"]
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["ticks"] > 0


def test_self_test_measures_bare_loop_machine_and_runtime_and_gives_a_verdict(capsys):
    p = argparse.ArgumentParser()
    rig_cli.add_parser(p.add_subparsers(dest="command"), "rig")
    code = rig_cli.run(p.parse_args(["rig", "--self-test", "--seconds", "1", "--json"]))
    report = json.loads(capsys.readouterr().out)
    assert code == (0 if report["holds_rate"] else 3)
    assert report["bare"]["ticks"] + report["bare"]["missed_deadlines"] >= 900
    assert report["runtime"]["ticks"] > 1000
    assert report["runtime"]["faults"] == 0, report["runtime"]["fault"]
    assert set(report["render_us"]) == {"physical", "behavioural"}
    assert all(0.0 < v["p50"] <= v["p99"] for v in report["render_us"].values())
    machine = report["machine"]
    assert machine["sampled_s"] == pytest.approx(0.5, abs=0.05)
    assert machine["tick_p99_floor_us"] >= report["runtime"]["tick_compute_us"]["p50"]
    assert report["reason"] and "verdict" in report["text"] and "machine" in report["text"]


def test_signals_and_raw_can_are_recorded(tmp_path):
    signals, frames = tmp_path / "signals.csv", tmp_path / "frames.asc"
    # The virtual rig's feedback timeout of `shiftfeel rig --virtual`: this test is about recording, not the watchdog.
    cfg = load_config(None, VIRTUAL_SAFETY)
    with Rig(
        cfg,
        resolve_profile("fwd-midsize"),
        virtual=VirtualOptions(),
        logs=[str(signals), str(frames)],
        kinds=("physical",),
    ) as rig:
        st = wait_state(rig, RigState.RUNNING, 60.0)
        rig.wait_for(lambda s: s["ticks"] > st["ticks"] + 500, 10.0, "500 running ticks")
    data = np.genfromtxt(signals, delimiter=",", names=True)
    assert len(data) > 500
    assert set(TELEMETRY_BASE) <= set(data.dtype.names) and "sleeve_position_m" in data.dtype.names
    assert np.all(np.diff(data["tick"]) >= 1)
    text = frames.read_text()
    for frame_id in ("101", "102", "103", "181", "182"):  # the command set and the feedback set
        assert f" {frame_id} " in text or f" {frame_id}x " in text, frame_id


def test_signals_are_recorded_from_the_first_tick_while_the_supervisor_never_polls(tmp_path):
    # the recording drains the telemetry ring on a thread of its own: a supervisor busy for longer than the ring
    # holds (8.2 s; a loaded machine's actuator start-up takes that) loses no tick of it
    signals = tmp_path / "signals.csv"
    cfg = load_config(None, VIRTUAL_SAFETY)
    rig = Rig(cfg, resolve_profile("fwd-midsize"), virtual=VirtualOptions(), logs=[str(signals)], kinds=("physical",))
    with rig:
        ring = rig.shm.telemetry.capacity
        deadline = time.monotonic() + 120.0
        while rig.shm.read_status()["ticks"] < ring + 1000:  # the shared status only: no poll()
            assert time.monotonic() < deadline, "the loop did not tick past the ring within 120 s"
            time.sleep(0.05)
    data = np.genfromtxt(signals, delimiter=",", names=True)
    assert len(data) >= ring + 1000
    assert data["tick"][0] <= 1 and np.all(np.diff(data["tick"]) == 1)
    assert rig.summary()["recording_lost_ticks"] == 0


CLI_EXIT_BOUND_S = 2.0  # issue 14: the rig shuts down the rest and exits within 2 s of a process's death
LOADED_MARGIN = 1.5  # a machine with both cores busy stretches every stage (docs/performance.md, "Runtime")


def test_cli_exits_with_an_honest_summary_and_its_recordings_soon_after_the_actuator_is_killed(tmp_path, capsys):
    from asammdf import MDF
    from test_rig_soak import START_TIMEOUT_S, Output, alive, children

    mf4, blf = tmp_path / "signals.mf4", tmp_path / "frames.blf"
    cmd = [sys.executable, "-m", "author.cli", "rig", "--virtual", "--duration", str(START_TIMEOUT_S + 60.0),
           "--json", "--log", str(mf4), "--log", str(blf)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out = Output(proc)
        out.wait_for(r"rig state INIT -> RUNNING", START_TIMEOUT_S)
        actuator = int(out.wait_for(r"virtual actuator process (\d+)", 10.0).group(1))
        family = [p for p in children(proc.pid) if "resource_tracker" not in Path(f"/proc/{p}/cmdline").read_text()]
        family += [c for p in family for c in children(p)]  # the loop's raw CAN recorder
        shm = glob.glob(f"/dev/shm/shiftfeel-rig-{proc.pid}-*")
        assert shm, "the rig's shared memory segment is not where it should be"
        t_kill = time.perf_counter()
        os.kill(actuator, signal.SIGKILL)
        stdout = proc.stdout.read()  # to the end of file: the CLI has exited (or closed its stdout to exit)
        code = proc.wait(30.0)
        exit_s = time.perf_counter() - t_kill
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10.0)
    summary = json.loads(stdout)
    assert code == 3, (code, "".join(out.lines[-20:]))
    assert summary["state"] == "FAULT" and summary["fault"] == "the virtual actuator process died (killed by SIGKILL)"
    assert not [p for p in family if alive(p)], "rig processes outlived the CLI"
    assert not [p for p in shm if Path(p).exists()], "the shared memory outlived the rig"
    with MDF(mf4) as mdf:  # finalised at the stop: every tick recorded, in order
        ticks = mdf.get("tick").samples
    assert len(ticks) > 500 and np.all(np.diff(ticks) >= 1)
    with can.BLFReader(str(blf)) as reader:
        assert sum(1 for _ in reader) > 500
    with capsys.disabled():
        print(f"\nactuator killed: the CLI exited {exit_s:.2f} s later (code {code}, {len(ticks)} ticks recorded)")
    assert exit_s < CLI_EXIT_BOUND_S * LOADED_MARGIN, f"the CLI exited {exit_s:.2f} s after the kill"
