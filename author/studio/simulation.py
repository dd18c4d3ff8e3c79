"""Simulations for the studio: one request in, one result ready to plot out, always off the UI thread.

A request is a profile plus `SimSettings`; `run_simulation` calls the same `physics.simulate` the CLI
uses and returns a `SimResult` whose columns are decimated for the browser (min/max buckets of the knob
force, so peaks survive) and whose knob path, in gate coordinates, animates the 3D lever.

The first run of each compiled shape (model kind, manoeuvre type, step count, phase count) compiles for
seconds; `CompileGate` lets only one thread compile a shape while others wait for it, and `warm_up`
compiles the common shapes in the background when the studio starts.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from physics.errors import UserError
from profiles import Profile

MANEUVERS = ("robot", "force")
"""Manoeuvres the studio offers (the shift robot of docs/references.md [2], and a knob force ramp)."""
MAX_PHASES = 64
"""Most tooth phases of one Monte Carlo run from the UI."""
PLOT_POINTS = 1500
"""Rows kept for the browser out of the 10 000 of a 1 s shift at 0.1 ms."""
PATH_STEP_S = 0.002
"""Time between two knob positions of the 3D replay path, s."""
PLOT_COLUMNS = (
    "time_s",
    "knob_position_m",
    "knob_force_N",
    "gear_speed_rad_s",
    "other_gear_speed_rad_s",
    "countershaft_speed_rad_s",
    "hub_speed_rad_s",
    "slip_speed_rad_s",
)


@dataclass(frozen=True)
class SimSettings:
    """How the studio simulates a shift.

    - `maneuver`: one of `MANEUVERS`.
    - `shift`: `"A-B"`, or None for the profile's own shift.
    - `push_force_N`: knob force of the `force` manoeuvre, N.
    - `duration_s`: simulated time, s.
    - `phases`: initial dog-tooth phases of a Monte Carlo run (0: none); each phase is one more shift.
    """

    maneuver: str = "robot"
    shift: str | None = None
    push_force_N: float = 80.0
    duration_s: float = 1.0
    phases: int = 0

    def check(self) -> SimSettings:
        """Raises `UserError` naming the setting that is out of range."""
        if self.maneuver not in MANEUVERS:
            raise UserError(f"manoeuvre {self.maneuver!r} is not one of {', '.join(MANEUVERS)}")
        if not 1.0 <= self.push_force_N <= 1000.0:
            raise UserError(f"push force {self.push_force_N:g} N is outside [1, 1000] N")
        if not 0.05 <= self.duration_s <= 10.0:
            raise UserError(f"duration {self.duration_s:g} s is outside [0.05, 10] s")
        if not 0 <= self.phases <= MAX_PHASES:
            raise UserError(f"tooth phases {self.phases} is outside [0, {MAX_PHASES}]")
        return self


@dataclass(frozen=True)
class SimResult:
    """A simulated shift, ready for the browser.

    - `columns`: `PLOT_COLUMNS` (those the kind has), (n,) each, n <= 2 * PLOT_POINTS, SI.
    - `metrics`: `physics.metrics.METRIC_KEYS` of the run (the mean over tooth phases when `phases` ran).
    - `phase_metrics`: metric -> (phases,) values of the Monte Carlo run, or None.
    - `path_xy`: (m, 2) knob position (shift x, select y) in m on the gate, one row per `PATH_STEP_S`.
    - `seconds`: wall time of the run (compilation included when it compiled).
    """

    settings: SimSettings
    shift: str
    columns: dict[str, np.ndarray]
    metrics: dict[str, float]
    phase_metrics: dict[str, np.ndarray] | None
    path_xy: np.ndarray
    seconds: float
    compiled: bool = False


class CompileGate:
    """Lets one thread at a time make the first run of a compiled shape; later runs pass straight through."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._locks: dict[tuple, threading.Lock] = {}
        self._done: set[tuple] = set()

    def is_warm(self, key: tuple) -> bool:
        with self._lock:
            return key in self._done

    @contextmanager
    def first_run(self, key: tuple) -> Iterator[bool]:
        """Context for a run of shape `key`; yields True when this run is the one that compiles."""
        with self._lock:
            lock = None if key in self._done else self._locks.setdefault(key, threading.Lock())
        if lock is None:
            yield False
            return
        with lock:
            with self._lock:
                warm = key in self._done
            yield not warm
            with self._lock:
                self._done.add(key)


def shape_key(profile: Profile, settings: SimSettings) -> tuple:
    """What decides whether a run compiles: kind, manoeuvre, step count, phase count."""
    n_steps = int(round(settings.duration_s / float(profile.limits["limits.model_step"])))
    return (profile.kind, settings.maneuver, n_steps, settings.phases)


