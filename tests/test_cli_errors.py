"""Every subcommand with bad gears, shifts, files and values: one `error:` line, no traceback, the right exit.

The CLI runs in-process (`author.cli.main` with argv); nothing here opens a Zenoh session or starts a rig: every
case fails in the command's checks before that. Usage errors (argparse's own, a bad option value, an option
that needs another) exit 2, an invalid profile or missing profile file 2, other user errors 1.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from author import cli

MEASURED = str(Path(__file__).resolve().parents[1] / "examples" / "measured.csv")  # the README's synthetic trace


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli")
    (d / "garbage.json").write_bytes(b"\x00\xff{not json")
    (d / "empty.csv").write_text("")
    (d / "words.csv").write_text("time_s,knob_position_m\n0,abc\n0.001,0\n")
    (d / "backwards.csv").write_text("time_s,knob_position_m\n0.1,0\n0.0,0.001\n")
    (d / "nocols.csv").write_text("a,b\n1,2\n3,4\n")
    (d / "rig.toml").write_text("[loop]\nrate_hz = 'fast'\n")
    (d / "exists.json").write_text("{}")
    return d


def _cases(d) -> list[tuple[list[str], int, str]]:
    """(argv, exit status, text the error line holds)."""
    missing = str(d / "nothere.json")
    return [
        # simulate: gears, shifts, manoeuvres, files, values, option pairs
        (["simulate", "fwd-midsize", "--shift", "5-6"], 2, "the gate has no gear 6"),
        (["simulate", "fwd-midsize", "--shift", "1-9"], 2, "is not a shift"),
        (["simulate", "fwd-midsize", "--shift", "2-N"], 2, "ends in neutral"),
        (["simulate", "fwd-midsize", "--shift", ""], 2, "is not a shift"),
        (["simulate", "fwd-midsize", "--maneuver", "jump"], 2, "--maneuver 'jump'"),
        (["simulate", "fwd-midsize", "--maneuver", f"position:{d / 'nothere.csv'}"], 1, "no such file"),
        (["simulate", "fwd-midsize", "--maneuver", f"position:{d / 'empty.csv'}"], 1, "empty file"),
        (["simulate", "fwd-midsize", "--maneuver", f"position:{d / 'words.csv'}"], 1, "not a number"),
        (["simulate", "fwd-midsize", "--maneuver", f"position:{d / 'backwards.csv'}"], 1, "not increasing"),
        (["simulate", "fwd-midsize", "--maneuver", f"position:{d / 'nocols.csv'}"], 1, "missing column"),
        (["simulate", "fwd-midsize", "--push-force", "50"], 2, "--push-force applies to --maneuver force"),
        (["simulate", "fwd-midsize", "--maneuver", "force", "--push-force", "-5"], 2, "--push-force -5"),
        (["simulate", "fwd-midsize", "--maneuver", "force", "--push-force", "nan"], 2, "--push-force nan"),
        (["simulate", "fwd-midsize", "--duration", "0"], 2, "--duration 0"),
        (["simulate", "fwd-midsize", "--duration", "inf"], 2, "--duration inf"),
        (["simulate", "fwd-midsize", "--duration", "soon"], 2, "invalid float value"),
        (["simulate", "fwd-midsize", "--phases", "0"], 2, "--phases 0"),
        (["simulate", "fwd-midsize", "--set", "linkage.ratio"], 2, "expected NAME=VALUE"),
        (["simulate", "fwd-midsize", "--set", "linkage.ratio=abc"], 2, "linkage.ratio"),
        (["simulate", "fwd-midsize", "--set", "linkage.ratio=1e9"], 2, "outside"),
        (["simulate", "fwd-midsize", "--set", "nope.x=1"], 2, "nope.x"),
        (["simulate", "fwd-midsize", "--out", str(d / "no" / "dir" / "t.csv")], 2, "--out"),
        (["simulate", "fwd-midsize", "--plot", str(d / "no" / "dir" / "f.png")], 2, "--plot"),
        (["simulate", "fwd-midsize", "--plot", str(d / "f.txt")], 2, "--plot"),
        (["simulate", missing], 2, "no such file"),
        (["simulate", str(d / "garbage.json")], 2, "garbage.json"),
        (["simulate", str(d)], 2, ""),
        (["simulate"], 2, "the following arguments are required"),
        # params, validate, diff, new
        (["params", "nothere"], 2, "no library profile"),
        (["params", "fwd-midsize", "--set", "gate.layout=7+R"], 2, "gate.layout"),
        (["params", "fwd-midsize", "--set", "=3"], 2, "expected NAME=VALUE"),
        (["validate"], 2, "the following arguments are required"),
        (["diff", "fwd-midsize", "crisp-sport", "--shift", "5-6"], 2, "the gate has no gear 6"),
        (["diff", "fwd-midsize", "crisp-sport", "--shift", "x"], 2, "is not a shift"),
        (["diff", "fwd-midsize", missing], 2, "no such file"),
        (["diff", "fwd-midsize", "crisp-sport", "--no-metrics", "--shift", "1-2"], 2, "--shift"),
        (["new", "physical", "--from", "crisp-sport", "-o", str(d / "x.json")], 2, "is a behavioural profile"),
        (["new", "physical", "--from", "nothere", "-o", str(d / "x.json")], 2, "no library profile"),
        (["new", "physical", "--from", "fwd-midsize", "-o", str(d / "x.txt")], 2, "must end in .json"),
        (["new", "physical", "--from", "fwd-midsize", "-o", str(d / "exists.json")], 2, "exists"),
        (["new", "physical", "--from", "fwd-midsize", "-o", str(d / "no" / "x.json")], 2, "no such directory"),
        (["new", "physical", "--from", "fwd-midsize", "-o", str(d / "y.json"), "--id", "Bad Id"], 2, "id"),
        (["new", "wobbly", "--from", "fwd-midsize", "-o", str(d / "x.json")], 2, "invalid choice"),
        # fit, study: the shift and value checks reach them through the shared parsers
        (["fit", "crisp-sport", "--start", "fwd-midsize", "--shift", "5-6", "--out", str(d / "f.json")], 2,
         "the gate has no gear 6"),
        (["fit", str(d / "nothere.csv"), "--start", "fwd-midsize", "--out", str(d / "f.json")], 1, "no such file"),
        (["fit", "crisp-sport", "--start", "fwd-midsize", "--max-iterations", "0", "--out", str(d / "f.json")], 2,
         "--max-iterations 0"),
        (["study", "fwd-midsize", "--monte-carlo", "4", "--shift", "5-6"], 2, "the gate has no gear 6"),
        (["study", "fwd-midsize", "--sweep", "sync.cone_mu=a:b:c"], 2, "--sweep"),
        (["study", "fwd-midsize", "--sensitivity", "--duration", "-1"], 2, "--duration -1"),
        (["study", "fwd-midsize"], 2, "one of the arguments"),
        (["study", "fwd-midsize", "--sensitivity", "--seed", "3"], 2, "--seed applies to --monte-carlo"),
        (["study", "fwd-midsize", "--sweep", "sync.cone_mu=0.1:0.2:3", "--push-force", "90"], 2,
         "--push-force applies to --maneuver force"),
        (["fit", "crisp-sport", "--start", "fwd-midsize", "--push-force", "90", "--out", str(d / "f.json")], 2,
         "--push-force applies to --maneuver force"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--channels", "force=F", "--out", str(d / "f.json")], 2,
         "--channels names MF4 channels: it applies to MF4 trace targets only"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--no-align", "--out", str(d / "f.json")], 2,
         "--no-align skips the metric stage of profile targets with --method exact (--method population here)"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--method", "exact", "--no-align", "--out", str(d / "f.json")],
         2, "(no target is a profile here)"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--terms", "time=1,sync_time_s=1", "--out", str(d / "f.json")],
         2, "--terms sync_time_s: --method population fits the force terms time, travel, impulse only"),
        (["fit", "crisp-sport", "--start", "fwd-midsize", "--search", "basins", "--out", str(d / "f.json")], 2,
         "--search basins applies to --method population only (the method here is exact)"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--method", "exact", "--search", "multistart", "--out",
          str(d / "f.json")], 2, "--search multistart applies to --method population only"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--search", "everywhere", "--out", str(d / "f.json")], 2,
         "--search: invalid choice: 'everywhere'"),
        (["fit", MEASURED, "--start", "fwd-midsize", "--basins", "--out", str(d / "f.json")], 2,
         "unrecognized arguments: --basins"),
        # the Zenoh side: bad values are refused before a session opens
        (["push", missing, "--rig", "r1"], 2, "no such file"),
        (["push", "fwd-midsize", "--rig", "r1", "--timeout", "0"], 2, "--timeout 0"),
        (["push", "fwd-midsize", "--rig", "r1", "--connect", "tcp/127.0.0.1:99999"], 2, "--connect"),
        (["set", "--rig", "r1", "limits.max_force"], 2, "NAME=VALUE"),
        (["record", "--rig", "r1", "--seconds", "-1", "--out", str(d / "r.csv")], 2, "--seconds -1"),
        (["record", "--rig", "r1", "--seconds", "1", "--out", str(d / "r.txt")], 2, "--out"),
        (["record", "--rig", "r1", "--seconds", "1", "--out", str(d / "no" / "r.csv")], 2, "no such directory"),
        (["rigs", "--connect", "udp/nowhere"], 2, "--connect"),
        (["estop", "--rig", "r1", "--timeout", "-3"], 2, "--timeout -3"),
        (["reset", "--rig", "r1", "--timeout", "-3"], 2, "--timeout -3"),
        (["reset", "--rig", "Bad Rig"], 2, "--rig"),
        # the rig and the demo
        (["rig", "--virtual", "--driver", "N-1-6", "--duration", "1"], 2,
         "--driver: driver sequence 'N-1-6': token 3 '6': the gate has no gear 6"),
        (["rig", "--virtual", "--rig-id", "Bad Id"], 2, "--rig-id: rig id 'Bad Id'"),
        (["rig", "--virtual", "--seconds", "3"], 2, "--seconds applies to --self-test"),
        (["rig", "--self-test", "--log", str(d / "x.csv")], 2, "--log: not used by --self-test"),
        (["rig", "--self-test", "--virtual", "--driver", "N-1", "--duration", "5"], 2,
         "--driver, --duration: not used by --self-test"),
        (["rig", "--self-test", "--profile", "rwd-sports"], 2, "--profile: not used by --self-test"),
        (["rig", "--self-test", "--rig-id", "r1", "--listen", "tcp/127.0.0.1:7447"], 2,
         "--rig-id, --listen: not used by --self-test"),
        (["rig", "--seed", "3"], 2, "--seed applies to --virtual"),
        (["rig", "--virtual", "--duration", "-1"], 2, "--duration -1"),
        (["rig", "--profile", missing, "--virtual"], 2, "no such file"),
        (["rig", "--config", str(d / "nothere.toml")], 2, "nothere.toml"),
        (["rig", "--config", str(d / "rig.toml")], 2, "rate_hz"),
        (["rig", "--driver", "N-1"], 2, "--virtual"),
        (["rig", "--virtual", "--driver-force", "40"], 2, "--driver SEQUENCE"),
        (["demo", "--seconds", "-1"], 2, "--seconds -1"),
        (["demo", "--seconds", "20"], 2, "--seconds 20"),
        (["demo", "--profiles", "nothere"], 2, "no library profile"),
        (["demo", "--profiles", ","], 2, "--profiles"),
        (["demo", "--port", "0"], 2, "--port 0"),
        (["demo", "--rig-id", "Bad Id"], 2, "--rig-id: rig id 'Bad Id'"),
        (["author", "--port", "-2"], 2, "--port -2"),
        (["nosuchcommand"], 2, "invalid choice"),
    ]  # fmt: skip


def run_cli(argv: list[str], capsys) -> tuple[int, str, str]:
    try:
        code = cli.main(argv)
    except SystemExit as e:  # argparse
        code = e.code
    except Exception as e:  # noqa: BLE001 (reported as the failure it is, with the other cases)
        code = f"{type(e).__name__} raised: {e}"
    out = capsys.readouterr()
    return code, out.out, out.err


def test_every_subcommand_gives_one_error_line_and_its_exit_status(files, capsys):
    failures = []
    for argv, status, text in _cases(files):
        code, out, err = run_cli(argv, capsys)
        lines = err.strip().splitlines()
        one_line = len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err
        if code != status or not one_line or text not in err:
            failures.append(f"{argv}: exit {code} (want {status}), stderr {err.strip()[-300:]!r}")
    assert not failures, "\n".join(failures)


def test_every_subcommand_is_walked(files):
    walked = {argv[0] for argv, _, _ in _cases(files)}
    assert set(cli.COMMANDS) <= walked, set(cli.COMMANDS) - walked


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.text(max_size=12))
def test_any_shift_text_is_a_shift_or_one_error_line(text):
    from physics.errors import ProfileError
    from physics.simulate import sim_input
    from profiles import resolve_profile

    profile = resolve_profile("fwd-midsize")
    try:
        sim = sim_input(profile, text or None)
    except ProfileError as e:
        assert len(e.problems) == 1 and e.problems[0].field in ("--shift", "operating.shift")
    else:
        assert sim.setup.name.count("-") == 1
