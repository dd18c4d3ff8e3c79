"""The safety layer: the rig's limits always hold, the force never steps faster than the slew limit (also
across a profile change and its crossfade), non-finite model output is caught, the fault ramp reaches zero."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from runtime.safety import (
    FORCE,
    STIFFNESS,
    AxisLimits,
    Crossfade,
    FeedbackPlausibility,
    FeedbackWatchdog,
    OutputStage,
    PlausibilityLimits,
    Ramp,
    SafetyLayer,
    effective_limits,
    rereference,
)


def force_at(command: np.ndarray, axis: int, x: float, v: float) -> float:
    """Force of one axis's law at a lever state, N."""
    f, k, b, xr, vr = command[axis]
    return float(f - k * (x - xr) - b * (v - vr))


RIG = (AxisLimits(200.0, 6.0e4, 150.0, 2.0e4), AxisLimits(120.0, 3.0e4, 100.0, 1.0e4))
PERIOD = 1e-3

finite = st.floats(allow_nan=False, allow_infinity=False)
lever_st = st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(-3.0, 3.0), st.floats(-3.0, 3.0)).map(
    lambda t: np.array(t)
)
row_st = st.tuples(
    st.floats(-2000.0, 2000.0),
    st.floats(-1e5, 1e6),
    st.floats(-100.0, 1000.0),
    st.floats(-0.1, 0.1),
    st.floats(-3.0, 3.0),
)
command_st = st.tuples(row_st, row_st).map(lambda t: np.array(t, dtype=np.float64))
step_st = st.fixed_dictionaries(
    {
        "lever": lever_st,
        "new": command_st,
        "old": command_st,
        "elapsed": st.integers(1, 5),
        "change": st.one_of(st.none(), st.tuples(st.floats(0.0, 1000.0), st.floats(0.0, 5e5), st.floats(0.05, 0.3))),
        "ramp": st.one_of(st.none(), st.sampled_from([(1.0, 0.5), (0.0, 0.1), (1.0, 0.0), (0.0, 0.0)])),
    }
)


@settings(max_examples=300, deadline=None)
@given(st.lists(step_st, min_size=2, max_size=60), st.floats(0.0, 1.0))
def test_limits_and_slew_hold_under_random_levers_outputs_and_profile_changes(steps, initial_scale):
    stage = OutputStage(RIG)
    stage.reset(steps[0]["lever"])
    stage.ramp.value = initial_scale
    stage.ramp.to(1.0, 0.2)
    profile_k = [RIG[0].max_stiffness_N_per_m, RIG[1].max_stiffness_N_per_m]
    fading = False
    for step in steps:
        lever, dt = step["lever"], step["elapsed"] * PERIOD
        if step["change"] is not None:
            max_force, max_stiffness, fade = step["change"]
            stage.safety.set_profile_limits(max_force, max_stiffness)
            profile_k = [min(lim.max_stiffness_N_per_m, max_stiffness) for lim in RIG]
            stage.crossfade.start(fade)
            fading = True
        if step["ramp"] is not None:
            stage.ramp.to(*step["ramp"])
        prev = stage.safety.command.copy()
        limit_before = [stage.safety.force_limit(a) for a in range(2)]
        cmd = stage.render(step["new"], step["old"] if fading else None, lever, dt)
        assert cmd is not None
        fading = stage.crossfade.active
        for a in range(2):
            f, k, b = cmd[a, 0], cmd[a, 1], cmd[a, 2]
            limit = stage.safety.force_limit(a)
            assert abs(f) <= limit + 1e-9 <= RIG[a].max_force_N + 1e-9, "force over the limit"
            assert 0.0 <= k <= profile_k[a] + 1e-9 and k <= RIG[a].max_stiffness_N_per_m
            assert 0.0 <= b <= RIG[a].max_damping_Ns_per_m
            assert cmd[a, 3] == lever[a] and cmd[a, 4] == lever[2 + a], "law referenced at the measured state"
            before = min(limit_before[a], max(-limit_before[a], force_at(prev, a, lever[a], lever[2 + a])))
            assert abs(f - before) <= RIG[a].slew_N_per_s * dt * (1 + 1e-9) + 1e-9, "force stepped faster than slew"


def test_rig_limits_win_over_a_profile():
    lim = effective_limits(RIG, 1000.0, 5e5)
    assert lim == RIG
    lim = effective_limits(RIG, 50.0, 1e4)
    assert [x.max_force_N for x in lim] == [50.0, 50.0]
    assert [x.max_stiffness_N_per_m for x in lim] == [1e4, 1e4]
    assert [x.slew_N_per_s for x in lim] == [2e4, 1e4]
    assert effective_limits(RIG, math.nan, -1.0)[0].max_force_N == 0.0


