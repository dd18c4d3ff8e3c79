"""A fit problem: its residuals' structure and data, the parameter transform, and how it is built from targets.

`build_problem` simulates the profile targets (or resamples the trace targets) once, lays out the residual
data of each (`author.fit.residuals`, sampled as in `author.fit.sampling`, weighted by `author.fit.terms`),
and returns a `FitProblem`: what the optimisers (`author.fit.optimizer`, `author.fit.population`) minimise and
the analysis and the report (`author.fit.analysis`, `author.fit.report`) read. `alignment_problem` is the first
stage of a fit to profile targets.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from physics.errors import LossError
from physics.maneuvers import PositionManeuver
from physics.simulate import SimInput, position_arrays, setup_arrays, sim_input
from physics.smooth_metrics import SMOOTH_METRIC_KEYS, force_at_travel
from profiles import Profile

from .jacobian import grouped_jacobian
from .residuals import (
    Layout,
    TargetLayout,
    bounded_values,
    candidate,
    residuals_and_tangents,
    residuals_jit,
    simulation_args,
)
from .sampling import TIME_STEP_S, TRAVEL_POINTS, cumulative_work, travel_grid, window_mean
from .simulation import phase_columns_and_metrics
from .targets import Target, resample
from .terms import ALIGN_TERMS, DEFAULT_TERMS, IMPULSE_TIME_S, METRIC_UNITS, WORK_TRAVEL_M
from .transforms import FreeParam, Transform

DEFAULT_DURATION_S = 0.7  # simulated time per shift of a profile target without a trace to set it


@dataclass
class TargetSetup:
    """What a fit needs to know about one target besides its residual data (for reports and plots)."""

    target: Target
    sim: SimInput  # the fitted profile's shift for this target
    maneuver: object
    phases: np.ndarray
    n_steps: int
    position: bool
    columns: dict[str, np.ndarray]  # the target's trace: time_s (n,), x, force, phase (P or 1, n)
    metrics: dict[str, np.ndarray] | None  # the target's smooth metrics (P,), profile targets only


@dataclass
class FitProblem:
    """A fit problem: structure, data, parameter transform, and the targets' set-up."""

    layout: Layout
    data: dict
    transform: Transform
    start: Profile
    setups: list[TargetSetup]
    terms: dict[str, float]

    @property
    def shifts_per_evaluation(self) -> int:
        """Shifts simulated by one residual (or Jacobian) evaluation: the phases of every target."""
        return int(sum(len(s.phases) for s in self.setups))

    def residual_weights(self) -> np.ndarray:
        """The weight of each residual (m,), in the order of `residuals`: residual = weight x (fit - target)."""
        parts = []
        for tl, td in zip(self.layout.targets, self.data["targets"], strict=True):
            if tl.phase_mean:
                parts.append(float(td["time_w"]) * np.asarray(td["time_wv"]))
                if tl.impulse:
                    parts.append(float(td["impulse_w"]) * np.asarray(td["time_wv"]))
                if tl.travel:
                    parts.append(np.full(td["travel_target"].shape[-1], float(td["travel_w"])))
                continue
            if tl.time:
                parts.append(np.full(td["time_target"].size, float(td["time_w"])))
            if tl.impulse:
                parts.append(np.full(td["impulse_target"].size, float(td["impulse_w"])))
            if tl.travel:
                parts.append(np.full(td["travel_target"].size, float(td["travel_w"])))
            if tl.work:
                parts.append(np.full(td["work_target"].size, float(td["work_w"])))
            if tl.metrics:
                parts.append(np.asarray(td["metric_w"]).reshape(-1))
        return np.concatenate(parts)

    def residuals(self, z: np.ndarray) -> np.ndarray:
        return np.asarray(residuals_jit(jnp.asarray(z), self.data, self.layout))

    def residuals_and_jacobian(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """`(r (m,), J (m, n))` at z, the Jacobian's tangents in concurrent groups (`author.fit.jacobian`)."""
        z = jnp.asarray(z)

        def block(tangents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            r, columns = residuals_and_tangents(z, jnp.asarray(tangents), self.data, self.layout)
            return np.asarray(r), np.asarray(columns)

        return grouped_jacobian(block, z.size, self.layout)

    def values(self, z: np.ndarray) -> dict[str, np.ndarray]:
        """Free parameter values by name at z."""
        return {k: np.asarray(v, np.float64) for k, v in self.transform.values(np.asarray(z)).items()}

    def with_terms(self, terms: dict[str, float]) -> FitProblem:
        """The same problem (same layout: no new compilation) with other weights of its terms (`parse_terms`).

        A term may be set to 0 (its residuals stay in the vector, weighted 0) but not added: the layout fixes
        which terms are computed. A stage of a fit (`fitting.run_fit`), e.g. time and travel from a far-off
        start, then time alone near the optimum.
        """
        unknown = [k for k, w in terms.items() if w > 0 and self.terms.get(k, 0.0) <= 0]
        if unknown:
            raise LossError(f"term {unknown[0]} is not part of this fit's loss (terms: {', '.join(self.terms)})")
        if not any(terms.get(k, 0.0) > 0 for k in self.terms):
            raise LossError("every term weight is 0")

        def factor(name: str) -> float:
            return math.sqrt(terms.get(name, 0.0) / self.terms[name])

        targets = []
        for tl, td in zip(self.layout.targets, self.data["targets"], strict=True):
            d = dict(td)
            for term, present in (("time", tl.time), ("impulse", tl.impulse), ("travel", tl.travel), ("work", tl.work)):
                if present:
                    d[f"{term}_w"] = td[f"{term}_w"] * factor(term)
            if tl.metrics:
                d["metric_w"] = td["metric_w"] * jnp.asarray([factor(k) for k in tl.metrics])
            targets.append(d)
        kept = {k: terms.get(k, 0.0) for k in self.terms}
        return FitProblem(
            self.layout, {**self.data, "targets": tuple(targets)}, self.transform, self.start, self.setups, kept
        )

    def simulate(self, z: np.ndarray) -> list[tuple[dict[str, np.ndarray], dict[str, np.ndarray]]]:
        """The fitted profile's traces and smooth metrics for every target at z: [(columns (P, n), metrics (P,))]."""
        theta = bounded_values(jnp.asarray(z), self.data)
        out = []
        for tl, td in zip(self.layout.targets, self.data["targets"], strict=True):
            params, gate = candidate(theta, self.layout, td)
            cols, metrics = phase_columns_and_metrics(*simulation_args(tl, td, params, gate))
            out.append(({k: np.asarray(v) for k, v in cols.items()}, {k: np.asarray(v) for k, v in metrics.items()}))
        return out


def _maneuver(spec: str | None, target: Target, target_sim: SimInput | None, sim: SimInput, push_force: float):
    """(maneuver, position) for a target; spec None: robot for a profile target, replay for a trace."""
    from author.maneuver_spec import build_maneuver

    if spec is None:
        spec = "robot" if target.is_profile else "replay"
    if spec == "replay":
        tr = target.trace
        return PositionManeuver.from_samples(tr["time_s"], tr["knob_position_m"], sim.dt), True
    man = build_maneuver(target_sim if target_sim is not None else sim, spec, push_force)
    return man, isinstance(man, PositionManeuver)


def _trace_operating(target: Target, start: Profile, shift: str) -> dict[str, float]:
    """Operating values a trace sets for its shift: the input and vehicle speeds at its start. A rig recording
    has the countershaft speed instead of the input's (the input turns at it times the constant-mesh ratio), and
    its gear column names its shift, which must be the fitted one."""
    from physics.gears import gear_code
    from profiles import parse_shift

    tr = target.trace or {}
    shift_from, shift_to = parse_shift(shift, "--shift")
    if "gear" in tr:
        recorded = (int(round(tr["gear"][0])), int(round(tr["gear"][-1])))
        if recorded != (gear_code(shift_from), gear_code(shift_to)):
            raise LossError(
                f"target {target.label}: the recording's last shift is gear {recorded[0]} to {recorded[1]} "
                f"(0 = N), the fit simulates {shift} (set --shift)"
            )
    out: dict[str, float] = {}
    key = "operating.neutral_input_speed" if shift_from == "N" else "operating.shift_speed"
    if "input_speed_rad_s" in tr:
        out[key] = float(tr["input_speed_rad_s"][0])
    elif "countershaft_speed_rad_s" in tr:
        ratio = float(start.parameters["gearbox.constant_mesh_ratio"])
        out[key] = float(tr["countershaft_speed_rad_s"][0]) * ratio
    if "vehicle_speed_m_s" in tr:
        out["operating.vehicle_speed"] = float(tr["vehicle_speed_m_s"][0])
    return out


def build_problem(
    start: Profile,
    targets: list[Target],
    free: tuple[FreeParam, ...],
    *,
    shift: str | None = None,
    maneuver: str | None = None,
    push_force: float = 80.0,
    phases: np.ndarray | None = None,
    duration_s: float | None = None,
    terms: dict[str, float] | None = None,
    huber_N: float | None = None,
    phase_mean: bool = False,
) -> FitProblem:
    """Simulate the profile targets, resample the traces and lay out the residual data of a fit.

    **Arguments:**

    - `start`: the profile whose free parameters are fitted (its other values stay as they are).
    - `targets`: from `targets.parse_targets`.
    - `shift`: the shift simulated for every target (default: the start profile's).
    - `maneuver`: `robot`, `force`, `position:FILE.csv` or `replay`; default: robot for profile targets, replay
      for trace targets. `replay` drives the fitted profile along the target's own knob motion: a trace's, or a
      profile target's under the robot (its first tooth phase), so both are where they are at the same time and
      only the forces differ.
    - `phases`: initial tooth phases (P,) every target is simulated at (the loss is averaged over them);
      default: each profile's own `operating.tooth_phase`.
    - `duration_s`: simulated time per shift (default 0.7 s, or the trace's length).
    - `terms`: term weights (`parse_terms`); `huber_N`: Huber threshold in N, or None for least squares.
    - `phase_mean`: compare the mean over `phases` of the fitted force (over time and travel) with the target's
      (first phase) instead of each phase with it: a trace smoothed over the tooth phases, for the population
      fit (`author.fit.population`); only the time and travel terms.
    """
    from profiles import parse_shift

    terms = dict(DEFAULT_TERMS if terms is None else terms)
    metric_terms = tuple(k for k in SMOOTH_METRIC_KEYS if terms.get(k, 0.0) > 0)
    if phase_mean and any(terms.get(k, 0.0) > 0 for k in terms if k not in ("time", "travel", "impulse")):
        raise LossError("--terms: a fit over the phases' mean force takes only the time, impulse and travel terms")
    shift = shift or start.shift
    shift_from, _ = parse_shift(shift, "--shift")
    transform = Transform.of(free)
    total_w = sum(t.weight for t in targets)
    data_targets, layouts, setups = [], [], []
    for target in targets:
        if metric_terms and not target.is_profile:
            raise LossError(
                f"--terms {metric_terms[0]}: target {target.label} is a trace; metric terms need a "
                f"profile target (a trace has no synchronizer signals)"
            )
        setup = _target_setup(start, target, shift, shift_from, maneuver, push_force, phases, duration_s)
        td, tl = _target_data(setup, terms, metric_terms, target.weight / total_w, huber_N, phase_mean)
        data_targets.append(td)
        layouts.append(tl)
        setups.append(setup)
    kinds = {s.sim.kind for s in setups}
    assert kinds == {start.kind}
    layout = Layout(tuple((p.name, p.shape, p.section) for p in free), tuple(layouts), huber_N is not None)
    data = {
        "lo": jnp.asarray(transform.scaled(transform.lower)),
        "hi": jnp.asarray(transform.scaled(transform.upper)),
        "log": jnp.asarray(transform.log),
        "targets": tuple(data_targets),
    }
    return FitProblem(layout, data, transform, start, setups, terms)


def _target_setup(
    start: Profile,
    target: Target,
    shift: str,
    shift_from: str,
    maneuver: str | None,
    push_force: float,
    phases: np.ndarray | None,
    duration_s: float | None,
) -> TargetSetup:
    """The fitted profile's shift for one target, and the target's trace: simulated (a profile) or resampled."""
    operating = {**_trace_operating(target, start, shift), **target.operating}
    candidate_profile = start.with_values(operating, f"target {target.label}") if operating else start
    sim = sim_input(candidate_profile, shift)
    tsim = sim_input(target.profile, shift) if target.is_profile else None
    replay_profile = maneuver == "replay" and target.is_profile
    man, position = _maneuver("robot" if replay_profile else maneuver, target, tsim, sim, push_force)
    if position:
        n_steps = int(position_arrays(man, sim.dt, 0)[0].shape[0])
        if duration_s is not None:
            n_steps = min(n_steps, int(round(duration_s / sim.dt)))
    else:
        n_steps = int(
            round((duration_s or (target.trace["time_s"][-1] if target.trace else DEFAULT_DURATION_S)) / sim.dt)
        )
    if n_steps < 20:
        raise LossError(f"target {target.label}: {n_steps} model steps are too few for a fit")
    cand_phases = np.asarray(
        phases if phases is not None else [float(candidate_profile.operating["operating.tooth_phase"])]
    )
    if target.is_profile:
        t_phases = np.asarray(
            phases if phases is not None else [float(target.profile.operating["operating.tooth_phase"])]
        )
        columns, metrics = _simulate_target(tsim, man, position, t_phases, int(round(n_steps * sim.dt / tsim.dt)))
        if len(t_phases) != len(cand_phases):
            raise LossError("target and fit need the same number of tooth phases")
        if replay_profile:  # the fitted profile follows the target's knob motion (its first tooth phase)
            man, position = PositionManeuver.from_samples(columns["time_s"], columns["x"][0], sim.dt), True
            n_steps = min(n_steps, int(man.positions_m.size))
    else:
        tr = resample(target.trace, sim.dt, n_steps * sim.dt)
        n_steps = min(n_steps, tr["time_s"].size)
        columns = {
            "time_s": tr["time_s"][:n_steps],
            "x": tr["knob_position_m"][None, :n_steps],
            "force": tr["knob_force_N"][None, :n_steps],
        }
        metrics = None
    return TargetSetup(target, sim, man, cand_phases, n_steps, position, columns, metrics)


def _simulate_target(
    tsim: SimInput, man, position: bool, t_phases: np.ndarray, t_steps: int
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """A profile target's trace columns (time_s (n,), the others (P, n)) and smooth metrics (P,) under `man`."""
    t_man = position_arrays(man, tsim.dt, 0) if position else man
    cols, tm = phase_columns_and_metrics(
        tsim.kind,
        tsim.params,
        tsim.gate,
        tsim.operating,
        setup_arrays(tsim.setup),
        t_man,
        jnp.asarray(t_phases),
        t_steps,
        tsim.dt,
        position,
    )
    cols = {k: np.asarray(v) for k, v in cols.items()}
    columns = {"time_s": tsim.dt * np.arange(t_steps), **cols}
    return columns, {k: np.asarray(v) for k, v in tm.items()}


def _target_data(
    setup: TargetSetup,
    terms: dict[str, float],
    metric_terms: tuple[str, ...],
    share: float,
    huber_N: float | None,
    phase_mean: bool,
) -> tuple[dict, TargetLayout]:
    """One target's residual data (targets and weights of each term, see `author.fit.residuals`) and layout;
    `share`: the target's part of the targets' total weight."""
    sim, columns, n_steps, cand_phases = setup.sim, setup.columns, setup.n_steps, setup.phases
    stride = max(1, int(round(TIME_STEP_S / sim.dt)))
    man_data = position_arrays(setup.maneuver, sim.dt, 0) if setup.position else setup.maneuver
    t_sample = sim.dt * np.arange(0, n_steps - stride + 1, stride)
    t_model = sim.dt * np.arange(n_steps)
    time_target = window_mean(np.stack([np.interp(t_model, columns["time_s"], f) for f in columns["force"]]), stride)
    if time_target.shape[0] != len(cand_phases):
        time_target = np.repeat(time_target, len(cand_phases), axis=0)
    n_ph = 1 if phase_mean else len(cand_phases)
    td = {
        "params": sim.params,
        "gate": sim.gate,
        "operating": sim.operating,
        "setup": setup_arrays(sim.setup),
        "maneuver": man_data,
        "phases": jnp.asarray(cand_phases, jnp.float64),
        "dt": jnp.asarray(sim.dt),
        "time_target": jnp.asarray(time_target),
        "time_w": jnp.asarray(math.sqrt(share * terms.get("time", 0.0) / (n_ph * t_sample.size))),
        "huber": jnp.asarray(huber_N if huber_N is not None else 1.0),
        "time_wv": jnp.ones(t_sample.size),
    }
    impulse = terms.get("impulse", 0.0) > 0
    if impulse:
        cum = np.stack(
            [
                np.interp(t_model, columns["time_s"], np.cumsum(f) * (columns["time_s"][1] - columns["time_s"][0]))
                for f in columns["force"]
            ]
        )[:, ::stride][:, : t_sample.size]  # one value per window of the force over time
        if cum.shape[0] != n_ph:
            cum = np.repeat(cum, n_ph, axis=0)
        td["impulse_target"] = jnp.asarray(cum)
        td["impulse_w"] = jnp.asarray(math.sqrt(share * terms["impulse"] / (n_ph * t_sample.size)) / IMPULSE_TIME_S)
    travel = terms.get("travel", 0.0) > 0
    work = terms.get("work", 0.0) > 0
    if travel or work:
        td.update(_travel_data(setup, terms, share, n_ph))
    if metric_terms:
        mt = np.stack([setup.metrics[k] for k in metric_terms], axis=-1)  # (P, M)
        unit = np.array([METRIC_UNITS[k] for k in metric_terms])
        w = np.sqrt(share * np.array([terms[k] for k in metric_terms]) / n_ph) / unit
        td["metric_target"] = jnp.asarray(np.where(np.isfinite(mt), mt, 0.0))
        td["metric_w"] = jnp.asarray(np.where(np.isfinite(mt), w, 0.0))
    layout = TargetLayout(
        sim.kind,
        n_steps,
        setup.position,
        stride,
        terms.get("time", 0.0) > 0,
        travel,
        impulse,
        work,
        metric_terms,
        huber_N is not None,
        phase_mean,
    )
    return td, layout


def _travel_data(setup: TargetSetup, terms: dict[str, float], share: float, n_ph: int) -> dict:
    """The travel and work terms' data of one target: the grid, the target's force and work on it, weights."""
    x = setup.columns["x"]
    grid = travel_grid(x, setup.target.label)
    at = np.asarray(
        jax.vmap(force_at_travel, in_axes=(0, 0, None))(
            jnp.asarray(x), jnp.asarray(setup.columns["force"]), jnp.asarray(grid)
        )
    )
    if at.shape[0] != n_ph:
        at = np.repeat(at, n_ph, axis=0)
    return {
        "grid": jnp.asarray(grid),
        "travel_target": jnp.asarray(at),
        "travel_w": jnp.asarray(math.sqrt(share * terms.get("travel", 0.0) / (n_ph * TRAVEL_POINTS))),
        "work_target": cumulative_work(jnp.asarray(at), jnp.asarray(grid)),
        "work_w": jnp.asarray(math.sqrt(share * terms.get("work", 0.0) / (n_ph * TRAVEL_POINTS)) / WORK_TRAVEL_M),
    }


def alignment_problem(problem: FitProblem) -> FitProblem | None:
    """The first stage of a fit: the same free parameters and profile targets with the `ALIGN_TERMS` metric terms
    only (the targets' metrics are already simulated); None when no target is a profile."""
    keys = tuple(k for k in SMOOTH_METRIC_KEYS if k in ALIGN_TERMS)
    unit = np.array([METRIC_UNITS[k] for k in keys])
    layouts, data_targets, setups = [], [], []
    total = sum(s.target.weight for s in problem.setups if s.metrics is not None)
    for tl, td, setup in zip(problem.layout.targets, problem.data["targets"], problem.setups, strict=True):
        if setup.metrics is None:
            continue
        mt = np.stack([setup.metrics[k] for k in keys], axis=-1)
        w = np.sqrt(setup.target.weight / total * np.array([ALIGN_TERMS[k] for k in keys]) / len(setup.phases)) / unit
        d = dict(td)
        d["metric_target"] = jnp.asarray(np.where(np.isfinite(mt), mt, 0.0))
        d["metric_w"] = jnp.asarray(np.where(np.isfinite(mt), w, 0.0))
        layouts.append(TargetLayout(tl.kind, tl.n_steps, tl.position, tl.stride, False, False, False, False, keys))
        data_targets.append(d)
        setups.append(setup)
    if not setups:
        return None
    layout = Layout(problem.layout.free, tuple(layouts), False)
    return FitProblem(
        layout,
        {**problem.data, "targets": tuple(data_targets)},
        problem.transform,
        problem.start,
        setups,
        dict(ALIGN_TERMS),
    )
