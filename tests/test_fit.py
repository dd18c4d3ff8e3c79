"""`shiftfeel fit`: recovery of perturbed parameters, feel to design, bad input, the optimiser and the report.

The recovery target is `fwd-midsize` with a well-damped blocker ring (`sync.ring_damping` 0.05): with the
library's 2e-3 the loose ring rattles between the sleeve teeth after turn-back and on leaving a gear, and each
impact multiplies the sensitivities (the trace is chaotic there). The horizon ends before the dog teeth
engage, where the sleeve meets a tooth tip and the force trace bifurcates with the flank it slides down.
"""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
import pytest

from physics.errors import UserError
from profiles import resolve_profile

RECOVERY_S = 0.46
# 7 physical parameters, perturbed by 20-50 %, each of which the knob force of this horizon identifies (with 1 %
# force noise every standard error is below 10 % of the value). Left out: linkage.damping (its standard error
# would be 100-150 % of its value), the Coulomb frictions (near the knob's standstill while blocking the
# regularised friction kinks the loss), sync.cone_mu (sync ends after this horizon).
PERTURBED = {
    "linkage.efficiency": 0.8,
    "sync.blocker_travel": 1.2,
    "linkage.stiffness": 0.7,
    "linkage.ratio": 1.2,
    "linkage.backlash": 1.5,
    "linkage.outer_mass": 0.7,
    "linkage.outer_damping": 1.3,
}
# A continuation in the loss: force over time and travel first (the travel term does not care when a feature
# comes, only where, which widens the basin of a far-off start), then time alone (smooth at the optimum).
# Measured over 12 sign patterns of these perturbations: 10 come back to float precision, 1 within 0.2 %
# (time alone: 7 of 8; time and travel alone: 7 of 8, one stalling at 12 %).
TERMS = {"time": 1.0, "travel": 1.0}
REFINE = {"time": 1.0, "travel": 0.0}


@pytest.fixture(scope="session")
def truth():
    return resolve_profile("fwd-midsize").with_values({"sync.ring_damping": 0.05}).renamed("recovery-truth")


@pytest.fixture(scope="session")
def perturbed(truth):
    values = {n: float(truth.parameters[n]) * f for n, f in PERTURBED.items()}
    return truth.with_values(values).renamed("recovery-start")


@pytest.fixture(scope="session")
def recovery_problem(truth, perturbed):
    """The recovery problem (time and travel terms); built once, since its target is simulated."""
    from author.fit import build_problem
    from author.fit.targets import Target
    from author.fit.transforms import resolve_free

    return build_problem(
        perturbed,
        [Target("truth", profile=truth)],
        resolve_free("physical", list(PERTURBED)),
        duration_s=RECOVERY_S,
        terms=TERMS,
    )


def _recover(problem):
    from author.fit.fitting import run_fit

    return run_fit(problem.with_terms(REFINE), stages=[problem], max_iterations=40, progress=False)


@pytest.fixture(scope="session")
def recovered(recovery_problem):
    return _recover(recovery_problem)


def test_recovery_without_noise(recovered, truth):
    """7 physical parameters perturbed by 20-50 % come back within 2 % (here: to float precision)."""
    assert recovered.lm.loss < 1e-10 * recovered.lm.initial_loss, recovered.lm.stop_reason
    for name in PERTURBED:
        fitted = float(recovered.fitted_values[name])
        true = float(truth.parameters[name])
        assert fitted == pytest.approx(true, rel=0.02), name


def test_recovery_with_noise_intervals_cover_truth(recovery_problem, truth):
    """1 % force noise (of the peak force) on the target: every 95 % interval (1.96 standard errors) covers the
    true value, and the estimated noise is the one added.

    One fixed noise realisation (seed 0). Measured over 15 realisations (seeds 0-14): 13 fits came back to the
    true basin and 81 of their 91 intervals (89 %) covered the truth (the misses mostly linkage.backlash and
    linkage.outer_mass, whose impact when the linkage's free play is taken up makes the loss slightly rugged at
    the scale of one standard error); seeds 2 and 9 ended in local minima with 7 and 2 times the noise, where the
    report names unidentified parameters.
    """
    import dataclasses

    import jax.numpy as jnp

    from author.fit.analysis import analyse

    td = dict(recovery_problem.data["targets"][0])
    sigma = 0.01 * float(np.max(np.abs(np.asarray(td["time_target"]))))
    rng = np.random.default_rng(0)
    for key in ("time_target", "travel_target"):
        td[key] = jnp.asarray(np.asarray(td[key]) + sigma * rng.standard_normal(td[key].shape))
    noisy = dataclasses.replace(recovery_problem, data={**recovery_problem.data, "targets": (td,)})
    result = _recover(noisy)
    analysis = analyse(result)
    assert analysis.noise_N == pytest.approx(sigma, rel=0.2)
    assert not analysis.unidentified
    for p in analysis.params:
        true = float(truth.parameters[p.name])
        assert math.isfinite(p.stderr) and 0 < p.stderr < 0.1 * abs(true), p.name
        assert abs(p.fitted - true) <= 1.96 * p.stderr, (p.name, p.fitted, true, p.stderr)


def _cli(argv: list[str]):
    from author.commands import fit

    parser = argparse.ArgumentParser(prog="shiftfeel")
    sub = parser.add_subparsers(dest="command", required=True)
    fit.add_parser(sub, "fit")
    args = parser.parse_args(["fit", *argv])
    return fit.run(args)


def test_cli_json_report_and_fitted_profile(tmp_path, truth, perturbed, recovered, capsys):
    """The CLI on the recovery problem (same structure: no new compilation): --json keys, the report files, and a
    fitted profile that validates and carries the fitted values."""
    from profiles import load_profile

    (tmp_path / "truth.json").write_text(truth.to_json())
    (tmp_path / "start.json").write_text(perturbed.to_json())
    out = tmp_path / "fitted.json"
    code = _cli(
        [
            str(tmp_path / "truth.json"),
            "--start",
            str(tmp_path / "start.json"),
            "--free",
            ",".join(PERTURBED),
            "--duration",
            str(RECOVERY_S),
            "--terms",
            "time=1,travel=1",
            "--refine",
            "time=1,travel=0",
            "--max-iterations",
            "3",
            "--no-align",
            "--no-progress",
            "--out",
            str(out),
            "--report",
            str(tmp_path / "report"),
            "--json",
        ]
    )
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    for key in ("initial_loss", "final_loss", "iterations", "simulations", "seconds", "params"):
        assert key in data
    assert data["final_loss"] < data["initial_loss"]
    assert data["iterations"] == 6  # 3 per stage
    assert data["simulations"] > data["iterations"]
    assert set(data["params"]) == set(PERTURBED)
    for name, p in data["params"].items():
        assert set(p) >= {"start", "fitted", "lower", "upper", "stderr"}
        assert p["start"] == pytest.approx(float(perturbed.parameters[name]))
        assert p["lower"] <= p["fitted"] <= p["upper"]
    fitted = load_profile(out)
    assert fitted.id == "recovery-start-fit"
    for name, p in data["params"].items():
        assert float(fitted.parameters[name]) == pytest.approx(p["fitted"])
    names = {p.name for p in (tmp_path / "report").iterdir()}
    assert names == {"report.txt", "report.json", "loss_history.csv", "overlay.png"}
    report = json.loads((tmp_path / "report" / "report.json").read_text())
    assert len(report["correlation"]["labels"]) == len(PERTURBED)
    assert (tmp_path / "report" / "overlay.png").stat().st_size > 10_000