def run_simulation(profile: Profile, settings: SimSettings, gate: CompileGate) -> SimResult:
    """Simulate one shift of `profile` (and its tooth-phase Monte Carlo when `settings.phases`)."""
    from physics.phases import phase_grid, simulate_phases
    from physics.simulate import default_maneuver, sim_input, simulate

    settings.check()
    t0 = time.perf_counter()
    sim = sim_input(profile, settings.shift)
    maneuver = default_maneuver(sim, settings.maneuver, settings.push_force_N)
    with gate.first_run(shape_key(profile, settings)) as compiling:
        trace = simulate(sim, maneuver, settings.duration_s, record=True)
        per_phase = None
        if settings.phases:
            per_phase = simulate_phases(sim, maneuver, phase_grid(settings.phases), settings.duration_s)
    metrics = dict(trace.metrics)
    if per_phase is not None:
        metrics = {k: float(np.mean(v)) for k, v in per_phase.items()}
    columns = {k: trace.columns[k] for k in PLOT_COLUMNS if k in trace.columns}
    return SimResult(
        settings=settings,
        shift=sim.setup.name,
        columns=decimate(columns, "knob_force_N", PLOT_POINTS),
        metrics=metrics,
        phase_metrics=per_phase,
        path_xy=knob_path(trace.columns, sim.setup, profile),
        seconds=time.perf_counter() - t0,
        compiled=compiling,
    )


def decimate(columns: dict[str, np.ndarray], key: str, buckets: int) -> dict[str, np.ndarray]:
    """Rows of `columns` thinned to at most 2 * `buckets`: per bucket the rows of the min and max of `key`."""
    y = np.nan_to_num(columns[key], nan=0.0, posinf=0.0, neginf=0.0)
    n = y.shape[0]
    if n <= 2 * buckets:
        return dict(columns)
    size = -(-n // buckets)
    pad = size * buckets - n
    padded = np.concatenate([y, np.full(pad, y[-1])]).reshape(buckets, size)
    start = np.arange(buckets) * size
    lo = np.minimum(start + np.argmin(padded, axis=1), n - 1)
    hi = np.minimum(start + np.argmax(padded, axis=1), n - 1)
    rows = np.unique(np.concatenate([lo, hi, [0, n - 1]]))
    return {k: v[rows] for k, v in columns.items()}


def knob_path(columns: dict[str, np.ndarray], setup, profile: Profile) -> np.ndarray:
    """(m, 2) knob position on the gate (x shift, y select, m), one row per `PATH_STEP_S`.

    The simulation folds a shift onto one plane (old gear at -x, new gear at +x); this unfolds it as the
    behavioural model's gate path does: the old gear's side and plane before neutral, the new one's after,
    the select motion blended across the neutral lane. A kind that records the gate position is used as is.
    """
    t = columns["time_s"]
    every = max(1, int(round(PATH_STEP_S / max(t[1] - t[0], 1e-9)))) if t.size > 1 else 1
    if "shift_position_m" in columns and "select_position_m" in columns:
        return np.column_stack([columns["shift_position_m"][::every], columns["select_position_m"][::every]])
    xi = columns["knob_position_m"][::every]
    lane = float(profile.gate["gate.lane_width"])
    side_old = setup.side_old if setup.side_old != 0.0 else setup.side_new
    x = np.where(xi < 0.0, -side_old * xi, setup.side_new * xi)
    u = np.clip((xi + lane) / (2.0 * lane), 0.0, 1.0)
    y = setup.plane_y_old + (setup.plane_y - setup.plane_y_old) * u * u * (3.0 - 2.0 * u)
    return np.column_stack([x, y])


@dataclass
class WarmUp:
    """Compiles the common shapes in a background thread so the first slider move in the UI is fast.

    `entries`: (library profile, manoeuvre) pairs, in order; the default profile's robot shift first.
    """

    gate: CompileGate
    entries: Sequence[tuple[str, str]] = (("fwd-midsize", "robot"), ("presentation-demo", "robot"))
    done: threading.Event = field(default_factory=threading.Event)

    def start(self) -> WarmUp:
        threading.Thread(target=self._run, name="studio-warm-up", daemon=True).start()
        return self

    def _run(self) -> None:
        from profiles import resolve_profile

        try:
            for name, maneuver in self.entries:
                run_simulation(resolve_profile(name), SimSettings(maneuver=maneuver), self.gate)
        finally:
            self.done.set()