def test_lowered_limit_comes_down_at_the_slew_rate():
    layer = SafetyLayer(RIG)
    lever = np.zeros(4)
    law = np.zeros((2, 5))
    law[:, FORCE] = 500.0
    for _ in range(20):  # ramp up to the rig's limit
        layer.apply(law, lever, 1.0, PERIOD)
    assert layer.command[0, FORCE] == pytest.approx(200.0)
    layer.set_profile_limits(100.0, 6e4)
    forces = [layer.apply(law, lever, 1.0, PERIOD)[0, FORCE] for _ in range(10)]
    assert forces[0] == pytest.approx(180.0)  # 20 N per ms, not a step to 100 N
    assert forces[-1] == pytest.approx(100.0)


def test_crossfade_is_gradual_at_a_held_lever():
    stage = OutputStage((AxisLimits(300.0, 1e5, 200.0, 1e9),) * 2)
    lever = np.array([0.01, 0.0, 0.0, 0.0])
    stage.reset(lever)
    stage.ramp.to(1.0, 0.0)
    old = np.zeros((2, 5))
    old[:, FORCE] = 20.0
    new = np.zeros((2, 5))
    new[:, FORCE] = 80.0
    new[:, STIFFNESS] = 1000.0
    new[:, 3] = 0.02  # the new law's reference is elsewhere: 80 - 1000 * (0.01 - 0.02) = 90 N at the lever
    assert stage.render(old, None, lever, PERIOD)[0, FORCE] == pytest.approx(20.0)
    stage.crossfade.start(0.2)
    forces = [stage.render(new, old, lever, PERIOD)[0, FORCE] for _ in range(200)]
    assert np.all(np.diff(forces) > 0)
    assert np.max(np.diff(forces)) <= (90.0 - 20.0) * PERIOD / 0.2 + 1e-9
    assert forces[-1] == pytest.approx(90.0)
    assert not stage.crossfade.active


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_output_is_refused_and_the_fault_ramp_reaches_zero(bad):
    stage = OutputStage(RIG)
    lever = np.array([0.02, 0.0, 0.1, 0.0])
    stage.reset(lever)
    stage.ramp.to(1.0, 0.0)
    good = np.zeros((2, 5))
    good[:, FORCE] = 150.0
    good[:, STIFFNESS] = 2e4
    good[:, 3] = lever[:2]
    for _ in range(20):
        stage.render(good, None, lever, PERIOD)
    assert stage.safety.command[0, FORCE] == pytest.approx(150.0)
    broken = good.copy()
    broken[1, 2] = bad
    assert stage.render(broken, None, lever, PERIOD) is None
    assert stage.render(good, broken, lever, PERIOD) is None
    assert np.all(np.isfinite(stage.law))
    fault_ramp_s = 0.1
    stage.ramp.to(0.0, fault_ramp_s)
    forces = [abs(stage.hold(lever, PERIOD)[0, FORCE]) for _ in range(int(fault_ramp_s / PERIOD) + 1)]
    assert np.all(np.diff(forces) <= 0)
    assert forces[-1] == 0.0
    assert stage.safety.command[0, STIFFNESS] == 0.0


def test_rereference_keeps_the_law():
    cmd = np.array([[10.0, 2000.0, 5.0, 0.01, 0.1], [-3.0, 0.0, 1.0, 0.0, 0.0]])
    lever = np.array([0.03, -0.01, 0.2, 0.05])
    out = np.array([rereference(cmd[a].tolist(), lever[a], lever[2 + a]) for a in range(2)])
    for a in range(2):
        for x, v in ((0.0, 0.0), (0.05, -0.3), (lever[a], lever[2 + a])):
            assert force_at(out, a, x, v) == pytest.approx(force_at(cmd, a, x, v))
        assert out[a, 0] == pytest.approx(force_at(cmd, a, lever[a], lever[2 + a]))
        assert (out[a, 3], out[a, 4]) == (lever[a], lever[2 + a])