def test_report_flags_correlated_and_unidentifiable_parameters():
    """Two parameters that act only as a product (as cone mu and cone radius do) and one without any effect."""
    from types import SimpleNamespace

    from author.fit.analysis import analyse
    from author.fit.optimizer import LMResult
    from author.fit.transforms import Transform, resolve_free

    tr = Transform.of(resolve_free("physical", ["sync.cone_mu", "sync.cone_radius", "driveline.wheel_inertia"]))
    values = {"sync.cone_mu": 0.1, "sync.cone_radius": 0.035, "driveline.wheel_inertia": 2.0}
    z = tr.to_z(values)
    rng = np.random.default_rng(0)
    base = rng.standard_normal(200)
    dtheta = tr.dtheta_dz(z)
    # d r / d theta: mu and R enter as mu * R (columns proportional), the wheel inertia not at all.
    jac_theta = np.column_stack([base * 0.035, base * 0.1 * (1 + 1e-4 * rng.standard_normal(200)), np.zeros(200)])
    problem = SimpleNamespace(
        transform=tr, residual_weights=lambda: np.full(200, 0.1), setups=[], layout=SimpleNamespace(targets=[])
    )
    r = 0.01 * rng.standard_normal(200)
    result = SimpleNamespace(
        problem=problem,
        jacobian=jac_theta * dtheta[None, :],
        residuals=r,
        lm=LMResult(z, float(r @ r), 1.0, 5, 5, 5, "test", False, r, None),
        fitted_values=values,
        start_values=values,
    )
    analysis = analyse(result)
    text = " ".join(analysis.warnings)
    assert "sync.cone_mu and sync.cone_radius are correlated" in text
    assert "driveline.wheel_inertia: the target cannot identify it" in text
    assert "driveline.wheel_inertia" in analysis.unidentified
    assert not math.isfinite(analysis.params[2].stderr)


# --- feel to design -------------------------------------------------------------------------------------------

FEEL_S = 0.6


@pytest.fixture(scope="session")
def feel_fit(tmp_path_factory):
    """`shiftfeel fit crisp-sport --start fwd-midsize --method population --duration 0.6 --max-iterations 30
    --report DIR --json`: the README's feel-to-design example on the library profile as it is (its chattering
    ring), the default free set.

    Measured on the shared 2-core machine: loss (the tooth-phase mean force over time, spread-weighted) 1661 ->
    9.1 (180x), 9184 simulated shifts, 291 s under a load of 10; the exact method with the ring damped
    (`--set sync.ring_damping=0.05`), kept inside the synchronizer's geometry, ends above its start (837 -> 895).
    """
    import contextlib
    import io

    base = tmp_path_factory.mktemp("feel")
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = _cli(
            [
                "crisp-sport",
                "--start",
                "fwd-midsize",
                "--method",
                "population",
                "--duration",
                str(FEEL_S),
                "--max-iterations",
                "30",
                "--no-progress",
                "--json",
                "--out",
                str(base / "fitted.json"),
                "--report",
                str(base / "r"),
            ]
        )
    assert code == 0
    return json.loads(out.getvalue()), base


@pytest.mark.slow
def test_feel_to_design_lowers_the_loss_tenfold_and_names_what_stays_out_of_reach(feel_fit):
    from profiles import load_profile

    data, base = feel_fit
    assert data["final_loss"] <= data["initial_loss"] / 10.0
    load_profile(base / "fitted.json")  # a valid design: its synchronizer can shift
    reach = " ".join(data["out_of_reach"])
    # Effects the physical model has no counterpart for, and features measured against the target's.
    assert "end-of-slot click" in reach and "gate-entry latch" in reach
    assert "release_dip_N" in reach and "ring turn-back (phase 5)" in reach
    text = (base / "r" / "report.txt").read_text()
    assert "out of reach" in text and "sync_time_s" in text


def test_a_start_whose_derivatives_explode_is_named_in_the_report(feel_fit, tmp_path, capsys):
    """fwd-midsize as shipped (ring damping 2e-3): the ring's chatter makes the shift chaotic for gradients
    (derivatives of 1e18 and more), the fit cannot move, and the report says why and what to do."""
    capsys.readouterr()
    options = f"--start fwd-midsize --duration {FEEL_S} --terms time=1 --max-iterations 2 --no-progress --json"
    code = _cli(["crisp-sport", *options.split(), "--out", str(tmp_path / "f.json")])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert any("derivatives explode" in w and "sync.ring_damping" in w for w in data["warnings"]), data["warnings"]


def _error(argv: list[str]) -> str:
    with pytest.raises(UserError) as info:
        _cli(argv)
    text = str(info.value)
    assert "\n" not in text
    return text


def _csv(path, header: str, rows: list[str]) -> str:
    path.write_text(header + "\n" + "\n".join(rows) + "\n")
    return str(path)


GOOD_ROWS = ["0.000,-0.054,0.0", "0.001,-0.053,1.0", "0.002,-0.052,2.0"]


def test_csv_missing_column(tmp_path):
    f = _csv(tmp_path / "t.csv", "time_s,knob_position_m", ["0,0", "0.001,0.001"])
    msg = _error([f, "--start", "fwd-midsize", "--out", str(tmp_path / "o.json")])
    assert "missing column knob_force_N" in msg and "t.csv" in msg


def test_csv_time_not_increasing(tmp_path):
    f = _csv(tmp_path / "t.csv", "time_s,knob_position_m,knob_force_N", [GOOD_ROWS[0], GOOD_ROWS[2], GOOD_ROWS[1]])
    msg = _error([f, "--start", "fwd-midsize", "--out", str(tmp_path / "o.json")])
    assert "time_s is not increasing" in msg


def test_csv_nan_row(tmp_path):
    f = _csv(
        tmp_path / "t.csv", "time_s,knob_position_m,knob_force_N", [GOOD_ROWS[0], "0.001,-0.053,nan", GOOD_ROWS[2]]
    )
    msg = _error([f, "--start", "fwd-midsize", "--out", str(tmp_path / "o.json")])
    assert "row 3" in msg and "non-finite knob_force_N" in msg


def test_unknown_free_name(tmp_path):
    msg = _error(
        [
            "crisp-sport",
            "--start",
            "fwd-midsize",
            "--free",
            "linkage.ratio,sync.cone_muu",
            "--out",
            str(tmp_path / "o.json"),
        ]
    )
    assert "sync.cone_muu" in msg and "unknown" in msg and "sync.cone_mu" in msg


def test_frozen_only_free_name(tmp_path):
    msg = _error(["crisp-sport", "--start", "fwd-midsize", "--free", "sync.teeth", "--out", str(tmp_path / "o.json")])
    assert "sync.teeth" in msg and "cannot be fitted" in msg
    msg = _error(
        ["crisp-sport", "--start", "fwd-midsize", "--free", "inner.detent_position", "--out", str(tmp_path / "o.json")]
    )
    assert "inner.detent_position" in msg and "knot positions" in msg


def test_bad_weights_and_terms(tmp_path):
    msg = _error(
        ["crisp-sport", "fwd-midsize", "--start", "fwd-midsize", "--weights", "1", "--out", str(tmp_path / "o.json")]
    )
    assert "1 weights for 2 targets" in msg
    msg = _error(["crisp-sport", "--start", "fwd-midsize", "--terms", "tim=1", "--out", str(tmp_path / "o.json")])
    assert "unknown term" in msg


def test_mdf_target_channels_units_and_alignment(tmp_path):
    """An MF4 recording: channels by name, units converted to SI, time bases aligned on the position channel."""
    from asammdf import MDF, Signal

    from author.fit.targets import parse_channels, read_trace
    from physics.errors import TraceError

    t_pos = np.linspace(10.0, 10.5, 501)
    t_force = np.linspace(9.9, 10.6, 351)
    path = tmp_path / "run.mf4"
    with MDF(version="4.10") as mdf:
        mdf.append([Signal(-54.0 + 100.0 * (t_pos - 10.0), t_pos, name="pos", unit="mm")])
        mdf.append([Signal(0.02 * (t_force - 9.9), t_force, name="F", unit="kN")])
        mdf.save(path, overwrite=True)
    cols = read_trace(str(path), parse_channels("position=pos,force=F"))
    assert cols["time_s"][0] == 0.0 and cols["time_s"][-1] == pytest.approx(0.5)
    assert cols["knob_position_m"][0] == pytest.approx(-0.054)
    assert cols["knob_force_N"][0] == pytest.approx(20.0 * 0.1)
    with pytest.raises(TraceError, match="no channel 'x_m'"):
        read_trace(str(path), parse_channels(None))


