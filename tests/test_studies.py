"""`shiftfeel study`: JAX sensitivities against central differences, Monte Carlo over tooth phase and
tolerances, batched sweeps, and bad input.

The profile is `fwd-midsize` with a well-damped blocker ring (see tests/test_fit.py). Sensitivities are checked
for the metrics up to the synchronizer's release; after the dog teeth engage the trace bifurcates with the
flank the sleeve meets, and derivatives there describe one branch only.
"""

from __future__ import annotations

import argparse
import csv
import json

import numpy as np
import pytest

from physics.errors import UserError
from profiles import resolve_profile

SENS_S = 0.5
SENS_PARAMS = (
    "linkage.ratio",
    "linkage.efficiency",
    "linkage.stiffness",
    "sync.cone_mu",
    "sync.chamfer_angle",
    "gearbox.primary_inertia",
    "sync.presync_force",
    "inner.detent_force",
)
CHECKED_METRICS = ("peak_sync_force_N", "sync_time_s", "sync_impulse_Ns", "detent_out_peak_N", "sync_position_m")
MC_S = 0.55


@pytest.fixture(scope="session")
def damped():
    return resolve_profile("fwd-midsize").with_values({"sync.ring_damping": 0.05}).renamed("study-profile")


def _cli(argv: list[str]) -> int:
    from author.commands import study

    parser = argparse.ArgumentParser(prog="shiftfeel")
    sub = parser.add_subparsers(dest="command", required=True)
    study.add_parser(sub, "study")
    return study.run(parser.parse_args(["study", *argv]))


@pytest.fixture(scope="session")
def profile_file(damped, tmp_path_factory):
    """The damped profile as a file, for the CLI."""
    path = tmp_path_factory.mktemp("study") / "p.json"
    path.write_text(damped.to_json())
    return path


def test_sensitivities_match_central_differences(damped, profile_file, capsys):
    """Elasticities by forward-mode JAX against central differences of the same jitted simulation, within 1 %."""
    import jax.numpy as jnp

    from author.fit.simulation import phase_columns_and_metrics
    from physics.simulate import default_maneuver, setup_arrays, sim_input

    code = _cli(
        [
            str(profile_file),
            "--sensitivity",
            "--params",
            ",".join(SENS_PARAMS),
            "--duration",
            str(SENS_S),
            "--json",
            "--no-progress",
        ]
    )
    assert code == 0
    rows = json.loads(capsys.readouterr().out)["rows"]
    table = {(r["metric"], r["parameter"]): r for r in rows}
    sim = sim_input(damped)
    man = default_maneuver(sim, "robot")
    n = int(round(SENS_S / sim.dt))
    phase = jnp.asarray([float(sim.operating["operating.tooth_phase"])])

    def metrics(name, scale):
        p = dict(sim.params)
        p[name] = sim.params[name] * scale
        _, m = phase_columns_and_metrics(
            sim.kind, p, sim.gate, sim.operating, setup_arrays(sim.setup), man, phase, n, sim.dt, False
        )
        return {k: float(v[0]) for k, v in m.items()}

    h = 1e-6
    checked = 0
    for name in SENS_PARAMS:
        up, down = metrics(name, 1 + h), metrics(name, 1 - h)
        for metric in CHECKED_METRICS:
            row = table[(metric, name)]
            fd = (up[metric] - down[metric]) / (2 * h) / row["metric_value"]
            if abs(fd) < 1e-3:  # no measurable effect: compare absolutely
                assert abs(row["elasticity"] - fd) < 1e-5, (metric, name)
                continue
            assert row["elasticity"] == pytest.approx(fd, rel=0.01), (metric, name, row["elasticity"], fd)
            checked += 1
    assert checked >= 25
    # Sorted per metric by |elasticity|, and the physics reads right: more cone friction, a shorter sync.
    sync = [r for r in rows if r["metric"] == "sync_time_s" and r["shown"] is not None]
    assert [abs(r["shown"]) for r in sync] == sorted((abs(r["shown"]) for r in sync), reverse=True)
    assert table[("sync_time_s", "sync.cone_mu")]["elasticity"] < -0.3
    assert table[("sync_time_s", "gearbox.primary_inertia")]["elasticity"] > 0.3


