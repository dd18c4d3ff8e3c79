"""The scripted driver hand of the virtual actuator: it shifts the knob through a gear sequence.

The hand is a point that moves along the gate path at a set speed and pulls the knob through a spring-damper
whose force is limited, like the "robot driver" of shift-quality rigs (a velocity-profile actuator pushing the
knob through a spring) or a person who pushes no harder than a given force. When the hand point has arrived
and the knob is held up short of it (a synchronizer blocking, a lane spring), the hand pushes harder: its
anchor moves on towards the target so that its force rises at `push_rate_N_per_s`, up to the force limit,
and is kept while that axis holds (the select force while shifting in a plane). A synchronizer that resists
more than the limit stalls the hand until it releases.

Each step of a sequence such as `N-1-2-3-4-5-4-3` runs the path of a manual shift: the shift axis to neutral
(x = 0), the select axis to the target gear's plane, the shift axis to the gear. A gear counts as reached when
the knob stays within `tolerance_m` of its position for `dwell_s`; then the next step starts. A waypoint
also counts as reached when the knob rests (slower than `REST_SPEED_M_S`) for `dwell_s` past
`reach_fraction` of the way to it: the gate of the profile being felt is not the hand's (another shift
travel or plane pitch), and the knob sits against that gate's end stop or plane, as a shift robot's
"in gear" detection has it. A synchronizer blocks well before that fraction, so it still stalls the hand.

The gate comes in as data: a mapping gear name -> (x_m, y_m) knob position; a gear's plane is its y, and the
neutral of that plane is (0, y). `gate_positions` builds it from a profile's gate section.
"""

from __future__ import annotations

import math
import random
from collections.abc import Mapping
from dataclasses import dataclass

from physics import GATE_LAYOUTS, GATE_PARAMS, LAYOUT_NAMES
from physics.errors import DriverError
from profiles import GEAR_NAMES

Gate = Mapping[str, tuple[float, float]]
REST_SPEED_M_S = 0.005


def gate_positions(gate_values: Mapping[str, object] | None = None) -> dict[str, tuple[float, float]]:
    """Knob position (x_m, y_m) of every gear and of N, from gate parameter values (defaults where absent).

    `gate_values` maps the dotted names of `physics.gate_params.GATE_PARAMS` (a profile's gate section) to
    values. Planes sit `gate.plane_pitch` apart with the home plane at y = 0; a plane's first gear is at
    x = -`gate.shift_travel`, its second at +`gate.shift_travel`; N is the neutral of the home plane, (0, 0).
    """
    values = {**GATE_PARAMS.defaults(), **(gate_values or {})}
    layout = GATE_LAYOUTS[LAYOUT_NAMES[int(float(values["gate.layout"]))]]
    pitch = float(values["gate.plane_pitch"])
    travel = float(values["gate.shift_travel"])
    home = int(float(values["gate.home_plane"]))
    positions = {"N": (0.0, 0.0)}
    for plane, gears in enumerate(layout):
        y = (plane - home) * pitch
        for gear, x in zip(gears, (-travel, travel), strict=True):
            if gear:
                positions[gear] = (x, y)
    return positions


def parse_sequence(text: str, gate: Gate | None = None) -> tuple[str, ...]:
    """`"N-1-2"` -> `("N", "1", "2")`. Gears are N 1 2 3 4 5 6 R (r accepted); with `gate`, each must be in it.

    Raises `DriverError` naming the bad token.
    """
    gears = " ".join(GEAR_NAMES)
    tokens = text.split("-") if isinstance(text, str) and text.strip() else []
    if not tokens:
        raise DriverError(f"driver sequence {text!r} is empty; give gears joined by '-', like N-1-2 (gears {gears})")
    steps: list[str] = []
    for number, token in enumerate(tokens, start=1):
        gear = token.strip().upper()
        if gear not in GEAR_NAMES:
            raise DriverError(f"driver sequence {text!r}: token {number} {token!r} is not a gear (gears {gears})")
        if gate is not None and gear != "N" and gear not in gate:
            raise DriverError(
                f"driver sequence {text!r}: token {number} {token!r}: the gate has no gear {gear} "
                f"(it has {' '.join(g for g in GEAR_NAMES if g in gate or g == 'N')})"
            )
        if steps and steps[-1] == gear:
            raise DriverError(f"driver sequence {text!r}: token {number} {token!r} repeats the gear before it")
        steps.append(gear)
    return tuple(steps)


