"""The rig's safety layer: pure functions and small classes between the renderer and the drive.

A command row is `(force_N, stiffness_N_per_m, damping_Ns_per_m, ref_position_m, ref_velocity_m_s)` per axis
(shape (2, 5), rows shift and select); the drive applies the affine *law*
`F(x, v) = force_N - stiffness (x - ref_position) - damping (v - ref_velocity)` between ticks.

Every tick the safety layer

1. **re-references** each law at the measured lever state (`rereference`): the same affine law, written as
   the force *at the measured state* plus stiffness and damping about it. "The commanded force" is that
   force; stiffness and damping no longer add force at the measured state, only a slope around it;
2. **crossfades** the old and the new renderer's laws after a profile or parameter change (force,
   stiffness and damping blended, which is the pointwise blend of the two affine laws), with a
   weight that rises linearly from 0 to 1 over the crossfade time (default 0.2 s: long enough that a held
   lever never feels a step, short enough to feel immediate when A/B switching);
3. **scales** force, stiffness and damping by the output scale (ramp in, ramp down, fault ramp; `Ramp`);
4. **clamps** force to +-max force and stiffness and damping to [0, max] per axis, with the limits of the
   rig's configuration, lowered by the profile's own limits but never raised by them (`effective_limits`):
   negative stiffness from the model is not handed to the drive;
5. **slew-limits** the force: the new force at the measured state may differ from the previous command's
   law evaluated at the same state by at most `slew_N_per_s * dt`. This limits steps of the command, not the
   force that builds up along the impedance law as the lever moves (the drive renders that between ticks).
   When a new profile lowers the force limit, the limit itself comes down at the slew rate, so the force
   never steps; the rig's own limit is never exceeded. Precisely, per axis and tick k:
   `|F[k]| <= L[k] <= rig limit` and `|F[k] - clip(law[k-1](state[k]), +-L[k-1])| <= slew_N_per_s * dt`.

The watchdog (`FeedbackWatchdog`) and the finite check in `OutputStage.render` decide FAULT; in FAULT the
loop holds the last good law and ramps its scale to zero over the fault ramp time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from runtime.interfaces import AXES

AXIS_COUNT = len(AXES)
FORCE, STIFFNESS, DAMPING, REF_POSITION, REF_VELOCITY = range(5)


@dataclass(frozen=True)
class AxisLimits:
    """Limits of one axis: `max_force_N` (N), `max_stiffness_N_per_m` (N/m), `max_damping_Ns_per_m` (N s/m),
    `slew_N_per_s` (N/s, largest rate of change of the commanded force)."""

    max_force_N: float
    max_stiffness_N_per_m: float
    max_damping_Ns_per_m: float
    slew_N_per_s: float


def effective_limits(
    rig: tuple[AxisLimits, AxisLimits], profile_max_force_N: float, profile_max_stiffness_N_per_m: float
) -> tuple[AxisLimits, AxisLimits]:
    """The rig's limits lowered (never raised) by a profile's `limits.max_force` and `limits.max_stiffness`.

    A non-finite or negative profile limit counts as 0 (nothing rendered).
    """
    pf = profile_max_force_N if math.isfinite(profile_max_force_N) and profile_max_force_N > 0 else 0.0
    pk = (
        profile_max_stiffness_N_per_m
        if math.isfinite(profile_max_stiffness_N_per_m) and profile_max_stiffness_N_per_m > 0
        else 0.0
    )
    return tuple(
        AxisLimits(
            max_force_N=min(a.max_force_N, pf),
            max_stiffness_N_per_m=min(a.max_stiffness_N_per_m, pk),
            max_damping_Ns_per_m=a.max_damping_Ns_per_m,
            slew_N_per_s=a.slew_N_per_s,
        )
        for a in rig
    )  # type: ignore[return-value]


class SafetyLayer:
    """Scale, clamp and slew-limit a law referenced at the measured state; keeps the previous command.

    **Arguments:**

    - `rig_limits`: (shift, select) limits of the rig's configuration.
    """

    def __init__(self, rig_limits: tuple[AxisLimits, AxisLimits]):
        self.rig_limits = rig_limits
        self.limits = rig_limits
        self.command = np.zeros((AXIS_COUNT, 5))
        self._rows = self.command.tolist()
        self._fmax = [lim.max_force_N for lim in rig_limits]
        self._set_scalars()

    def _set_scalars(self) -> None:
        self._fmax_target = [lim.max_force_N for lim in self.limits]
        self._kmax = [lim.max_stiffness_N_per_m for lim in self.limits]
        self._bmax = [lim.max_damping_Ns_per_m for lim in self.limits]
        self._slew = [lim.slew_N_per_s for lim in self.limits]

    def set_profile_limits(self, max_force_N: float, max_stiffness_N_per_m: float) -> None:
        """Lower the rig's limits by a profile's (never above the rig's)."""
        self.limits = effective_limits(self.rig_limits, max_force_N, max_stiffness_N_per_m)
        self._set_scalars()

    def reset(self, lever: np.ndarray) -> None:
        """Zero command referenced at `lever` (at start and after a fault reset)."""
        lv = [float(v) for v in lever[:4]]
        self._rows = [[0.0, 0.0, 0.0, lv[0], lv[2]], [0.0, 0.0, 0.0, lv[1], lv[3]]]
        self.command[:] = self._rows

    def apply(self, law: np.ndarray, lever: np.ndarray, scale: float, dt_s: float) -> np.ndarray:
        """The safe command (2, 5) for a law (2, 5) at the lever state `[x, y, vx, vy]`; `scale` 0..1; `dt_s`
        since the last command, s. The returned array is this object's `command` (overwritten next tick).
        `law` must be finite: `OutputStage.render` checks it first (a non-finite law is a FAULT)."""
        return self.apply_rows(law.tolist(), lever.tolist(), scale, dt_s)

    def apply_rows(self, law: list[list[float]], lever: list[float], scale: float, dt_s: float) -> np.ndarray:
        """`apply` on plain lists (the loop's path: Python floats are several times faster than numpy
        scalars for ten numbers)."""
        rows = self._rows
        s = min(1.0, max(0.0, scale))
        for a in range(AXIS_COUNT):
            x = lever[a]
            v = lever[2 + a]
            fl, kl, bl, xl, vl = law[a]
            fp, kp, bp, xp, vp = rows[a]
            step = self._slew[a] * dt_s
            fmax_prev = self._fmax[a]
            prev = min(fmax_prev, max(-fmax_prev, fp - kp * (x - xp) - bp * (v - vp)))
            target = self._fmax_target[a]
            fmax = target if target >= fmax_prev else max(target, fmax_prev - step)
            self._fmax[a] = fmax
            f = min(fmax, max(-fmax, (fl - kl * (x - xl) - bl * (v - vl)) * s))
            k = min(self._kmax[a], max(0.0, kl * s))
            b = min(self._bmax[a], max(0.0, bl * s))
            f = min(prev + step, max(prev - step, f))
            rows[a] = [f, k, b, x, v]
        self.command[:] = rows
        return self.command

    def force_limit(self, axis: int) -> float:
        """The force limit in effect, N: the effective limit, or on its way down to it at the slew rate."""
        return self._fmax[axis]

    def max_abs_force(self) -> float:
        return max(abs(self._rows[0][FORCE]), abs(self._rows[1][FORCE]))


class Crossfade:
    """Weight of the new renderer after a change: 0 -> 1 linearly over `duration_s`; 1 when idle."""

    def __init__(self) -> None:
        self.weight = 1.0
        self._rate = 0.0

    @property
    def active(self) -> bool:
        return self.weight < 1.0

    def start(self, duration_s: float) -> None:
        self.weight = 0.0 if duration_s > 0 else 1.0
        self._rate = 1.0 / duration_s if duration_s > 0 else 0.0

    def advance(self, dt_s: float) -> float:
        if self.weight < 1.0:
            self.weight = min(1.0, self.weight + self._rate * dt_s)
        return self.weight


class Ramp:
    """An output scale moving linearly towards a target at `1 / duration_s` per second (full scale in
    `duration_s`): ramp in (0 -> 1), ramp down and the fault ramp (-> 0)."""

    def __init__(self, value: float = 0.0):
        self.value = value
        self.target = value
        self._rate = 0.0

    def to(self, target: float, duration_s: float) -> None:
        self.target = target
        self._rate = 1.0 / duration_s if duration_s > 0 else math.inf

    def advance(self, dt_s: float) -> float:
        step = self._rate * dt_s
        if self.value < self.target:
            self.value = min(self.target, self.value + step)
        elif self.value > self.target:
            self.value = max(self.target, self.value - step)
        return self.value

    @property
    def done(self) -> bool:
        return self.value == self.target


class FeedbackWatchdog:
    """Feedback older than `timeout_s` is stale, counted in time *and* in ticks.

    Stale needs both: the newest valid feedback is more than `timeout_s` old, and at least `min_ticks` ticks
    (`timeout_s` / period) have run without one. A stall of the loop itself (a virtual machine that does not
    run for 50 ms, after which the loop wakes before the actuator's next frame) is one late tick, not a silent
    actuator; an actuator that stops sending is stale after `timeout_s` of ticks, as without the tick count.
    Before the first sample the age is infinite.
    """

    def __init__(self, timeout_s: float, min_ticks: int = 1):
        self.timeout_s = timeout_s
        self.min_ticks = max(1, int(min_ticks))
        self.last_s = -math.inf
        self.ticks_since = 0

    def feed(self, t_s: float) -> None:
        self.last_s = t_s
        self.ticks_since = 0

    def tick(self) -> None:
        """Count one tick of the loop (call once per tick, before `stale`)."""
        self.ticks_since += 1

    def age(self, now_s: float) -> float:
        return now_s - self.last_s

    def stale(self, now_s: float) -> bool:
        return now_s - self.last_s > self.timeout_s and (self.ticks_since >= self.min_ticks or self.last_s == -math.inf)


@dataclass(frozen=True)
class PlausibilityLimits:
    """What feedback the rig believes, per axis (shift, select) where a pair.

    - `travel_m`: largest |position| (m), the rig's configured travel.
    - `max_velocity_m_s`: largest |velocity| (m/s).
    - `step_tolerance_m`: how far a position step between two samples may differ from the step the reported
      velocities give (their mean times the time between the samples), m. It covers the bus timestamps'
      jitter (a frame stamped late by a busy interface or hub: about `max_velocity` times that jitter) and the
      acceleration within a sample period; 5 mm at 3 m/s leaves 1.6 ms of jitter.
    - `step_gap_s`: the step is checked only between samples at most this far apart (s), about one sample
      period: over a longer gap (lost frames, a stall of the drive, the bus or the loop) the velocity changed too
      much to predict the position.
    - `count`, `window_s`: `count` implausible samples within `window_s` seconds are a FAULT; fewer are
      dropped and counted only (a single corrupted sample that passed the CRC does not stop the rig).
    """

    travel_m: tuple[float, float] = (0.1, 0.1)
    max_velocity_m_s: tuple[float, float] = (3.0, 3.0)
    step_tolerance_m: float = 0.005
    step_gap_s: float = 0.0015
    count: int = 5
    window_s: float = 0.1


class FeedbackPlausibility:
    """Checks each feedback sample against `PlausibilityLimits`; implausible samples are dropped by the caller.

    `check(t_s, sample_time_s, position, velocity)` returns "" for a plausible sample, else why not (one line,
    SI values in mm and m/s); `fault_reason(t_s)` is non-empty once `count` implausible samples fell within the
    window ending at `t_s`. `implausible` counts them all. Pure: times are passed in.
    """

    def __init__(self, limits: PlausibilityLimits):
        self.limits = limits
        self.implausible = 0
        self.last_reason = ""
        self._times: list[float] = []  # loop times of the latest implausible samples, at most `count`
        self._prev: tuple[float, float, float, float, float] | None = None  # time, x, y, vx, vy

    def reset(self) -> None:
        """Forget the history (after a fault reset)."""
        self._times.clear()
        self._prev = None
        self.last_reason = ""

    def check(self, t_s: float, sample_time_s: float, position: np.ndarray, velocity: np.ndarray) -> str:
        lim = self.limits
        x, y = float(position[0]), float(position[1])
        vx, vy = float(velocity[0]), float(velocity[1])
        reason = ""
        for name, p, v, travel, vmax in (
            ("shift", x, vx, lim.travel_m[0], lim.max_velocity_m_s[0]),
            ("select", y, vy, lim.travel_m[1], lim.max_velocity_m_s[1]),
        ):
            if not (math.isfinite(p) and abs(p) <= travel):
                reason = f"{name} position {p * 1e3:.1f} mm outside the travel of +-{travel * 1e3:.1f} mm"
                break
            if not (math.isfinite(v) and abs(v) <= vmax):
                reason = f"{name} velocity {v:.3f} m/s beyond the limit of {vmax:g} m/s"
                break
        prev = self._prev
        if not reason and prev is not None:
            dt = sample_time_s - prev[0]
            if 0.0 <= dt <= lim.step_gap_s:
                for name, p0, p1, v0, v1 in (("shift", prev[1], x, prev[3], vx), ("select", prev[2], y, prev[4], vy)):
                    step, predicted = p1 - p0, 0.5 * (v0 + v1) * dt
                    if abs(step - predicted) > lim.step_tolerance_m:
                        reason = (
                            f"{name} position step {step * 1e3:.1f} mm in {dt * 1e3:.1f} ms where the reported "
                            f"velocity gives {predicted * 1e3:.1f} mm"
                        )
                        break
        if not reason:
            self._prev = (sample_time_s, x, y, vx, vy)
            return ""
        self.implausible += 1
        self.last_reason = reason
        self._times.append(t_s)
        if len(self._times) > lim.count:
            del self._times[0]
        return reason

    def fault_reason(self, t_s: float) -> str:
        lim = self.limits
        times = self._times
        if len(times) < lim.count or t_s - times[0] > lim.window_s:
            return ""
        return f"implausible feedback: {len(times)} samples within {lim.window_s * 1e3:.0f} ms ({self.last_reason})"


class OutputStage:
    """The per-tick path from renderer output to drive command: finite check, re-reference, crossfade, output
    scale, clamp and slew (`SafetyLayer`). The loop process owns one; it is pure, so tests drive it alone.

    - `render(new, old, lever, dt_s)`: the command (2, 5) for the active renderer's output `new` (and, during a
      crossfade, the previous renderer's `old`); None when an output is not finite (the caller goes to FAULT
      and calls `hold` from then on).
    - `hold(lever, dt_s)`: the last good law, at the current lever state, scaled by the ramp (FAULT, SETUP).
    - `ramp`: the output scale; the loop sets its targets (`ramp.to(1, ramp_in_s)`, `ramp.to(0, fault_ramp_s)`).
    """

    def __init__(self, rig_limits: tuple[AxisLimits, AxisLimits]):
        self.safety = SafetyLayer(rig_limits)
        self.crossfade = Crossfade()
        self.ramp = Ramp(0.0)
        self.law = np.zeros((AXIS_COUNT, 5))  # last good law (finite), referenced where it was computed
        self._law_rows = self.law.tolist()

    def reset(self, lever: np.ndarray) -> None:
        """Zero law and zero output at `lever`, scale 0 (start and fault reset)."""
        self.safety.reset(lever)
        self._law_rows = [list(r) for r in self.safety._rows]
        self.law[:] = self._law_rows
        self.ramp = Ramp(0.0)
        self.crossfade = Crossfade()

    def render(self, new: np.ndarray, old: np.ndarray | None, lever: np.ndarray, dt_s: float) -> np.ndarray | None:
        rows = new.tolist()
        if not (math.isfinite(sum(rows[0])) and math.isfinite(sum(rows[1]))):
            return None
        lv = lever.tolist()
        law = [rereference(rows[0], lv[0], lv[2]), rereference(rows[1], lv[1], lv[3])]
        if old is not None:
            orows = old.tolist()
            if not (math.isfinite(sum(orows[0])) and math.isfinite(sum(orows[1]))):
                return None
        if old is not None and self.crossfade.active:
            w = self.crossfade.advance(dt_s)
            for a in range(AXIS_COUNT):
                o = rereference(orows[a], lv[a], lv[2 + a])
                n = law[a]
                law[a] = [
                    (1.0 - w) * o[0] + w * n[0],
                    (1.0 - w) * o[1] + w * n[1],
                    (1.0 - w) * o[2] + w * n[2],
                    n[3],
                    n[4],
                ]
        self._law_rows = law
        self.law[:] = law
        return self.safety.apply_rows(law, lv, self.ramp.advance(dt_s), dt_s)

    def hold(self, lever: np.ndarray, dt_s: float) -> np.ndarray:
        return self.safety.apply_rows(self._law_rows, lever.tolist(), self.ramp.advance(dt_s), dt_s)


def rereference(row: list[float], x: float, v: float) -> list[float]:
    """One axis's law `row` (force, stiffness, damping, ref position, ref velocity) written about the lever
    state (x, v): the same affine law, its force now the force at (x, v)."""
    f, k, b, xr, vr = row
    return [f - k * (x - xr) - b * (v - vr), k, b, x, v]