def test_monte_carlo_over_phase_and_tolerances(profile_file, tmp_path, capsys):
    out = tmp_path / "mc.csv"
    options = f"--monte-carlo 6 --tolerance sync.cone_mu=0.1 --duration {MC_S} --seed 3 --json --no-progress"
    study = [str(profile_file), *options.split()]
    code = _cli([*study, "--out", str(out)])
    assert code == 0
    result = json.loads(capsys.readouterr().out)
    assert result["runs"] == 6
    assert 0.0 <= result["clash_probability"] <= 1.0
    assert set(result["distribution"]["second_load_N"]) == {"mean", "std", "min", "p5", "p50", "p95", "max"}
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    mu = np.array([float(r["sync.cone_mu"]) for r in rows])
    phase = np.array([float(r["operating.tooth_phase"]) for r in rows])
    assert np.all((mu >= 0.09) & (mu <= 0.11)) and np.ptp(mu) > 0
    assert np.all((phase >= 0) & (phase <= 1)) and np.ptp(phase) > 0.2
    # Seeded: the same study gives the same numbers.
    _cli(study)
    assert json.loads(capsys.readouterr().out)["distribution"] == result["distribution"]


def test_sweep_writes_one_row_per_point_and_sync_time_falls_with_cone_friction(profile_file, tmp_path):
    out = tmp_path / "sweep.csv"
    code = _cli(
        [
            str(profile_file),
            "--sweep",
            "sync.cone_mu=0.08:0.12:3",
            "--sweep",
            "operating.shift_speed=250:350:2",
            "--duration",
            str(MC_S),
            "--out",
            str(out),
            "--no-progress",
        ]
    )
    assert code == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 6
    assert sorted({round(float(r["sync.cone_mu"]), 9) for r in rows}) == pytest.approx([0.08, 0.10, 0.12])
    at_250 = sorted(
        (float(r["sync.cone_mu"]), float(r["sync_time_s"])) for r in rows if float(r["operating.shift_speed"]) == 250.0
    )
    times = [t for _, t in at_250]
    assert times[0] > times[1] > times[2] > 0


def _error(argv: list[str]) -> str:
    with pytest.raises(UserError) as info:
        _cli(argv)
    text = str(info.value)
    assert "\n" not in text
    return text


def test_bad_study_input():
    assert "sync.cone_muu" in _error(["fwd-midsize", "--monte-carlo", "4", "--tolerance", "sync.cone_muu=0.1"])
    assert "between 0 and 1" in _error(["fwd-midsize", "--monte-carlo", "4", "--tolerance", "sync.cone_mu=2"])
    assert "NAME=START:STOP:N" in _error(["fwd-midsize", "--sweep", "sync.cone_mu=0.1"])
    assert "a table" in _error(["fwd-midsize", "--sweep", "inner.detent_force=0:1:3"])
    assert "not a model parameter" in _error(["fwd-midsize", "--sweep", "gate.plane_pitch=0.02:0.03:2"])
    assert "--tolerance needs --monte-carlo" in _error(["fwd-midsize", "--sensitivity", "--tolerance", "a=0.1"])
    assert "sync.teeth" in _error(["fwd-midsize", "--sensitivity", "--params", "sync.teeth"])


def test_sensitivity_status_from_the_difference_check():
    """Each entry's status from its tangent and its two central differences: a tangent that agrees with stable
    differences is shown; one that does not gives way to the difference; differences that disagree, or an
    exploding one, are flagged chaotic; a missing metric has no elasticity; without a check nothing is shown."""
    from author.fit.sensitivities import Sensitivity

    profile = resolve_profile("fwd-midsize")
    names = ["linkage.ratio", "sync.cone_mu", "driveline.final_drive"]
    # elasticities (metric value 100 and 10): -2, 0.5, -1.5e6 / nan, 0.1, 6.4e15
    scaled = np.array([[-200.0, 50.0, -1.5e8], [np.nan, 1.0, 6.4e16]])
    fd = np.array([[[-2.05, -2.01], [0.9, 0.91], [-0.3, 0.8]], [[-1.0, -1.02], [0.1, 0.1], [80.0, 81.0]]])
    sens = Sensitivity(("peak_sync_force_N", "release_dip_N"), names, np.array([100.0, 10.0]), scaled, fd)
    assert sens.status().tolist() == [["tangent", "difference", "chaotic"], ["difference", "tangent", "chaotic"]]
    shown = sens.shown()
    assert shown[0, 0] == pytest.approx(-2.0) and shown[0, 1] == pytest.approx(0.91) and np.isnan(shown[0, 2])
    rows = sens.rows(profile)
    first = [r for r in rows if r["metric"] == "peak_sync_force_N"]
    assert [r["parameter"] for r in first] == ["linkage.ratio", "sync.cone_mu", "driveline.final_drive"]
    assert [r["trusted"] for r in first] == [True, False, False]
    missing = Sensitivity(("second_load_N",), names, np.array([np.nan]), np.zeros((1, 3)), np.zeros((1, 3, 2)))
    assert missing.status().tolist() == [["no event"] * 3]
    unchecked = Sensitivity(("peak_sync_force_N",), names, np.array([100.0]), np.ones((1, 3)))
    assert unchecked.status().tolist() == [["unchecked"] * 3] and np.all(np.isnan(unchecked.shown()))


