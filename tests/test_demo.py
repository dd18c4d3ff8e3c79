"""`shiftfeel demo` as a user runs it: real processes (rig, virtual actuator, Zenoh) on loopback, JSON checked.

Acceptance: `shiftfeel demo --seconds 60 --json` shows at least four profiles felt in turn, with the rig's
measured metrics within 10 % of the offline prediction for each, and no fault.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from author.demo_compare import blocking_metrics, drive_force_filter, explanation, max_rel_error, mean_metrics, pair

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
@pytest.mark.timeout(250)
def test_demo_feels_four_profiles_and_matches_the_model():
    # 60 s of presentation after the rig's start-up (10-50 s here)
    proc = subprocess.run([sys.executable, "-m", "author.cli", "demo", "--seconds", "60", "--json"], cwd=ROOT,
                          capture_output=True, text=True, timeout=240)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-2000:]
    summary = json.loads(proc.stdout)
    assert summary["faults"] == 0 and summary["ticks"] > 20_000
    names = [p["name"] for p in summary["profiles"]]
    assert len(set(names)) >= 4, names
    assert all(p["acknowledged"] for p in summary["profiles"]), summary["profiles"]
    print({p["name"]: (p["max_rel_error"], p["unpaired"]) for p in summary["profiles"]})
    assert "peak_sync_force_N" in summary["comparison"]["compared"]
    for p in summary["profiles"]:
        assert p["rig_metrics"]["syncs"] >= 1, p
        # the peak within 10 % too; the message names each metric's error and both sides' values
        why = f"{p['name']}: {p.get('rel_error')} rig {p['rig_metrics']} offline {p.get('offline_metrics')}"
        assert p["max_rel_error"] is not None and p["max_rel_error"] < 0.10, why
    # the stages came as they happened, on stderr under --json
    assert "the rig is RUNNING" in proc.stderr and "acknowledged in" in proc.stderr
    assert summary["startup"]["first_ack_s"] >= summary["startup"]["rig_running_s"] > 0


def test_blocking_metrics_of_a_known_trace():
    t = np.arange(1000) * 1e-3
    phase = np.where((t >= 0.4) & (t < 0.5), 4.0, 2.0)
    x = np.full(1000, -0.03)  # target gear on the negative side: force towards it is negative
    force = np.where(phase == 4.0, -50.0, -5.0)
    (m,) = blocking_metrics(t, x, force, phase)
    assert m["sync_time_s"] == pytest.approx(0.1)
    assert m["sync_impulse_Ns"] == pytest.approx(5.0)
    assert m["mean_sync_force_N"] == pytest.approx(50.0)
    assert m["peak_sync_force_N"] == pytest.approx(50.0)
    # cut off by the end of the trace, or within the settling time after the profile change: left out
    assert blocking_metrics(t[:450], x[:450], force[:450], phase[:450]) == []
    assert blocking_metrics(t[300:], x[300:], force[300:], phase[300:]) == []


def test_relative_error_and_missing_synchronizations():
    a = {"sync_impulse_Ns": 5.0, "sync_time_s": 0.1, "mean_sync_force_N": 50.0, "peak_sync_force_N": 60.0}
    b = {"sync_impulse_Ns": 5.5, "sync_time_s": 0.1, "mean_sync_force_N": 50.0, "peak_sync_force_N": 60.0}
    assert max_rel_error(a, b) == pytest.approx(0.5 / 5.5)
    assert max_rel_error(a, {**b, "sync_impulse_Ns": 5.0, "peak_sync_force_N": 80.0}) == pytest.approx(0.25)
    assert max_rel_error(mean_metrics([]), b) is None


def test_drive_force_filter_is_the_first_order_loop_and_keeps_the_impulse():
    t = np.arange(200) * 1e-3
    tau = 1 / (2 * np.pi * 1000.0) + 0.5e-3
    step = drive_force_filter(np.where(t >= 0.05, 10.0, 0.0), t, 1000.0)
    k = 50 + 3  # the fourth update after the step
    assert step[k] == pytest.approx(10.0 * (1 - np.exp(-4e-3 / tau)))
    spike = np.zeros(200)
    spike[100] = 100.0  # one tick of 100 N: the chamfer impact's sampled spike
    out = drive_force_filter(spike, t, 1000.0)
    assert out.max() < 80.0 and np.sum(out) == pytest.approx(np.sum(spike), rel=1e-6)


def test_the_comparison_says_what_each_side_is_and_what_it_leaves_out():
    e = explanation(1000.0)
    assert "peak_sync_force_N" in e["compared"] and "load cell" in e["rig"] and "shift time" in e["left_out"]
    assert e["drive_filter_tau_s"] == pytest.approx(1 / (2 * np.pi * 1000.0) + 0.5e-3, abs=1e-6)
    assert any("left out" in line for line in e["text"])


def test_short_blocking_touches_are_not_synchronizations_and_pairs_need_overlap():
    t = np.arange(2000) * 1e-3
    phase = np.full(2000, 2.0)
    phase[400:500] = 4.0  # a synchronization of 0.1 s
    phase[900:905] = 4.0  # a 5 ms chamfer touch on the way back to neutral
    phase[1500:1560] = 4.0
    x = np.full(2000, 0.03)
    rig = blocking_metrics(t, x, np.full(2000, 40.0), phase)
    assert [round(e["start_s"], 3) for e in rig] == [0.4, 1.5]
    shifted = np.roll(phase, 30)  # the same synchronizations 30 ms later, and one more
    shifted[1800:1850] = 4.0
    offline = blocking_metrics(t, x, np.full(2000, 40.0), shifted)
    pairs = pair(rig, offline)
    assert [(round(a["start_s"], 3), round(b["start_s"], 3)) for a, b in pairs] == [(0.4, 0.43), (1.5, 1.53)]


def test_too_few_seconds_for_the_profiles_is_a_user_error_before_anything_starts():
    proc = subprocess.run([sys.executable, "-m", "author.cli", "demo", "--seconds", "20"], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [
        "error: --seconds 20: 4 profiles need at least 27 s (3 s each and 15 s for the replay and the rig's stop)"
    ]


def test_the_demo_text_says_what_missed_deadlines_mean_and_relays_the_rig_stages():
    from author.demo_text import rig_lines, rig_stage

    s = {"ticks": 9900, "overruns": 100, "faults": 0, "fault": "", "telemetry_lost": 0,
         "missed_deadline_fraction": 0.01, "startup": {"rig_running_s": 12.0, "first_ack_s": 12.1}}  # fmt: skip
    text = "\n".join(rig_lines(s))
    assert "100 of the 1 ms periods (1.00 %)" in text and "like for like" in text
    assert "dedicated core" in "\n".join(rig_lines({**s, "missed_deadline_fraction": 0.05}))
    assert (
        rig_stage("INFO runtime.supervisor: rig state INIT -> RUNNING: ramped in")
        == "the rig: INIT -> RUNNING: ramped in"
    )
    assert "CAN bus" in rig_stage("INFO rig-loop runtime.can_link: CAN bus open: interface=socketcand")
    assert rig_stage("INFO numexpr.utils: NumExpr defaulting to 2 threads.") is None


def test_a_one_tick_spike_does_not_make_the_compared_peak():
    from author.demo_compare import windowed_peak

    f = np.full(100, 40.0)
    f[10] = 140.0  # the model's sampled impact
    assert windowed_peak(f, 5) == pytest.approx(60.0)
    assert windowed_peak(np.full(3, 7.0), 5) == pytest.approx(7.0)
    t = np.arange(1000) * 1e-3
    phase = np.where((t >= 0.4) & (t < 0.5), 4.0, 2.0)
    force = np.where(phase == 4.0, 50.0, 5.0)
    force[420] = 150.0
    (m,) = blocking_metrics(t, np.full(1000, 0.03), force, phase)
    assert m["peak_sync_force_N"] == pytest.approx(70.0)


def _turn_records(n: int = 2000) -> np.ndarray:
    """A synthetic turn of telemetry: one record per 1 ms, the knob at the target's side, nothing missed."""
    from profiles.wire import empty_telemetry

    rec = empty_telemetry(n)
    rec["seq"] = np.arange(n) + 100
    rec["time_s"] = 50.0 + np.arange(n) * 1e-3
    rec["x_m"] = 0.03
    rec["model_ticks"] = 1
    rec["phase"] = 2
    return rec