# --- the optimiser ---------------------------------------------------------------------------------------------


def test_levenberg_marquardt_solves_rosenbrock():
    from author.fit.optimizer import levenberg_marquardt

    def res(z):
        return np.array([10.0 * (z[1] - z[0] ** 2), 1.0 - z[0]])

    def both(z):
        return res(z), np.array([[-20.0 * z[0], 10.0], [-1.0, 0.0]])

    out = levenberg_marquardt(res, both, np.array([-1.2, 1.0]), max_iterations=200)
    assert out.loss < 1e-20
    assert np.allclose(out.z, [1.0, 1.0])


def test_evolution_strategy_follows_a_narrow_valley_and_ranks_infinite_losses_last():
    """The population fit's global stage (`cma_minimise`) on a rotated quadratic with curvatures 1 to 1000 (a
    stiffness traded against a ratio is such a valley) whose minimum sits next to a wall of infinite losses:
    it ends within its step tolerance of the minimum, never on the wall, and the same seed gives the same end."""
    from author.fit.population import CMA_TOL, cma_minimise

    q, _ = np.linalg.qr(np.random.default_rng(5).standard_normal((4, 4)))
    a = q @ np.diag([1.0, 10.0, 100.0, 1000.0]) @ q.T
    y_min = np.array([0.3, -0.2, 0.25, 0.1])

    def losses(ys):
        d = ys - y_min
        return np.where(ys[:, 0] < 0.31, np.einsum("ij,jk,ik->i", d, a, d), np.inf)

    y, evaluations, generations = cma_minimise(losses, 4, generations=200)
    assert np.max(np.abs(y - y_min)) < 5 * CMA_TOL
    assert y[0] < 0.31
    assert evaluations == 1 + 10 * generations and generations < 200
    assert np.array_equal(cma_minimise(losses, 4, generations=200)[0], y)


def test_multistart_points_hold_the_start_cover_the_box_and_are_seeded():
    """The multi-start stage's batch (`population.multistart_points`): the start itself first, then a Latin
    hypercube over each free value times 1 +- `MULTISTART_BOX` (one point in each slice of every value), inside
    the ranges; the same seed gives the same points, another seed others."""
    from types import SimpleNamespace

    from author.fit.population import MULTISTART_BOX, MULTISTART_COUNT, multistart_points
    from author.fit.transforms import Transform, resolve_free

    names = ["linkage.stiffness", "linkage.backlash", "sync.cone_mu", "linkage.ratio"]
    tr = Transform.of(resolve_free("physical", names))
    start = resolve_profile("fwd-midsize").all_values()
    z0 = tr.to_z({n: start[n] for n in names})
    problem = SimpleNamespace(transform=tr)
    zs = multistart_points(problem, z0)
    assert zs.shape == (MULTISTART_COUNT, len(names))
    assert np.array_equal(zs[0], z0)
    ratios = np.array([tr.theta(z) for z in zs[1:]]) / tr.theta(z0)[None, :]
    assert np.all(np.abs(ratios - 1.0) <= MULTISTART_BOX * (1 + 1e-9))
    slices = np.floor((ratios - (1.0 - MULTISTART_BOX)) / (2 * MULTISTART_BOX) * (MULTISTART_COUNT - 1))
    for j in range(len(names)):  # one point in each slice of every value
        assert sorted(slices[:, j].astype(int)) == list(range(MULTISTART_COUNT - 1)), names[j]
    assert np.array_equal(multistart_points(problem, z0), zs)
    assert not np.allclose(multistart_points(problem, z0, seed=1)[1:], zs[1:])


def test_screen_points_fill_the_box_and_are_seeded():
    """The basin stage's screen (`basins.screen_points`): `SCREEN_PER_DIM` points per free value rounded up to a
    power of 2, each value within its start times 1 +- `SCREEN_BOX`, the box's units in [-1, 1] and spread over
    it (every half of every value holds points); the same seed gives the same points, another seed others."""
    from types import SimpleNamespace

    from author.fit.basins import SCREEN_BOX, SCREEN_PER_DIM, screen_points
    from author.fit.transforms import Transform, resolve_free

    names = ["linkage.stiffness", "linkage.backlash", "sync.cone_mu"]
    tr = Transform.of(resolve_free("physical", names))
    start = resolve_profile("fwd-midsize").all_values()
    z0 = tr.to_z({n: start[n] for n in names})
    problem = SimpleNamespace(transform=tr)
    zs, u = screen_points(problem, z0)
    assert zs.shape == u.shape == (128, len(names)) and SCREEN_PER_DIM * len(names) <= 128
    ratios = np.array([tr.theta(z) for z in zs]) / tr.theta(z0)[None, :]
    assert np.all(np.abs(ratios - 1.0) <= SCREEN_BOX * (1 + 1e-9))
    assert np.allclose(u, (ratios - 1.0) / SCREEN_BOX)
    for j in range(len(names)):
        assert np.sum(u[:, j] < 0) == np.sum(u[:, j] > 0) == 64, names[j]  # a Sobol set's balance
    assert np.array_equal(screen_points(problem, z0)[0], zs)
    assert not np.allclose(screen_points(problem, z0, seed=1)[0], zs)


def test_distinct_basins_skip_points_near_a_better_one():
    """`basins.distinct_basins`: the lowest point first, then the next lowest that lies farther than the radius
    from each one picked; points without a finite loss never."""
    from author.fit.basins import distinct_basins

    u = np.array([[0.0, 0.0], [0.1, 0.0], [0.9, 0.9], [-0.8, 0.5], [0.85, 0.95], [0.5, -0.9]])
    losses = np.array([1.0, 0.5, 2.0, np.inf, 1.5, 3.0])
    assert distinct_basins(u, losses, 3, radius=0.25) == [1, 4, 5]  # 0 is near 1, 2 near 4, 3 has no loss
    assert distinct_basins(u, losses, 10, radius=0.25) == [1, 4, 5]
    assert distinct_basins(u, losses, 10, radius=0.01) == [1, 0, 4, 2, 5]
    assert distinct_basins(u, losses, 1) == [1]


def test_ctrl_c_returns_the_best_point_so_far():
    from author.fit.optimizer import levenberg_marquardt

    calls = {"n": 0}

    def res(z):
        calls["n"] += 1
        if calls["n"] > 3:
            raise KeyboardInterrupt
        return z - 3.0

    def both(z):
        return z - 3.0, np.eye(2)

    out = levenberg_marquardt(res, both, np.array([0.0, 0.0]), max_iterations=100, max_step=1.0)
    assert out.interrupted and out.stop_reason == "interrupted"
    assert out.loss < 18.0  # better than the start
    assert np.all(np.isfinite(out.z))


def test_transform_keeps_every_value_inside_its_range():
    from author.fit.transforms import Transform, resolve_free

    free = resolve_free("physical", ["linkage.stiffness", "linkage.efficiency", "inner.detent_force"])
    tr = Transform.of(free)
    assert tr.log.tolist()[:2] == [True, False]
    for z in (np.full(tr.size, -40.0), np.zeros(tr.size), np.full(tr.size, 40.0)):
        theta = tr.theta(z)
        assert np.all(theta >= tr.lower) and np.all(theta <= tr.upper)
    values = {"linkage.stiffness": 4.0e5, "linkage.efficiency": 0.85, "inner.detent_force": np.linspace(-60, 60, 13)}
    assert np.allclose(tr.theta(tr.to_z(values)), tr.flatten(values))
    d = tr.dtheta_dz(np.zeros(tr.size))
    h = 1e-6
    assert np.allclose((tr.theta(np.full(tr.size, h)) - tr.theta(np.full(tr.size, -h))) / (2 * h), d, rtol=1e-6)