# The shift and the physical parameters of test_sensitivities_match_central_differences: the same compiles
LIBRARY_S = SENS_S
LIBRARY_PARAMS = {
    "physical": SENS_PARAMS,
    "behavioural": ("detent.neutral_force", "presync.force", "sync.impulse", "knob.mass"),
}
CHECK_STEP = 5e-3  # a third step, between the two of FD_STEPS: the check must hold beyond its own steps


@pytest.fixture(scope="session")
def library_sensitivities():
    """Every library profile, as it is: its sensitivity (with the difference check) and an independent central
    difference of each metric at `CHECK_STEP`. One compile per kind (same parameters, steps and lanes)."""
    from author.fit import sensitivities as sens_mod
    from physics.simulate import default_maneuver, setup_arrays, sim_input
    from profiles import library_names

    out = {}
    for name in library_names():
        profile = resolve_profile(name)
        names = LIBRARY_PARAMS[profile.kind]
        sim = sim_input(profile)
        man = default_maneuver(sim, "robot")
        n = int(round(LIBRARY_S / sim.dt))
        sens = sens_mod.sensitivity(profile, sim, man, n, False, names=names, progress=False)
        rows = np.ones((sens_mod.FD_CHUNK, len(names)))
        for j in range(len(names)):
            rows[2 * j, j], rows[2 * j + 1, j] = 1 + CHECK_STEP, 1 - CHECK_STEP
        m = np.asarray(
            sens_mod.scaled_metrics(
                sim.kind,
                names,
                sim.params,
                sim.gate,
                sim.operating,
                setup_arrays(sim.setup),
                man,
                n,
                sim.dt,
                False,
                rows,
            )
        )
        with np.errstate(invalid="ignore", divide="ignore"):
            check = ((m[0 : 2 * len(names) : 2] - m[1 : 2 * len(names) : 2]) / (2 * CHECK_STEP) / sens.values).T
        out[name] = (profile, sens, check)
    return out


def test_library_sensitivities_print_only_numbers_that_hold(library_sensitivities):
    """On every library profile as it is (chattering rings included): every printed elasticity is finite and
    sane, every printed tangent agrees with a central difference at a third step within 10 %, and every
    entry that is not printed is flagged (chaotic or no event), never NaN or 1e16 in a number's place."""
    from author.fit.sensitivities import AGREE_ABS, ELASTICITY_TRUST

    kinds, tangents, differences, chaotic = set(), 0, 0, 0
    for name, (profile, sens, check) in library_sensitivities.items():
        kinds.add(profile.kind)
        rows = sens.rows(profile)
        status = sens.status()
        for r in rows:
            assert r["status"] in ("tangent", "difference", "chaotic", "no event"), (name, r)
            shown = r["shown"]
            if r["status"] in ("chaotic", "no event"):
                assert not np.isfinite(shown), (name, r)
                continue
            assert np.isfinite(shown) and abs(shown) <= ELASTICITY_TRUST, (name, r)
        for i, metric in enumerate(sens.metrics):
            for j, param in enumerate(sens.names):
                if status[i, j] == "tangent":
                    el = sens.elasticity()[i, j]
                    assert abs(el - check[i, j]) <= 0.1 * abs(check[i, j]) + AGREE_ABS, (name, metric, param, el)
                    tangents += 1
                differences += status[i, j] == "difference"
                chaotic += status[i, j] == "chaotic"
    assert kinds == {"physical", "behavioural"}
    # The check decides, both ways: tangents that hold are printed, and the chattering rings give some that
    # do not (printed as differences or flagged).
    assert tangents >= 20 and differences + chaotic >= 5, (tangents, differences, chaotic)


def test_library_sensitivity_cli_flags_instead_of_printing(library_sensitivities, capsys):
    """The CLI text on the default profile: no nan, inf or absurd number; the untrusted entries by name."""
    import re

    code = _cli(
        [
            "fwd-midsize",
            "--sensitivity",
            "--params",
            ",".join(LIBRARY_PARAMS["physical"]),
            "--duration",
            str(LIBRARY_S),
            "--no-progress",
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert not re.search(r"\b(nan|inf|-inf)\b", text, re.I)
    printed = [float(v) for v in re.findall(r"^\s+\S+\s+([+-]\d+\.\d+)", text, re.M)]
    assert printed and all(abs(v) <= 50 for v in printed)
    _, sens, _ = library_sensitivities["fwd-midsize"]
    if np.any(sens.status() == "chaotic"):
        assert "chaotic: not a number" in text
    if np.any(sens.status() == "difference"):
        assert "central difference: the tangent is not stable" in text