def _synchronization(rec: np.ndarray, start: int, n: int = 120) -> np.ndarray:
    """Blocking from record `start` for `n` records: the hand's push rises from 10 to 95 N on both sides; the
    model's side has the knob's impact at the blocker, a spike of three ticks (as replays of the demo show)."""
    rec["phase"][start : start + n] = 4
    push = np.linspace(10.0, 95.0, n)
    rec["load_x_N"][start : start + n] = push
    offline = push.copy()
    offline[1:4] += [90.0, 140.0, 110.0]
    return offline


def test_the_peak_of_both_sides_starts_after_the_knobs_impact_at_the_blocker():
    rec = _turn_records()
    offline = rec["load_x_N"].copy()
    offline[1000:1120] = _synchronization(rec, 1000)
    offline[1000:1004] += 60.0  # a faster arrival: the impact's 5 ms mean is 127 N, above the push's 94 N
    t, x, phase = rec["time_s"], rec["x_m"], rec["phase"].astype(np.float64)
    ((rig,), (off,)) = blocking_metrics(t, x, rec["load_x_N"], phase), blocking_metrics(t, x, offline, phase)
    assert off["peak_sync_force_N"] == pytest.approx(rig["peak_sync_force_N"]) == pytest.approx(93.57, abs=0.01)
    assert off["sync_impulse_Ns"] > rig["sync_impulse_Ns"] + 0.5  # the impulse keeps the whole phase