@dataclass(frozen=True)
class DriverParams:
    """How the hand pushes.

    - `force_limit_N`: most force the hand applies (`--driver-force`); a light shift is 20-40 N, a hard one
      80-150 N. Below the synchronizer's blocking force the shift stalls.
    - `stiffness_N_per_m`, `damping_Ns_per_m`: the spring-damper between hand and knob. Stiffer follows the
      path more closely; 2000-5000 N/m and 20-60 N s/m are arm-like.
    - `speed_m_s`: speed of the hand along the path (0.2 slow, 0.4 brisk, 1.0 racing shift).
    - `push_rate_N_per_s`: how fast the hand raises its force while the knob is held up (100 hesitant,
      300 determined, 1000 a snap).
    - `dwell_s`: time the knob must stay within `tolerance_m` of a gear before the next step.
    - `reach_fraction`: past this fraction of the way to a waypoint, a knob at rest for `dwell_s` has
      reached it (0.8: beyond any blocking position; 1 or more: only `tolerance_m` counts).
    - `human`: per step, vary the force limit (0.6-1.5 x), speed (0.5-1.6 x), push rate and dwell
      (0.6-1.6 x) and a start delay (0-0.15 s), and overshoot the select motion by up to 3 mm, drawn from
      a `random.Random(seed)`; the same seed gives the same hand.
    """

    force_limit_N: float = 60.0
    stiffness_N_per_m: float = 3000.0
    damping_Ns_per_m: float = 40.0
    speed_m_s: float = 0.4
    push_rate_N_per_s: float = 300.0
    dwell_s: float = 0.3
    tolerance_m: float = 0.002
    reach_fraction: float = 0.8
    human: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("force_limit_N", "stiffness_N_per_m", "speed_m_s", "push_rate_N_per_s", "tolerance_m"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise DriverError(f"driver {name}: {value} must be a positive number")
        for name in ("damping_Ns_per_m", "dwell_s", "reach_fraction"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise DriverError(f"driver {name}: {value} must be a number >= 0")


class DriverHand:
    """The hand for one gear sequence. Call `force()` at a fixed rate (the actuator: every 1 ms).

    Progress: `steps_done` (steps finished, N included), `shifts_completed` (gears other than N reached),
    `target` (gear of the current step, None when finished), `finished`.
    """

    def __init__(self, gate: Gate, sequence: tuple[str, ...] | str, params: DriverParams = DriverParams()):
        self._gate = {**gate, "N": tuple(gate.get("N", (0.0, 0.0)))}
        self.sequence = parse_sequence(sequence, gate) if isinstance(sequence, str) else tuple(sequence)
        for gear in self.sequence:
            if gear not in self._gate:
                raise DriverError(f"driver sequence: the gate has no gear {gear}")
        self.params = params
        self._rng = random.Random(params.seed)
        self.steps_done = 0
        self.shifts_completed = 0
        self._time: float | None = None
        self._hand = (0.0, 0.0)
        self._hand_velocity = (0.0, 0.0)
        self._push = [0.0, 0.0]  # anchor offset beyond the hand point while the knob is held up, m
        self._saturated = False
        self._waypoints: list[tuple[float, float]] = []
        self._segment_start = (0.0, 0.0)
        self._start_at = 0.0
        self._in_tolerance_since: float | None = None
        self._force_limit = params.force_limit_N
        self._speed = params.speed_m_s
        self._push_rate = params.push_rate_N_per_s
        self._dwell = params.dwell_s

    @property
    def target(self) -> str | None:
        return self.sequence[self.steps_done] if self.steps_done < len(self.sequence) else None

    @property
    def finished(self) -> bool:
        return self.steps_done >= len(self.sequence)

    def _begin_step(self, now: float) -> None:
        gear = self.sequence[self.steps_done]
        x_gear, y_gear = self._gate[gear]
        _, y_hand = self._hand
        p = self.params
        delay = 0.0
        waypoints = [(0.0, y_hand)]
        if p.human:
            rng = self._rng
            self._force_limit = p.force_limit_N * min(max(rng.gauss(1.0, 0.15), 0.6), 1.5)
            self._speed = p.speed_m_s * min(max(rng.gauss(1.0, 0.2), 0.5), 1.6)
            self._push_rate = p.push_rate_N_per_s * rng.uniform(0.6, 1.6)
            self._dwell = p.dwell_s * rng.uniform(0.6, 1.6)
            delay = rng.uniform(0.0, 0.15)
            travel = y_gear - y_hand
            if abs(travel) > p.tolerance_m:
                waypoints.append((0.0, y_gear + math.copysign(rng.uniform(0.0, 0.003), travel)))
        waypoints += [(0.0, y_gear), (x_gear, y_gear)]
        self._waypoints = []
        self._next_waypoints(waypoints)
        self._start_at = now + delay
        self._in_tolerance_since = None

    def force(
        self, time_s: float, position_m: tuple[float, float], velocity_m_s: tuple[float, float]
    ) -> tuple[float, float]:
        """Hand force on the knob (shift, select), N, at `time_s` for the knob's state; advances the script."""
        x, y = position_m
        if self._time is None:
            self._time = time_s
            self._hand = (x, y)
            if not self.finished:
                self._begin_step(time_s)
        dt = max(time_s - self._time, 0.0)
        self._time = time_s
        if not self.finished and time_s >= self._start_at:
            self._advance(time_s, dt, x, y, math.hypot(*velocity_m_s))
        p = self.params
        hx, hy = self._hand
        hvx, hvy = self._hand_velocity
        fx = p.stiffness_N_per_m * (hx + self._push[0] - x) + p.damping_Ns_per_m * (hvx - velocity_m_s[0])
        fy = p.stiffness_N_per_m * (hy + self._push[1] - y) + p.damping_Ns_per_m * (hvy - velocity_m_s[1])
        norm = math.hypot(fx, fy)
        self._saturated = norm >= self._force_limit
        if self._saturated:
            scale = self._force_limit / norm
            fx, fy = fx * scale, fy * scale
        return fx, fy

    def _next_waypoints(self, waypoints: list[tuple[float, float]]) -> None:
        """Replace the waypoints; the push of an axis whose target coordinate changes starts again from 0."""
        old = self._waypoints[0] if self._waypoints else self._hand
        new = waypoints[0]
        for axis in (0, 1):
            if abs(new[axis] - old[axis]) > 1e-12:
                self._push[axis] = 0.0
        self._waypoints = waypoints
        self._segment_start = old

    def _progress(self, x: float, y: float) -> float:
        """Fraction of the way from the segment's start to the current waypoint the knob has come (inf: none)."""
        (sx, sy), (wx, wy) = self._segment_start, self._waypoints[0]
        length2 = (wx - sx) ** 2 + (wy - sy) ** 2
        return ((x - sx) * (wx - sx) + (y - sy) * (wy - sy)) / length2 if length2 > 1e-12 else math.inf

    def _advance(self, now: float, dt: float, x: float, y: float, speed: float) -> None:
        wx, wy = self._waypoints[0]
        hx, hy = self._hand
        dx, dy = wx - hx, wy - hy
        distance = math.hypot(dx, dy)
        step = self._speed * dt
        if distance <= step:
            self._hand = (wx, wy)
            self._hand_velocity = (0.0, 0.0)
        else:
            ux, uy = dx / distance, dy / distance
            self._hand = (hx + ux * step, hy + uy * step)
            self._hand_velocity = (ux * self._speed, uy * self._speed)
            return
        tolerance = self.params.tolerance_m
        ex, ey = wx - x, wy - y
        error = math.hypot(ex, ey)
        at_rest_there = speed < REST_SPEED_M_S and self._progress(x, y) >= self.params.reach_fraction
        if error > tolerance and not at_rest_there:
            self._in_tolerance_since = None
            if not self._saturated:  # held up: push harder, along the remaining error
                step = self._push_rate / self.params.stiffness_N_per_m * dt / error
                self._push[0] += ex * step
                self._push[1] += ey * step
            return
        last = len(self._waypoints) == 1
        if last or error > tolerance:  # a gear, or a rest short of (or past) a waypoint: dwell there
            if self._in_tolerance_since is None:
                self._in_tolerance_since = now
            if now - self._in_tolerance_since < self._dwell:
                return
            self._in_tolerance_since = None
        if not last:
            self._next_waypoints(self._waypoints[1:])
            return
        if self.sequence[self.steps_done] != "N":
            self.shifts_completed += 1
        self.steps_done += 1
        if not self.finished:
            self._begin_step(now)