def test_ramp_crossfade_and_watchdog():
    r = Ramp(0.0)
    r.to(1.0, 0.5)
    assert [round(r.advance(0.1), 6) for _ in range(6)] == [0.2, 0.4, 0.6, 0.8, 1.0, 1.0]
    assert r.done
    r.to(0.0, 0.0)
    assert r.advance(1e-3) == 0.0
    c = Crossfade()
    assert not c.active and c.advance(1.0) == 1.0
    c.start(0.2)
    assert c.active and c.advance(0.1) == pytest.approx(0.5)
    w = FeedbackWatchdog(0.02, min_ticks=20)
    assert w.stale(0.0)  # no feedback yet
    w.feed(1.0)
    for _ in range(19):
        w.tick()
    assert not w.stale(1.019) and not w.stale(1.021)  # 21 ms but only 19 ticks: the loop itself stalled
    w.tick()
    assert w.stale(1.021) and not w.stale(1.019)
    assert w.age(1.01) == pytest.approx(0.01)
    w.feed(1.03)
    assert w.ticks_since == 0 and not w.stale(1.2)


# --- feedback plausibility ------------------------------------------------------------------------------------

PLAUSIBLE = PlausibilityLimits(
    travel_m=(0.1, 0.1), max_velocity_m_s=(3.0, 3.0), step_tolerance_m=0.005, step_gap_s=0.005, count=5, window_s=0.1
)


def _sample(check: FeedbackPlausibility, t: float, x: float, vx: float, y: float = 0.0, vy: float = 0.0) -> str:
    return check.check(t, t, np.array([x, y]), np.array([vx, vy]))


def test_plausible_motion_passes_at_any_speed_up_to_the_limit():
    check = FeedbackPlausibility(PLAUSIBLE)
    x, v, t = -0.09, 0.0, 0.0
    for _ in range(300):  # accelerate at 50 m/s^2 up to 2.9 m/s, 1 ms samples
        t += 1e-3
        v_new = min(v + 0.05, 2.9)
        x += 0.5 * (v + v_new) * 1e-3
        v = v_new
        if x > 0.095:
            break
        assert _sample(check, t, x, v) == ""
    assert check.implausible == 0 and check.fault_reason(t) == ""


@pytest.mark.parametrize(
    ("x", "vx", "why"),
    [(0.131, 0.0, "outside the travel"), (-0.131, 0.0, "outside the travel"), (0.0, 3.2767, "beyond the limit"),
     (math.nan, 0.0, "outside the travel"), (0.0, -math.inf, "beyond the limit"), (0.02, 0.0, "position step")],
)  # fmt: skip
def test_implausible_samples_are_named_and_counted_then_fault_in_the_window(x, vx, why):
    check = FeedbackPlausibility(PLAUSIBLE)
    assert _sample(check, 0.0, 0.0, 0.0) == ""
    for i in range(1, 5):
        assert why in _sample(check, i * 1e-3, x, vx)
        assert check.fault_reason(i * 1e-3) == "", "fewer than `count` implausible samples are dropped only"
    assert why in _sample(check, 5e-3, x, vx)
    reason = check.fault_reason(5e-3)
    assert reason.startswith("implausible feedback: 5 samples within 100 ms") and why in reason
    assert check.implausible == 5


def test_implausible_samples_spread_wider_than_the_window_never_fault():
    check = FeedbackPlausibility(PLAUSIBLE)
    for i in range(50):
        t = i * 0.03  # one bad sample every 30 ms: at most 4 in any 100 ms
        assert _sample(check, t, 0.0, 0.0) == ""
        assert _sample(check, t + 1e-3, 0.2, 0.0) != ""
        assert check.fault_reason(t + 1e-3) == ""
    assert check.implausible == 50


def test_alternating_full_scale_feedback_of_the_attack_is_implausible():
    # +-131 mm and +-3.3 m/s alternating every millisecond (the protocol's largest values): every sample
    check = FeedbackPlausibility(PLAUSIBLE)
    reasons = [_sample(check, i * 1e-3, 0.131 * (-1) ** i, 3.2767 * (-1) ** i, -0.131 * (-1) ** i) for i in range(5)]
    assert all(reasons) and check.fault_reason(4e-3)


def test_a_step_after_a_gap_is_not_judged_and_a_reset_forgets():
    check = FeedbackPlausibility(PLAUSIBLE)
    assert _sample(check, 0.0, 0.0, 0.0) == ""
    assert _sample(check, 0.05, 0.03, 0.0) == ""  # 50 ms later: the velocity may have changed meanwhile
    assert _sample(check, 0.051, 0.06, 0.0) != ""
    check.reset()
    assert _sample(check, 0.052, 0.06, 0.0) == "" and check.fault_reason(0.052) == ""