def test_the_knobs_impact_at_the_blocker_and_a_missed_arrival_do_not_make_the_compared_peak():
    from author.demo_compare import MISSED_AT_ARRIVAL, TELEMETRY_LOST, compare_forces

    rec = _turn_records()
    offline = rec["load_x_N"].copy()
    offline[400:520] = _synchronization(rec, 400)
    offline[1000:1120] = _synchronization(rec, 1000)
    offline[1000:1004] += 60.0  # the loop stalled at this arrival: the knob hit the wall on a stale command
    rec["time_s"][1001:] += 0.05
    rec["model_ticks"][1001] = 4
    # an impact that falls later in its first ticks (where it falls inside a tick moves it)
    offline[1500:1620] = _synchronization(rec, 1500)
    offline[1500:1510] = np.roll(offline[1500:1510], 3)
    got = compare_forces(rec, offline, rec["phase"].astype(np.float64), 1e-3)
    assert got["rig_metrics"]["syncs"] == 2 and got["left_out_syncs"] == {MISSED_AT_ARRIVAL: 1, TELEMETRY_LOST: 0}
    # the peak: the last 5 ms of the push on both sides (the old peak took the 5 ms of the impact, 150 N and more)
    assert got["rel_error"]["peak_sync_force_N"] == pytest.approx(0.0, abs=1e-9)
    assert got["offline_metrics"]["peak_sync_force_N"] == pytest.approx(np.mean(np.linspace(10, 95, 120)[-5:]))
    assert got["max_rel_error"] < 0.10  # the spike's impulse is a few per cent of the synchronization's


def test_synchronizations_after_lost_telemetry_are_left_out_and_counted():
    from author.demo_compare import MISSED_AT_ARRIVAL, TELEMETRY_LOST, compare_forces, rig_synchronizations

    rec = _turn_records()
    offline = rec["load_x_N"].copy()
    offline[400:520] = _synchronization(rec, 400)
    offline[1000:1120] = _synchronization(rec, 1000)
    offline[1000:1120] *= 2.5  # the replay's model state differs after the lost records (its wall holds longer)
    kept = np.ones(len(rec), bool)
    kept[700:900] = False  # 200 records the author's subscriber never received
    rec, offline = rec[kept], offline[kept]
    got = compare_forces(rec, offline, rec["phase"].astype(np.float64), 1e-3)
    assert got["rig_metrics"]["syncs"] == 1 and got["left_out_syncs"] == {MISSED_AT_ARRIVAL: 0, TELEMETRY_LOST: 1}
    assert got["rel_error"]["peak_sync_force_N"] == pytest.approx(0.0, abs=1e-9) and got["max_rel_error"] < 0.10
    # the demo waits for a synchronization the comparison keeps: the rig's records say how many there are
    rec["sleeve_m"] = np.nan  # behavioural records
    assert rig_synchronizations(rec, "behavioural", 1e-3) == 1
    lost_before = compare_forces(rec, offline, rec["phase"].astype(np.float64), 1e-3, lost_before=True)
    assert lost_before["max_rel_error"] is None and lost_before["left_out_syncs"][TELEMETRY_LOST] == 2