def test_a_value_at_its_bound_gets_the_largest_difference_step_without_a_warning():
    """The logistic's slope is 0 in float64 beyond |z| ~ 37 (a value at its bound): the step is the cap, and the
    fit prints no RuntimeWarning (a division by zero did, on a recovery case of worn-synchro)."""
    import warnings
    from types import SimpleNamespace

    from author.fit.population import difference_steps
    from author.fit.transforms import Transform, resolve_free

    tr = Transform.of(resolve_free("physical", ["linkage.stiffness", "linkage.efficiency"]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        steps = difference_steps(SimpleNamespace(transform=tr), np.array([40.0, -40.0]))
    assert steps.tolist() == [0.5, 0.5]


def test_default_free_sets_are_fittable():
    from author.fit.transforms import DEFAULT_FREE, resolve_free

    for kind in DEFAULT_FREE:
        assert resolve_free(kind, None)


# The recovery battery: every physical library profile as it is (its own light ring damping), 8 seeded cases
# each of 2-5 parameters changed by 10-40 %, robot and force manoeuvres alternately, the simulated trace as the
# target and the unchanged profile as the start; every case is counted. The goal is 90 % of the cases within 2 %
# on every free value, which the population fit does not reach; `BATTERY_FLOOR` keeps the rate it reaches
# (docs/performance.md, "Fitting and studies"). The whole battery (50 fits) takes 15-60 minutes, so it runs only
# when asked (SHIFTFEEL_FIT_BATTERY=1). `test_population_fit_on_each_library_profile` runs one case of each
# profile in every CI run.
BATTERY_CASES = 8
BATTERY_FLOOR = 0.3


@pytest.mark.slow
@pytest.mark.timeout(7200)
@pytest.mark.skipif(not os.environ.get("SHIFTFEEL_FIT_BATTERY"), reason="the full battery takes 15-60 min")
def test_recovery_battery_on_the_library_profiles(capsys):
    from author.fit.recovery import LIBRARY_PHYSICAL, draw_cases, fit_case, noisy_cases, table

    results = [fit_case(c) for p in LIBRARY_PHYSICAL for c in draw_cases(p, BATTERY_CASES)]
    noisy = [fit_case(c) for p in LIBRARY_PHYSICAL for c in noisy_cases(p)]
    rate = sum(r.recovered for r in results) / len(results)
    covered = [v for r in noisy for v in r.covered.values()]
    with capsys.disabled():
        print("\n" + table(results + noisy))
        print(
            f"recovered {rate:.0%} of {len(results)} noiseless cases; 95 % intervals cover "
            f"{sum(covered)} of {len(covered)} parameters"
        )
    for r in results + noisy:
        assert all(math.isfinite(v) for v in r.fitted.values()), r.case.label
    assert rate >= BATTERY_FLOOR


@pytest.mark.slow
@pytest.mark.timeout(1800)
def test_population_fit_on_each_library_profile(capsys):
    """The first battery case of every physical library profile (one compiled simulation shared by all): the
    loss falls, the fitted design is valid (its synchronizer can shift) and simulates to finite metrics. One run
    from the start (`search="single"`): the subject is the fitted design, not the global stage, and five basin
    fits would cost the suite 4-8 times this test's minutes (docs/performance.md, "The basin stage as the
    default: what the suite pays")."""
    from author.fit.recovery import LIBRARY_PHYSICAL, draw_cases, fit_case, table
    from physics.simulate import default_maneuver, sim_input, simulate

    results = []
    for name in LIBRARY_PHYSICAL:
        case = draw_cases(name, 1)[0]
        r = fit_case(case, search="single")
        results.append(r)
        fitted = resolve_profile(name).with_values(r.fitted)  # raises for an impossible design
        sim = sim_input(fitted)
        m = simulate(sim, default_maneuver(sim, "robot"), 0.8, record=False).metrics
        assert all(math.isfinite(m[k]) for k in ("peak_sync_force_N", "sync_time_s")), (name, m)
        assert all(math.isfinite(v) for v in r.fitted.values())
    with capsys.disabled():
        print("\n" + table(results))


# --- honest reports, synchronizer geometry, rig recordings --------------------------------------------------


def _synthetic_trace_result(residual_scale: float):
    """A fit result of two well-identified parameters on a trace target whose noise is 0.01 N (synthetic)."""
    from types import SimpleNamespace

    from author.fit.transforms import Transform, resolve_free

    tr = Transform.of(resolve_free("physical", ["sync.cone_mu", "linkage.stiffness"]))
    values = {"sync.cone_mu": 0.1, "linkage.stiffness": 4e5}
    z = tr.to_z(values)
    rng = np.random.default_rng(0)
    t = np.linspace(0.0, 1.0, 400)
    target = 50.0 * np.sin(3.0 * t) + 0.01 * rng.standard_normal(t.size)  # a smooth curve, 0.01 N of noise
    jac_theta = np.column_stack([np.sin(5.0 * t) * 100.0, np.cos(7.0 * t) * 1e-5])
    setup = SimpleNamespace(target=SimpleNamespace(is_profile=False, label="trace"))
    problem = SimpleNamespace(
        transform=tr,
        residual_weights=lambda: np.full(t.size, 1.0 / 20.0),
        setups=[setup],
        layout=SimpleNamespace(targets=[SimpleNamespace(phase_mean=False)]),
        data={"targets": ({"time_target": target[None, :]},)},
        start=SimpleNamespace(id="start"),
    )
    r = residual_scale * rng.standard_normal(t.size) / 20.0
    return _synthetic_result(problem, jac_theta * tr.dtheta_dz(z)[None, :], r, z, values)


def _synthetic_result(problem, jacobian: np.ndarray, r: np.ndarray, z: np.ndarray, values: dict):
    """A stand-in `FitResult` of one run ended at z (a fit's fields the analysis and the report read)."""
    from types import SimpleNamespace

    from author.fit.optimizer import LMResult

    return SimpleNamespace(
        problem=problem,
        jacobian=jacobian,
        residuals=r,
        lm=LMResult(z, float(r @ r), 1.0, 5, 5, 5, "test", False, r, None),
        fitted_values=values,
        start_values=values,
        seconds=1.0,
        simulations=10,
        search="single",
        runs=1,
    )


def _phase_mean_result(noise, phase: float, offset_N: float = 0.0, ripple_N: float = 20.0):
    """A population fit's result on a linear model (synthetic, the fit exact): the tooth phases' mean force
    (8 phases) against one trace, which is the model at the truth plus white `noise` (400 windows) plus its own
    phase's misfit, a `ripple_N` ripple in the windows 100-179 whose phase spread weights them down
    (`population.spread_weighted`'s weights for a reference of 1 N), as the battery's chaotic profiles do;
    `offset_N`: the amplitude of a smooth wave in the other windows that the model cannot follow (a fit that
    ended away from the optimum)."""
    from types import SimpleNamespace

    from author.fit.transforms import Transform, resolve_free

    tr = Transform.of(resolve_free("physical", ["sync.cone_mu", "linkage.stiffness"]))
    truth = np.array([0.1, 4e5])
    t = np.linspace(0.0, 1.0, 400)
    spread = np.where((np.arange(t.size) >= 100) & (np.arange(t.size) < 180), ripple_N, 0.0)
    ripple = lambda ph: spread * np.sin(2.0 * np.pi * (6.0 * t + ph))  # noqa: E731
    jac_theta = np.column_stack([np.sin(5.0 * t) * 100.0, np.cos(7.0 * t) * 1e-5])
    time_w, wv = 1.0 / math.sqrt(t.size), 1.0 / np.sqrt(1.0 + (spread / (math.sqrt(2.0) * 1.0)) ** 2)
    c = time_w * wv
    base = 50.0 * np.sin(3.0 * t)
    wave = np.where(spread > 0, 0.0, offset_N * np.sin(2.0 * np.pi * 13.0 * t))  # outside the ripple
    target = base + ripple(phase) + noise + wave
    theta = truth + np.linalg.lstsq(c[:, None] * jac_theta, c * (target - base), rcond=None)[0]
    mean = base + jac_theta @ (theta - truth)
    phases = np.arange(8) / 8.0
    values = {"sync.cone_mu": theta[0], "linkage.stiffness": theta[1]}
    z = tr.to_z(values)
    r = c * (mean - target)
    setup = SimpleNamespace(target=SimpleNamespace(is_profile=False, label="trace"))
    td = {"time_target": target[None, :], "time_w": time_w, "time_wv": wv}
    problem = SimpleNamespace(
        transform=tr,
        residual_weights=lambda: c,
        setups=[setup],
        layout=SimpleNamespace(targets=[SimpleNamespace(phase_mean=True, stride=1, impulse=False, travel=False)]),
        data={"targets": (td,)},
        simulate=lambda z: [({"force": np.stack([mean + ripple(ph) for ph in phases])}, {})],
        start=SimpleNamespace(id="start"),
    )
    return _synthetic_result(problem, (c[:, None] * jac_theta) * tr.dtheta_dz(z)[None, :], r, z, values), truth


def test_phase_mean_intervals_count_the_target_phase_and_the_weighted_noise():
    """A fit of the phases' mean to one trace (1 % noise on a 25 N curve, a ripple of one tooth phase where the
    phases disagree): over 400 draws of the noise and of the trace's phase, the 95 % intervals cover the truth
    91-99 % of the time and the standard errors are the fitted values' spread within 25 %. The covariance's
    noise, from the weighted residuals less the phases' expected misfit, is the added one within 25 %; from the
    unweighted force errors it was the ripple's (about 8 N for 0.25 N), the intervals 10-30 times too wide."""
    from author.fit.analysis import analyse

    rng = np.random.default_rng(0)
    errors, stderrs, noises = [], [], []
    for _ in range(400):
        result, truth = _phase_mean_result(0.25 * rng.standard_normal(400), float(rng.uniform()))
        analysis = analyse(result)
        assert not analysis.withheld, analysis.warnings
        errors.append([float(result.fitted_values[k]) for k in ("sync.cone_mu", "linkage.stiffness")] - truth)
        stderrs.append([float(p.stderr) for p in analysis.params])
        noises.append(analysis.noise_N)
    errors, stderrs = np.asarray(errors), np.asarray(stderrs)
    covered = np.mean(np.abs(errors) <= 1.96 * stderrs, axis=0)
    assert np.all(covered >= 0.91) and np.all(covered <= 0.99), covered
    ratio = np.median(stderrs, axis=0) / np.std(errors, axis=0)
    assert np.all(np.abs(ratio - 1.0) <= 0.25), ratio
    assert np.median(noises) == pytest.approx(0.25, rel=0.25)


def test_phase_mean_intervals_never_narrower_than_the_traces_own_noise_allows():
    """The noise estimated from the residuals less the phases' expected misfit is a difference of two random
    sums: where the trace's phase happens to lie near the mean it falls below the noise the trace itself shows
    (to 0 where the misfit dominates, seen on the README's example). The intervals then take the trace's own
    noise: over 50 draws no standard error is below that noise's share (the formula before fails on most)."""
    from author.fit.analysis import analyse, covariance

    rng = np.random.default_rng(2)
    below = 0
    for _ in range(50):
        result, _ = _phase_mean_result(0.25 * rng.standard_normal(400), float(rng.uniform()), ripple_N=40.0)
        analysis = analyse(result)
        cov_unit, noise, _, _ = covariance(result)
        below += noise < analysis.floor_N
        noise_part = analysis.floor_N * np.sqrt(np.diag(cov_unit))
        assert np.all(np.array([p.stderr for p in analysis.params]) >= noise_part * (1 - 1e-12))
    assert below >= 10  # the case the test is about occurs


def test_phase_mean_fit_at_twice_the_noise_withholds_its_intervals():
    """A phase-mean fit whose residuals are 0.6 N RMS on a trace whose own noise is 0.25 N (2.4 times: the
    battery's fwd-midsize#0~ local minimum ended at 2.3 times, its fits at the optimum at 0.7-1.0 times; under
    the 3 times before): the report says it ended far above the noise and shows no interval."""
    from author.fit.analysis import analyse
    from author.fit.report import summary

    rng = np.random.default_rng(1)
    result, _ = _phase_mean_result(0.25 * rng.standard_normal(400), 0.3, offset_N=0.86, ripple_N=0.0)
    analysis = analyse(result)
    assert analysis.floor_N == pytest.approx(0.25, rel=0.2)
    assert analysis.noise_N > 2.0 * analysis.floor_N
    assert any("far above the target's noise" in w for w in analysis.warnings)
    assert all(math.isnan(p.stderr) for p in analysis.params)
    assert set(analysis.withheld) == {"sync.cone_mu", "linkage.stiffness"}
    out = json.loads(json.dumps(summary(result, analysis), allow_nan=False))
    assert out["withheld"] == {"sync.cone_mu": "far above the noise", "linkage.stiffness": "far above the noise"}
    assert out["noise_floor_N"] == pytest.approx(analysis.floor_N)


def test_report_withholds_intervals_far_above_the_noise():
    """Residuals of 5 N on a trace whose noise is 0.01 N: a local minimum or a model that cannot reach the
    target is said so, and no interval is printed; at the noise the intervals are given."""
    from author.fit.analysis import analyse, target_noise_N
    from author.fit.report import format_text, summary

    far = _synthetic_trace_result(5.0)
    assert target_noise_N(far.problem) == pytest.approx(0.01, rel=0.3)
    analysis = analyse(far)
    assert any("local minimum" in w for w in analysis.warnings)
    assert all(math.isnan(p.stderr) for p in analysis.params)
    assert "not shown" in format_text(far, analysis)
    json.dumps(summary(far, analysis), allow_nan=False)
    near = analyse(_synthetic_trace_result(0.01))
    assert not any("local minimum" in w for w in near.warnings)
    assert all(math.isfinite(p.stderr) and p.stderr > 0 for p in near.params)
    assert np.all(np.abs(near.correlation) <= 1.0)


def test_sync_geometry_makes_impossible_designs_invalid():
    """A fitted design with its dog teeth at 8.95 mm beyond an end stop at 5.41 mm, and other impossible orders,
    are invalid, naming the field; the library's physical profiles are valid."""
    from author.fit.recovery import LIBRARY_PHYSICAL
    from profiles.model import sync_geometry_problems

    for name in LIBRARY_PHYSICAL:
        assert sync_geometry_problems(resolve_profile(name).parameters) == [], name
    base = resolve_profile("fwd-midsize")
    for updates, field in (
        ({"sync.dog_travel": 0.00895, "sync.engaged_travel": 0.00541}, "sync.engaged_travel"),
        ({"sync.blocker_travel": 0.007, "sync.dog_travel": 0.0065}, "sync.dog_travel"),
        ({"sync.blocker_travel": 0.005}, "sync.dog_travel"),  # dog teeth before the blocker chamfers end
        ({"sync.tooth_thickness": 0.0045}, "sync.tooth_thickness"),  # half the pitch is 3.7 mm
        ({"sync.dog_tip_shape": "flat", "sync.dog_tip_size": 0.0019, "sync.dog_tooth_thickness": 0.0015},
         "sync.dog_tip_size"),
    ):  # fmt: skip
        with pytest.raises(UserError) as err:
            base.with_values(updates)
        assert f"parameters.{field}" in str(err.value), (updates, str(err.value))


@pytest.mark.parametrize("blocker_mm", [1.5, 3.0, 5.0, 7.0])
@pytest.mark.parametrize("dog_mm", [4.0, 6.1, 8.0, 11.0])
def test_sync_geometry_order_of_travels(blocker_mm, dog_mm):
    """Valid exactly when blocker < dog (past the chamfers) and the dog chamfers end before the end stop."""
    from profiles.model import sync_geometry_problems

    p = dict(resolve_profile("fwd-midsize").parameters)
    p["sync.blocker_travel"], p["sync.dog_travel"] = blocker_mm * 1e-3, dog_mm * 1e-3
    ring_through = p["sync.blocker_travel"] + float(p["sync.tooth_thickness"]) / math.tan(
        float(p["sync.chamfer_angle"])
    )
    dog_through = p["sync.dog_travel"] + float(p["sync.dog_tooth_thickness"]) / math.tan(
        float(p["sync.dog_chamfer_angle"])
    )
    ok = ring_through < p["sync.dog_travel"] and dog_through < float(p["sync.engaged_travel"])
    assert (sync_geometry_problems(p) == []) == ok


def test_rig_recording_csv_is_a_trace_target(tmp_path):
    """A recorder CSV (`seq, time_s, x_m, load_x_N, ...`) reads as knob position and force without renaming;
    a file with neither set of names names what it has."""
    from author.fit.targets import read_trace
    from physics.errors import TraceError

    t = np.arange(0.0, 0.05, 1e-3)
    rows = "\n".join(f"{i},{ti + 12.5},{0.001 * i},{2.0 * i},0.0" for i, ti in enumerate(t))
    (tmp_path / "run.csv").write_text("seq,time_s,x_m,load_x_N,y_m\n" + rows + "\n")
    tr = read_trace(str(tmp_path / "run.csv"))
    assert tr["time_s"][0] == 0.0
    np.testing.assert_allclose(tr["knob_position_m"], 0.001 * np.arange(t.size))
    np.testing.assert_allclose(tr["knob_force_N"], 2.0 * np.arange(t.size))
    (tmp_path / "bad.csv").write_text("time_s,pos\n0,1\n1,2\n")
    with pytest.raises(TraceError, match="missing column knob_position_m"):
        read_trace(str(tmp_path / "bad.csv"))
    (tmp_path / "nan.csv").write_text("time_s,x_m,load_x_N\n0,0,1\n0.1,nan,2\n")
    with pytest.raises(TraceError, match="non-finite knob_position_m"):
        read_trace(str(tmp_path / "nan.csv"))


def test_rig_recording_is_cut_to_its_last_shift_one_row_per_feedback_sample(tmp_path):
    """A `rig --log` CSV of a whole session (neutral, 1, N, 2) reads as its last shift only, from just before the
    knob leaves gear 1 to after gear 2 engages; a tick that repeated stale feedback is dropped and every row sits
    at the time its feedback was sampled; a fit of another shift names the recorded one."""
    from author.fit.problem import build_problem
    from author.fit.targets import Target, read_trace
    from author.fit.transforms import resolve_free
    from physics.errors import LossError
    from profiles import resolve_profile

    t = np.arange(0.0, 3.0, 1e-3)
    gear = np.where(t < 0.5, 0, np.where(t < 1.5, 1, np.where(t < 2.0, 0, 2)))
    x = np.interp(t, [0, 0.4, 0.5, 1.4, 1.45, 2.0, 2.2, 3.0], [0, 0, -0.057, -0.057, -0.05, 0.03, 0.057, 0.057])
    age = np.zeros_like(t)
    age[0] = np.inf  # no feedback yet
    age[1700] = 0.6e-3  # a tick that found no new frame: the previous one, 0.6 ms old
    x[1700] = x[1699]
    t_tick = t.copy()
    t_tick[1699] += 0.4e-3  # the previous tick ran 0.4 ms late: its feedback is that frame
    rows = "\n".join(
        f"{ti:.6f},{xi:.9g},{2.0 * xi},{gi},{460.0},{ai}" for ti, xi, gi, ai in zip(t_tick, x, gear, age, strict=True)
    )
    path = tmp_path / "run.csv"
    path.write_text("time_s,x_m,load_x_N,gear,countershaft_speed_rad_s,feedback_age_s\n" + rows + "\n")
    tr = read_trace(str(path))
    assert tr["gear"][0] == 1 and tr["gear"][-1] == 2 and np.all(np.isin(tr["gear"], (0, 1, 2)))
    assert tr["knob_position_m"][0] == pytest.approx(-0.057)  # at rest in gear 1
    # from PRE_ROLL_S before the knob leaves rest (1.4 s) to SETTLE_S after gear 2 engages (2.0 s)
    assert tr["time_s"][-1] == pytest.approx((2.0 + 0.15) - (1.4 - 0.02), abs=2e-3)
    assert np.all(np.diff(tr["time_s"]) > 0.5e-3)
    moving = np.abs(np.diff(tr["knob_position_m"])) > 0
    assert moving[np.flatnonzero(moving)[0] : np.flatnonzero(moving)[-1]].all()  # no stale repeat while moving
    start = resolve_profile("fwd-midsize")
    target = Target("run.csv", trace=tr)
    free = resolve_free(start.kind, ["linkage.stiffness"])
    with pytest.raises(LossError, match="last shift is gear 1 to 2.*simulates 2-3"):
        build_problem(start, [target], free, shift="2-3")
    problem = build_problem(start, [target], free)
    assert float(problem.setups[0].sim.operating["operating.shift_speed"]) == pytest.approx(460.0)


def test_rig_recording_with_lost_feedback_in_its_shift_is_refused(tmp_path):
    """A rig recording whose last shift lacks the drive's feedback for 26 ms (the loop or the actuator stalled)
    is no fit target: one line naming the gap and where it is; a gap of that size before the shift is cut away."""
    from author.fit.targets import read_trace

    t = np.arange(3000) * 1e-3
    gear = np.where(t < 0.5, 0, np.where(t < 1.5, 1, np.where(t < 2.0, 0, 2)))
    x = np.interp(t, [0, 0.4, 0.5, 1.4, 2.0, 2.2, 3.0], [0, 0, -0.057, -0.057, 0.03, 0.057, 0.057])

    def recording(lost: slice) -> str:
        age = np.zeros(t.size)
        age[lost] = t[lost] - t[lost.start - 1]  # ticks that repeat the last frame before the stall
        rows = "\n".join(
            f"{ti:.6f},{xi:.9g},{2.0 * xi},{gi},460.0,{ai:.6f}" for ti, xi, gi, ai in zip(t, x, gear, age, strict=True)
        )
        path = tmp_path / f"run-{lost.start}.csv"
        path.write_text("time_s,x_m,load_x_N,gear,countershaft_speed_rad_s,feedback_age_s\n" + rows + "\n")
        return str(path)

    assert read_trace(recording(slice(800, 825)))["gear"][0] == 1  # in gear 1, before the shift
    with pytest.raises(UserError, match=r"no sample for 26\.0 ms \(at 0\.3[0-9]* s of it; at most 10 ms\)"):
        read_trace(recording(slice(1700, 1725)))
    assert _error([recording(slice(1700, 1725)), "--start", "fwd-midsize", "--out", str(tmp_path / "f.json")])


@pytest.mark.parametrize("suffix", ["csv", "mf4"])
def test_shiftfeel_record_files_are_cut_to_their_last_shift(tmp_path, suffix):
    """What `shiftfeel record` writes (wire telemetry: `gear` a code with unit "1" in MF4) reads as its last
    shift, 1-2, in both formats."""
    from author.fit.targets import read_trace
    from author.rig_client.recording import write_telemetry
    from profiles.wire.telemetry import empty_telemetry

    t = np.arange(3000) * 1e-3
    rec = empty_telemetry(t.size)
    rec["seq"], rec["time_s"] = np.arange(t.size), 100.0 + t
    rec["gear"] = np.where(t < 0.5, 0, np.where(t < 1.5, 1, np.where(t < 2.0, 0, 2)))
    rec["x_m"] = np.interp(t, [0, 0.4, 0.5, 1.4, 2.0, 2.2, 3.0], [0, 0, -0.057, -0.057, 0.03, 0.057, 0.057])
    rec["load_x_N"] = 2.0 * rec["x_m"]
    write_telemetry(rec, tmp_path / f"run.{suffix}", "rig-1")
    tr = read_trace(str(tmp_path / f"run.{suffix}"))
    assert tr["gear"][0] == 1 and tr["gear"][-1] == 2
    assert tr["time_s"][-1] == pytest.approx((2.0 + 0.15) - (1.4 - 0.02), abs=2e-3)
    np.testing.assert_allclose(tr["knob_force_N"], 2.0 * tr["knob_position_m"])


@pytest.mark.slow
def test_population_fit_does_not_depend_on_the_last_bits():
    """The first battery case of fwd-midsize fitted as the user's fit runs (the default basin stage) from the
    library start and from a start moved by 1e-12 of each free value: every fitted value agrees within 0.5 % (exact
    forward-mode tangents of this shift reach 1e20 and more, and a 1e-8 change moves the force by several N after
    release); both fits make as many runs of the basin stage."""
    from author.fit.recovery import draw_cases, fit_case

    case = draw_cases("fwd-midsize", 1)[0]
    a = fit_case(case)
    b = fit_case(case, z_jitter=1e-12)
    for name in case.names:
        assert b.fitted[name] == pytest.approx(a.fitted[name], rel=0.005), name
    assert len(a.runs) >= 2 and len(b.runs) == len(a.runs)  # the basin stage ran, with as many runs
    assert a.simulations > 0 and math.isfinite(a.loss)


@pytest.mark.slow
def test_a_fit_never_ends_worse_on_its_final_objective_than_its_start():
    """A stage that leads away from the final objective's minimum (the first fwd-midsize battery case's trace)
    before a final problem whose target is the start profile's own trace (its loss lowest near the start), one
    step each: the final stage runs from the lowest point on its own objective, here the start, and ends no
    higher than there. Before, it ran on from the stage's end and ended there above the start."""
    import dataclasses

    from author.fit import analyse, run_fit, summary
    from author.fit.population import population_residuals
    from author.fit.recovery import PHASES, case_problem, case_trace, draw_cases
    from author.fit.report import format_text
    from physics.phases import phase_grid

    case = draw_cases("fwd-midsize", 1)[0]
    unchanged = dataclasses.replace(case, factors=tuple((n, 1.0) for n in case.names))
    start = resolve_profile(case.profile)

    def problem(c):
        return case_problem(c, case_trace(c)[0], start, phase_grid(PHASES), True)

    away, final = problem(case), problem(unchanged)
    result = run_fit(final, stages=[away], max_iterations=1, progress=False, method="population", search="none")
    r0 = population_residuals(result.problem, result.z0[None, :])[0]
    assert result.lm.initial_loss == pytest.approx(float(r0 @ r0), rel=1e-9)  # the final objective at the start
    assert result.lm.loss <= result.lm.initial_loss
    assert result.lm.final_from == "the start"
    analysis = analyse(result)
    assert summary(result, analysis)["final_stage_from"] == "the start"
    assert "the final stage ran from the start" in format_text(result, analysis)
    r = population_residuals(result.problem, result.lm.z[None, :])[0]
    assert float(r @ r) == pytest.approx(result.lm.loss, rel=1e-9)


@pytest.mark.slow
def test_multistart_fit_keeps_the_run_of_lowest_loss():
    """`run_fit(search="multistart")` on a fwd-midsize battery case (the battery's compiled simulation, one step
    a stage): it runs from the library start and from the best `MULTISTART_RUNS - 1` others of its batch, and
    returns the end of lowest loss on its own final (phase-spread weighted) objective."""
    from author.fit import run_fit
    from author.fit.population import MULTISTART_RUNS, population_residuals
    from author.fit.recovery import DURATION_S, PHASES, case_problem, case_trace, draw_cases
    from physics.phases import phase_grid

    case = draw_cases("fwd-midsize", 6)[5]
    cols, _ = case_trace(case, DURATION_S)
    problem = case_problem(case, cols, resolve_profile(case.profile), phase_grid(PHASES), True)
    result = run_fit(
        problem, stages=[problem], max_iterations=1, progress=False, method="population", search="multistart"
    )
    ends = result.lm.run_ends
    assert len(ends) == MULTISTART_RUNS and all(math.isfinite(loss) for _, loss in ends)
    k = int(np.argmin([loss for _, loss in ends]))
    assert np.array_equal(result.lm.z, ends[k][0]) and result.lm.loss == ends[k][1]
    assert len({loss for _, loss in ends}) > 1  # the runs end apart: the choice is a real one
    r = population_residuals(result.problem, result.lm.z[None, :])[0]
    assert float(r @ r) == pytest.approx(result.lm.loss, rel=1e-6)  # on the objective the fit reports
    assert result.simulations > MULTISTART_RUNS * problem.shifts_per_evaluation


BASIN_KW = dict(max_iterations=1, progress=False, method="population")


@pytest.fixture(scope="session")
def basin_case():
    """`(problem, single)`: a fwd-midsize battery case's problem (the battery's compiled simulation) and its fit by
    one run from the start (`search="single"`, one step a stage)."""
    from author.fit import run_fit
    from author.fit.recovery import DURATION_S, PHASES, case_problem, case_trace, draw_cases
    from physics.phases import phase_grid

    case = draw_cases("fwd-midsize", 6)[5]
    cols, _ = case_trace(case, DURATION_S)
    problem = case_problem(case, cols, resolve_profile(case.profile), phase_grid(PHASES), True)
    return problem, run_fit(problem, search="single", **BASIN_KW, stages=[problem])


@pytest.mark.slow
def test_basins_fit_runs_from_the_start_first_and_keeps_the_lowest_end(basin_case):
    """The population fit's default global stage, the basins (`run_fit` without `search`), on a fwd-midsize
    battery case (one step a stage): the library start's run first and whole (its end is the single fit's to the
    last digit), then runs from distinct screened basins; the fit returns the end of lowest loss on its own final
    objective, abandoned runs (infinite loss) never, and counts the screen's simulations."""
    from author.fit import analyse, run_fit, summary
    from author.fit.basins import BASIN_RUNS, SCREEN_PER_DIM
    from author.fit.population import population_residuals
    from author.fit.report import format_text

    problem, single = basin_case
    result = run_fit(problem, stages=[problem], **BASIN_KW)
    assert result.search == "basins" and single.search == "single" and single.runs == 1
    ends = result.lm.run_ends
    assert 2 <= len(ends) == result.runs <= 1 + BASIN_RUNS
    assert np.array_equal(ends[0][0], single.lm.z) and ends[0][1] == single.lm.loss
    finite = [loss for _, loss in ends if math.isfinite(loss)]
    assert result.lm.loss == min(finite) <= single.lm.loss
    k = [loss for _, loss in ends].index(result.lm.loss)
    assert np.array_equal(result.lm.z, ends[k][0])
    r = population_residuals(result.problem, result.lm.z[None, :])[0]
    assert float(r @ r) == pytest.approx(result.lm.loss, rel=1e-6)  # on the objective the fit reports
    screen = SCREEN_PER_DIM * len(problem.transform.free) * problem.shifts_per_evaluation
    assert result.simulations > single.simulations + screen
    analysis = analyse(result)
    assert f"search basins: {result.runs} runs (the start's first) ended at loss" in format_text(result, analysis)
    data = summary(result, analysis)
    assert data["search"] == "basins" and data["runs"] == result.runs == len(data["run_losses"])
    assert "search single: one run from the start" in format_text(single, analyse(single))


@pytest.mark.slow
def test_ctrl_c_in_the_basin_stage_keeps_the_lowest_end_of_the_runs_so_far(basin_case, monkeypatch):
    """Ctrl-C in the basin stage (one step a stage): in the second run's optimiser, the fit ends interrupted at
    the lower of the first run's end and the second's best point; before the second run has a point (in its
    search), at the first run's end; in the screen, before any run, at the start. Before, a Ctrl-C outside an
    optimiser ended the fit without a result."""
    from author.fit import analyse, basins, fitting, run_fit
    from author.fit.report import format_text

    problem, single = basin_case
    first_run = single.lm.iterations

    def stop_in_run_2(it: int, loss: float, damping: float) -> None:
        if it > first_run:  # iterations are numbered on across the runs
            raise KeyboardInterrupt

    result = run_fit(problem, stages=[problem], on_iteration=stop_in_run_2, **BASIN_KW)
    assert result.lm.interrupted and result.lm.stop_reason == "interrupted" and result.runs == 2
    ends = result.lm.run_ends
    assert np.array_equal(ends[0][0], single.lm.z)
    assert result.lm.loss == min(loss for _, loss in ends) <= single.lm.loss

    calls = []
    real = fitting._fit_from

    def stop_before_run_2(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(fitting, "_fit_from", stop_before_run_2)
    result = run_fit(problem, stages=[problem], **BASIN_KW)
    assert result.lm.interrupted and result.runs == 1
    assert np.array_equal(result.lm.z, single.lm.z) and result.lm.loss == single.lm.loss
    assert "search basins: 1 run (the start's) ended at loss" in format_text(result, analyse(result))

    def stop_in_screen(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(basins, "screen_search", stop_in_screen)
    result = run_fit(problem, stages=[problem], **BASIN_KW)
    assert result.lm.interrupted and result.lm.iterations == 0
    assert np.array_equal(result.lm.z, result.z0) and math.isfinite(result.lm.loss)


def test_a_stop_in_the_polish_ends_the_fit_there_with_its_best_point(basin_case, monkeypatch):
    """The polish's optimisers (`coarse_to_fine` and the runs after its searches) report their steps to
    `on_iteration` under the fit's own iteration count, so a UI shows the loss and its Stop (a KeyboardInterrupt
    raised there) ends the fit in the first coarse run, interrupted, at the lower of that run's start and its
    best point. Before, the polish ran without `on_iteration` and a Stop waited for all of it."""
    from author.fit import population, run_fit

    problem, _ = basin_case
    real = population.population_lm
    coarse: list[bool] = []  # per optimiser run started: its differences coarser than REL_STEP
    coarse_runs = []

    def recording(*args, rel_step: float = population.REL_STEP, **kwargs):
        coarse.append(rel_step != population.REL_STEP)
        out = real(*args, rel_step=rel_step, **kwargs)
        if coarse[-1]:
            coarse_runs.append(out)
        return out

    heard: list[int] = []

    def stop_in_polish(it: int, loss: float, damping: float) -> None:
        if coarse and coarse[-1]:
            heard.append(it)
            raise KeyboardInterrupt

    monkeypatch.setattr(population, "population_lm", recording)
    result = run_fit(problem, search="single", on_iteration=stop_in_polish, stages=[problem], **BASIN_KW)
    assert result.lm.interrupted and result.lm.stop_reason == "interrupted"
    assert coarse.count(True) == 1 and coarse[-1] and len(heard) == 1  # nothing ran after the Stop
    (run,) = coarse_runs
    assert result.lm.loss == min(run.initial_loss, run.loss)
    # the polish reports under the count the fit had when it began (the interrupted run's one step counted when
    # that run is kept)
    assert heard[0] <= result.lm.iterations <= heard[0] + 1


@pytest.mark.slow
def test_the_studios_trace_fit_runs_the_basin_stage_within_the_iterations_it_announces(basin_case):
    """The studio's Fit tab on an uploaded trace (`fit_worker` as the panel runs it, one step a stage): the
    population fit with the default basin stage, the same runs as `run_fit` without `search`, and every iteration
    it reports within the total it announces for its progress bar (the runs' iterations numbered on)."""
    from author.fit.recovery import DURATION_S, case_trace, draw_cases
    from author.fit.targets import Target
    from author.studio.fit_worker import FitJob, fit_problem, run_fit_job
    from author.studio.simulation import SimSettings

    case = draw_cases("fwd-midsize", 6)[5]
    cols, _ = case_trace(case, DURATION_S)
    settings = SimSettings(duration_s=DURATION_S)
    job = FitJob(resolve_profile(case.profile), Target(case.label, trace=cols), tuple(case.names), settings, 1)
    problem, population = fit_problem(job)
    assert population
    seen: list[tuple[int, int]] = []
    outcome = run_fit_job(job, problem, population, lambda it, total, loss, damping: seen.append((it, total)))
    result = outcome.result
    assert result.search == "basins" and result.runs >= 2 and not result.lm.interrupted
    assert seen and all(0 < it <= total for it, total in seen)
    assert max(it for it, _ in seen) > basin_case[1].lm.iterations  # a later run's iterations numbered on
    assert result.lm.loss == min(loss for _, loss in result.lm.run_ends)


def test_the_basins_are_the_default_search_of_physical_trace_fits_only():
    """`defaults`: a physical start fitted to traces takes the population fit with the basin stage; a profile
    target or a behavioural start the exact fit, one run, where a global stage is refused naming it; the CLI's
    `--search` offers the stages a user chooses from."""
    from types import SimpleNamespace

    from author.commands import fit as fit_command
    from author.fit.defaults import SEARCHES, default_method, default_search, resolve_search
    from physics.errors import UsageError

    trace, profile = SimpleNamespace(is_profile=False), SimpleNamespace(is_profile=True)
    assert default_method("physical", [trace]) == "population"
    assert default_method("physical", [trace, profile]) == "exact"
    assert default_method("behavioural", [trace]) == "exact"
    assert default_search("population", "physical", [trace]) == "basins"
    assert resolve_search("population", None, "physical", [trace]) == "basins"
    # a population fit asked for where it is not the default (feel to design, a behavioural start): one run
    assert resolve_search("population", None, "physical", [profile]) == "single"
    assert resolve_search("population", None, "behavioural", [trace]) == "single"
    assert resolve_search("exact", None, "physical", [profile]) == "single"
    assert resolve_search("population", "single", "physical", [trace]) == "single"
    with pytest.raises(UsageError, match="--search basins applies to --method population only"):
        resolve_search("exact", "basins", "physical", [profile])
    assert fit_command.SEARCHES == SEARCHES


@pytest.mark.slow
def test_cli_multistart_reports_every_run_and_keeps_the_lowest(tmp_path, capsys):
    """`shiftfeel fit run.csv --start fwd-midsize --search multistart`: the search and the runs' final losses in
    the JSON, the lowest of them the fit's."""
    from author.fit.population import MULTISTART_RUNS
    from author.fit.recovery import case_trace, draw_cases

    case = draw_cases("fwd-midsize", 6)[5]
    cols, _ = case_trace(case)
    rows = "\n".join(f"{t:.6f},{x:.9g},{f:.9g}" for t, x, f in zip(*cols.values(), strict=True))
    (tmp_path / "run.csv").write_text("time_s,x_m,load_x_N\n" + rows + "\n")
    argv = [str(tmp_path / "run.csv"), "--start", "fwd-midsize", "--free", ",".join(case.names)]
    argv += ["--search", "multistart"]
    argv += ["--max-iterations", "1", "--no-progress", "--out", str(tmp_path / "fitted.json")]
    assert _cli([*argv, "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    losses = data["run_losses"]
    assert data["search"] == "multistart" and data["runs"] == MULTISTART_RUNS == len(losses)
    assert data["final_loss"] == min(losses)


@pytest.mark.slow
def test_cli_fits_a_trace_on_a_library_profile_with_the_population_method(tmp_path, capsys):
    """`shiftfeel fit run.csv --start fwd-midsize --free ...` on a rig-recorder style CSV (x_m, load_x_N): the
    population method by default, a valid fitted design, a lower loss, numbers that hold together."""
    from author.fit.recovery import case_trace, draw_cases
    from profiles import load_profile

    case = draw_cases("fwd-midsize", 1)[0]
    cols, _ = case_trace(case)
    cols = {k: np.asarray(v)[:-3] for k, v in cols.items()}  # a length that is not a whole number of windows
    rows = "\n".join(f"{i},{t:.6f},{x:.9g},{f:.9g}" for i, (t, x, f) in enumerate(zip(*cols.values(), strict=True)))
    (tmp_path / "run.csv").write_text("seq,time_s,x_m,load_x_N\n" + rows + "\n")
    out = tmp_path / "fitted.json"
    argv = [str(tmp_path / "run.csv"), "--start", "fwd-midsize", "--free", ",".join(case.names), "--out", str(out)]
    code = _cli([*argv, "--max-iterations", "3", "--terms", "time=1,impulse=1", "--no-progress", "--json"])
    assert code == 0
    data = json.loads(capsys.readouterr().out)
    assert data["final_loss"] < data["initial_loss"]
    # two stages, the coarse-to-fine runs (two coarse, one fine) and at most two polish runs, each of 3 steps
    assert 1 <= data["iterations"] <= 3 * 7
    assert data["simulations"] > 0
    load_profile(out)
    for name, p in data["params"].items():
        assert p["lower"] <= p["fitted"] <= p["upper"], name
        assert p["stderr"] is None or p["stderr"] > 0, name
