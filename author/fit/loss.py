"""The fit's residual vector: knob force over time and over travel, optional metric terms, per target and phase.

For every target t (weight w_t, sum W) and tooth phase p (P of them), with term weights c (`--terms`):

- **time**: the mean knob force over each `TIME_STEP_S` (1 ms) minus the target's over the same time, each
  weighted `sqrt(w_t / W * c_time / (P m))` for m windows. The window mean (rather than every tenth sample)
  keeps the chatter of an impact (backlash taken up, a contact closing) from aliasing into the residuals,
  where it would make them jump with the parameters;
- **travel**: the knob force where the knob first reaches each of `TRAVEL_POINTS` positions spread over the
  target's travel (`physics.smooth_metrics.force_at_travel`) minus the target's, weighted
  `sqrt(w_t / W * c_travel / (P K))`;
- **impulse** (optional): the running integral of the knob force over time, divided by `IMPULSE_TIME_S`, at the
  time samples; **work** (optional): the running integral of the force over the travel points, divided by
  `WORK_TRAVEL_M`. A feature that stands at another time or place changes these over the whole span in between,
  not only where it stands, which widens the basin of a far-off start;
- **metrics** (optional, profile targets): each smooth metric minus the target's, divided by its unit in
  `METRIC_UNITS` (1 N, 1 ms, 0.1 N s, 1 mm) and weighted `sqrt(w_t / W * c_metric / P)`.

So the loss (sum of squares) is in N^2: with c_time = 1 alone it is the mean square force error, and a metric
term of weight 1 counts an error of one unit like a force error of 1 N all along the trace. With `huber`
(delta in N) each force difference d enters as `sign(d) sqrt(rho(d))` with the Huber function rho
(d^2 inside delta, 2 delta |d| - delta^2 outside): a robust loss for outliers in measured data that
Gauss-Newton handles as a plain sum of squares. A metric whose event is missing in the fit (e.g. no
blocking at all) contributes 0; the force terms still see the difference.

How to choose: `time` alone gives the best-founded standard errors (independent samples); `travel` reads the
force at the sample where the knob first passes each position, which is piecewise linear at steep features
(the blocking wall), so it helps a far-off start but kinks the loss near the optimum. Horizons (`duration_s`)
that end before the dog teeth engage give the smoothest loss: where the sleeve meets a tooth tip the trace
bifurcates with the flank it slides down.

Parameters and targets are data (a pytree) and the structure is a hashable `Layout`, so the jitted residual
and Jacobian compile once per structure and are shared by every fit of that structure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from physics.errors import LossError
from physics.maneuvers import PositionManeuver
from physics.simulate import SimInput, position_arrays, setup_arrays, sim_input
from physics.smooth_metrics import SMOOTH_METRIC_KEYS, force_at_travel
from profiles import Profile

from .jacobian import grouped_jacobian
from .simulation import JACOBIAN_COMPILER_OPTIONS, columns_metrics, phase_columns, simulate_phases
from .targets import Target, resample
from .transforms import FreeParam, Transform

TIME_STEP_S = 1.0e-3
TRAVEL_POINTS = 60
TRAVEL_MARGIN_M = 0.001
DEFAULT_DURATION_S = 0.7
METRIC_UNITS = {
    "peak_sync_force_N": 1.0,
    "sync_time_s": 1.0e-3,
    "sync_impulse_Ns": 0.1,
    "release_dip_N": 1.0,
    "engage_peak_N": 1.0,
    "second_load_N": 1.0,
    "shift_time_s": 1.0e-3,
    "detent_out_peak_N": 1.0,
    "sync_position_m": 1.0e-3,
    "end_position_m": 1.0e-3,
}
# The first stage of a fit to profile targets (`fitting.run_fit`): where and how strong the features are.
ALIGN_TERMS = {
    "sync_position_m": 1.0,
    "end_position_m": 1.0,
    "peak_sync_force_N": 1.0,
    "sync_impulse_Ns": 1.0,
    "sync_time_s": 1.0,
    "detent_out_peak_N": 1.0,
}
FORCE_TERMS = ("time", "travel", "impulse", "work")
IMPULSE_TIME_S = 0.1
WORK_TRAVEL_M = 0.01
DEFAULT_TERMS = {"time": 1.0, "travel": 1.0}


def parse_terms(text: str | None) -> dict[str, float]:
    """`--terms time=1,travel=0.5,sync_time_s=2`: term weights (default time=1,travel=1)."""
    if text is None:
        return dict(DEFAULT_TERMS)
    out: dict[str, float] = {}
    for item in text.split(","):
        name, sep, value = item.partition("=")
        name = name.strip()
        if name not in FORCE_TERMS and name not in SMOOTH_METRIC_KEYS:
            raise LossError(f"--terms {name!r}: unknown term (terms: {', '.join((*FORCE_TERMS, *SMOOTH_METRIC_KEYS))})")
        try:
            weight = float(value) if sep else 1.0
        except ValueError:
            raise LossError(f"--terms {item!r}: the weight is not a number") from None
        if not math.isfinite(weight) or weight < 0:
            raise LossError(f"--terms {item!r}: the weight must be a number >= 0")
        out[name] = weight
    if not any(w > 0 for w in out.values()):
        raise LossError(f"--terms {text!r}: every weight is 0")
    return out


@dataclass(frozen=True)
class TargetLayout:
    """Static structure of one target's residuals (hashable: part of the compiled function's key)."""

    kind: str
    n_steps: int
    position: bool
    stride: int
    time: bool
    travel: bool
    impulse: bool
    work: bool
    metrics: tuple[str, ...]
    huber: bool = False
    phase_mean: bool = False


@dataclass(frozen=True)
class Layout:
    """Static structure of a fit: free parameters (name, shape, section), targets, Huber on or off."""

    free: tuple[tuple[str, tuple[int, ...], str], ...]
    targets: tuple[TargetLayout, ...]
    huber: bool


def _theta(z, data):
    s = data["lo"] + (data["hi"] - data["lo"]) * jax.nn.sigmoid(z)
    return jnp.where(data["log"], jnp.exp(jnp.where(data["log"], s, 0.0)), s)


def _huber(d, delta):
    inner = jnp.maximum(2.0 * delta * jnp.abs(d) - delta * delta, delta * delta)
    return jnp.where(jnp.abs(d) <= delta, d, jnp.sign(d) * jnp.sqrt(inner))


def window_mean(force, stride: int):
    """Means of `force` (..., n) over consecutive windows of `stride` samples: (..., n // stride)."""
    k = force.shape[-1] // stride
    return force[..., : k * stride].reshape(*force.shape[:-1], k, stride).mean(axis=-1)


def _work(force, grid):
    """Cumulative work along the travel grid (trapezoids of the force at first crossing): (..., K) N m."""
    dx = grid[1:] - grid[:-1]
    steps = 0.5 * (force[..., 1:] + force[..., :-1]) * dx
    return jnp.concatenate([jnp.zeros(force.shape[:-1] + (1,)), jnp.cumsum(steps, axis=-1)], axis=-1)


def _candidate(theta, layout: Layout, td):
    params, gate = dict(td["params"]), dict(td["gate"])
    i = 0
    for name, shape, section in layout.free:
        size = int(np.prod(shape)) if shape else 1
        value = theta[i] if not shape else theta[i : i + size].reshape(shape)
        (params if section == "parameters" else gate)[name] = value
        i += size
    return params, gate


def _simulation_args(tl, td, params, gate) -> tuple:
    """The arguments of `phase_columns` and `simulate_phases` for one target (layout `tl`, data `td`)."""
    return (tl.kind, params, gate, td["operating"], td["setup"], td["maneuver"], td["phases"], tl.n_steps, td["dt"],
            tl.position)  # fmt: skip


def target_residuals(tl: TargetLayout, td, params, gate):
    """One target's residuals (see the module docstring) for the model values `params`, `gate`: (m_t,)."""
    cols = phase_columns(*_simulation_args(tl, td, params, gate))
    parts = []
    if tl.phase_mean:  # the phases' mean force (a smoothed trace) against the target's first phase
        d = jnp.mean(window_mean(cols["force"], tl.stride), axis=0) - td["time_target"][0]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["time_w"] * td["time_wv"])
        if tl.impulse:  # an edge that moves in time changes the running integral over the whole span after it
            impulse = jnp.cumsum(jnp.mean(cols["force"], axis=0))[:: tl.stride][: tl.n_steps // tl.stride] * td["dt"]
            parts.append((impulse - td["impulse_target"][0]) * td["impulse_w"] * td["time_wv"])
        if tl.travel:
            at = jnp.mean(jax.vmap(force_at_travel, in_axes=(0, 0, None))(cols["x"], cols["force"], td["grid"]), 0)
            d = at - td["travel_target"][0]
            parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["travel_w"])
        return jnp.concatenate([p.reshape(-1) for p in parts])
    if tl.time:
        d = window_mean(cols["force"], tl.stride) - td["time_target"]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["time_w"])
    if tl.impulse:
        impulse = jnp.cumsum(cols["force"], axis=-1)[:, :: tl.stride][:, : tl.n_steps // tl.stride] * td["dt"]
        parts.append((impulse - td["impulse_target"]) * td["impulse_w"])
    if tl.travel or tl.work:
        at = jax.vmap(force_at_travel, in_axes=(0, 0, None))(cols["x"], cols["force"], td["grid"])
    if tl.travel:
        d = at - td["travel_target"]
        parts.append((_huber(d, td["huber"]) if tl.huber else d) * td["travel_w"])
    if tl.work:
        parts.append((_work(at, td["grid"]) - td["work_target"]) * td["work_w"])
    if tl.metrics:
        m = columns_metrics(tl.kind, params, gate, cols, td["dt"])
        values = jnp.stack([m[k] for k in tl.metrics], axis=-1)
        d = values - td["metric_target"]
        parts.append(jnp.where(jnp.isfinite(d), d, 0.0) * td["metric_w"])
    return jnp.concatenate([p.reshape(-1) for p in parts])


def residuals(z, data, layout: Layout):
    """The residual vector (see the module docstring) at unbounded variables z (n,)."""
    theta = _theta(z, data)
    parts = []
    for tl, td in zip(layout.targets, data["targets"], strict=True):
        params, gate = _candidate(theta, layout, td)
        parts.append(target_residuals(tl, td, params, gate))
    return jnp.concatenate(parts)


@partial(jax.jit, static_argnames=("layout",))
def residuals_jit(z, data, layout: Layout):
    return residuals(z, data, layout)


@partial(jax.jit, static_argnames=("layout",), compiler_options=JACOBIAN_COMPILER_OPTIONS)
def residuals_and_tangents(z, tangents, data, layout: Layout):
    """`(r, J @ tangents.T)`: the residuals (m,) and their derivatives (m, k) along each of the k rows of
    `tangents` (k, n), in one forward-mode pass (the k tangents ride along the simulation's single loop)."""
    r, columns = jax.vmap(lambda t: jax.jvp(lambda v: residuals(v, data, layout), (z,), (t,)), out_axes=(None, 1))(
        tangents
    )
    return r, columns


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
        theta = _theta(jnp.asarray(z), self.data)
        out = []
        for tl, td in zip(self.layout.targets, self.data["targets"], strict=True):
            params, gate = _candidate(theta, self.layout, td)
            cols, metrics = simulate_phases(*_simulation_args(tl, td, params, gate))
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


def _trace_operating(target: Target, shift_from: str) -> dict[str, float]:
    tr = target.trace or {}
    out: dict[str, float] = {}
    if "input_speed_rad_s" in tr:
        key = "operating.neutral_input_speed" if shift_from == "N" else "operating.shift_speed"
        out[key] = float(tr["input_speed_rad_s"][0])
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
        operating = {**_trace_operating(target, shift_from), **target.operating}
        candidate = start.with_values(operating, f"target {target.label}") if operating else start
        sim = sim_input(candidate, shift)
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
            phases if phases is not None else [float(candidate.operating["operating.tooth_phase"])]
        )
        stride = max(1, int(round(TIME_STEP_S / sim.dt)))

        if target.is_profile:
            t_phases = np.asarray(
                phases if phases is not None else [float(target.profile.operating["operating.tooth_phase"])]
            )
            t_steps = int(round(n_steps * sim.dt / tsim.dt))
            t_man = position_arrays(man, tsim.dt, 0) if position else man
            cols, tm = simulate_phases(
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
            t_time = tsim.dt * np.arange(t_steps)
            columns = {"time_s": t_time, **cols}
            metrics = {k: np.asarray(v) for k, v in tm.items()}
            if len(t_phases) != len(cand_phases):
                raise LossError("target and fit need the same number of tooth phases")
            if replay_profile:  # the fitted profile follows the target's knob motion (its first tooth phase)
                man, position = PositionManeuver.from_samples(t_time, cols["x"][0], sim.dt), True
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
        man_data = position_arrays(man, sim.dt, 0) if position else man
        t_sample = sim.dt * np.arange(0, n_steps - stride + 1, stride)
        t_model = sim.dt * np.arange(n_steps)
        time_target = window_mean(
            np.stack([np.interp(t_model, columns["time_s"], f) for f in columns["force"]]), stride
        )
        if time_target.shape[0] != len(cand_phases):
            time_target = np.repeat(time_target, len(cand_phases), axis=0)
        share = target.weight / total_w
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
            t_full = sim.dt * np.arange(n_steps)
            cum = np.stack(
                [
                    np.interp(t_full, columns["time_s"], np.cumsum(f) * (columns["time_s"][1] - columns["time_s"][0]))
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
            x = columns["x"]
            lo = float(np.max(x[:, 0])) + TRAVEL_MARGIN_M
            hi = float(np.min(np.max(x, axis=1))) - TRAVEL_MARGIN_M
            if hi <= lo:
                raise LossError(
                    f"target {target.label}: the knob does not travel; drop the travel term (--terms time=1)"
                )
            grid = np.linspace(lo, hi, TRAVEL_POINTS)
            at = np.asarray(
                jax.vmap(force_at_travel, in_axes=(0, 0, None))(
                    jnp.asarray(x), jnp.asarray(columns["force"]), jnp.asarray(grid)
                )
            )
            if at.shape[0] != n_ph:
                at = np.repeat(at, n_ph, axis=0)
            td["grid"] = jnp.asarray(grid)
            td["travel_target"] = jnp.asarray(at)
            td["travel_w"] = jnp.asarray(math.sqrt(share * terms.get("travel", 0.0) / (n_ph * TRAVEL_POINTS)))
            td["work_target"] = _work(jnp.asarray(at), jnp.asarray(grid))
            td["work_w"] = jnp.asarray(
                math.sqrt(share * terms.get("work", 0.0) / (n_ph * TRAVEL_POINTS)) / WORK_TRAVEL_M
            )
        if metric_terms:
            mt = np.stack([metrics[k] for k in metric_terms], axis=-1)  # (P, M)
            unit = np.array([METRIC_UNITS[k] for k in metric_terms])
            w = np.sqrt(share * np.array([terms[k] for k in metric_terms]) / n_ph) / unit
            td["metric_target"] = jnp.asarray(np.where(np.isfinite(mt), mt, 0.0))
            td["metric_w"] = jnp.asarray(np.where(np.isfinite(mt), w, 0.0))
        data_targets.append(td)
        layouts.append(
            TargetLayout(
                sim.kind,
                n_steps,
                position,
                stride,
                terms.get("time", 0.0) > 0,
                travel,
                impulse,
                work,
                metric_terms,
                huber_N is not None,
                phase_mean,
            )
        )
        setups.append(TargetSetup(target, sim, man, cand_phases, n_steps, position, columns, metrics))
    kinds = {s.sim.kind for s in setups}
    assert kinds == {start.kind}
    layout = Layout(tuple((p.name, p.shape, p.section) for p in free), tuple(layouts), huber_N is not None)
    data = {
        "lo": jnp.asarray(transform._scaled(transform.lower)),
        "hi": jnp.asarray(transform._scaled(transform.upper)),
        "log": jnp.asarray(transform.log),
        "targets": tuple(data_targets),
    }
    return FitProblem(layout, data, transform, start, setups, terms)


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
