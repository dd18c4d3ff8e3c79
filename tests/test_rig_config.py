"""The rig configuration, the `shiftfeel rig` argument checks and the signal recorder (no processes)."""

from __future__ import annotations

import argparse

import numpy as np
import pytest

from profiles import UserError, resolve_profile, wire
from runtime import rig_cli
from runtime.config import EXAMPLE_CONFIG, ConfigError, load_config
from runtime.shm import TELEMETRY_BASE, TELEMETRY_COLUMNS, TELEMETRY_WIDTH
from runtime.supervisor import Rig, RigError, SignalRecorder, split_logs, to_wire, unit_of


def test_example_config_loads_and_command_line_wins():
    cfg = load_config(EXAMPLE_CONFIG, {"loop.rate_hz": 500, "can.channel": "can1", "can.bitrate": None})
    assert cfg.loop.rate_hz == 500.0 and cfg.loop.period_s == pytest.approx(2e-3)
    assert (cfg.can.interface, cfg.can.channel, cfg.can.bitrate) == ("socketcan", "can1", 1_000_000)
    assert cfg.select.max_force_N == 150.0 and cfg.shift.max_force_N == 200.0
    assert cfg.to_dict()["safety"]["feedback_timeout_s"] == 0.05


def test_defaults_have_no_can_bus():
    cfg = load_config()
    assert not cfg.can.complete
    with pytest.raises(RigError, match="no CAN bus configured: give --can-interface"):
        Rig(cfg, resolve_profile("fwd-midsize"))


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[loop]\nrate_hz = 0\n", "rig.toml: loop.rate_hz: value 0 is outside [50, 10000]"),
        ("[loop]\nrate = 1000\n", "rig.toml: loop.rate: unknown setting (did you mean loop.rate_hz?)"),
        ("[shift]\nmax_force_N = 400\n", "rig.toml: shift.max_force_N: value 400 is outside [0, 327]"),
        ("[can]\nbitrate = 'fast'\n", "rig.toml: can.bitrate: expected a bit rate"),
        ("[loop]\nlock_memory = 1\n", "rig.toml: loop.lock_memory: expected true or false"),
        ("drive_mode = 'torque'\n", "rig.toml: drive_mode: 'torque' is not one of impedance, force"),
        ("[loop\n", "rig.toml: not valid TOML"),
        ("[motor]\nx = 1\n", "rig.toml: motor: unknown section"),
        ("[safety]\nfeedback_timeout_s = 0.0015\n", "feedback_timeout_s: value 0.0015 is outside"),
        ("[loop]\nrate_hz = 100\n[safety]\nfeedback_timeout_s = 0.01\n", "shorter than two ticks at 100 Hz"),
    ],
)
def test_bad_config_values_name_the_key(tmp_path, text, message):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_missing_config_file():
    with pytest.raises(ConfigError, match="--config /nonexistent.toml: no such file"):
        load_config("/nonexistent.toml")


def _args(*argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    rig_cli.add_parser(p.add_subparsers(dest="command"), "rig")
    return p.parse_args(["rig", *argv])


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ((), "no CAN bus configured"),
        (("--virtual", "--can-channel", "can0"), "leave out --can-interface"),
        (("--driver", "N-1"), "add --virtual"),
        (("--virtual", "--driver", "N-1-9"), "token 3 '9' is not a gear"),
        (("--virtual", "--duration", "-1"), "--duration -1.0: must be a positive"),
        (("--virtual", "--log", "out.txt"), "unknown suffix .txt"),
        (("--virtual", "--profile", "no-such-profile"), "no such file and no library profile"),
        (("--can-interface", "nosuchbus", "--can-channel", "x", "--rate-hz", "20"), "loop.rate_hz: value 20"),
    ],
)
def test_cli_refuses_bad_arguments_in_one_line(argv, message):
    with pytest.raises(UserError) as e:
        rig_cli.run(_args(*argv))
    assert message in str(e.value)


def test_split_logs_and_units():
    logs = split_logs(["a.mf4", "b.CSV", "c.blf"])
    assert [p.name for p in logs.signals] == ["a.mf4", "b.CSV"] and logs.raw_can == "c.blf"
    with pytest.raises(RigError, match="only one raw CAN recording"):
        split_logs(["a.blf", "b.asc"])
    assert [unit_of(n) for n in ("x_m", "vx_m_s", "cmd_shift_stiffness_N_per_m", "slip_speed_rad_s", "gear")] == [
        "m", "m/s", "N/m", "rad/s", ""]  # fmt: skip


def _rows(n: int) -> np.ndarray:
    data = np.zeros((n, TELEMETRY_WIDTH))
    data[:, TELEMETRY_COLUMNS["t_s"]] = 100.0 + np.arange(n) * 1e-3
    data[:, TELEMETRY_COLUMNS["x_m"]] = np.linspace(0, 0.05, n)
    data[:, TELEMETRY_COLUMNS["gear"]] = 2
    data[:, len(TELEMETRY_BASE)] = 7.5  # first signal column
    return data


@pytest.mark.parametrize("suffix", [".csv", ".mf4"])
def test_signal_recorder_writes_every_column(tmp_path, suffix):
    names = TELEMETRY_BASE + ("sleeve_position_m",)
    path = tmp_path / f"rec{suffix}"
    rec = SignalRecorder(path, names)
    rec.add(_rows(10)[:, : len(names)])
    rec.add(_rows(5)[:, : len(names)])
    rec.close()
    if suffix == ".csv":
        data = np.genfromtxt(path, delimiter=",", names=True)
        assert len(data) == 15 and data["time_s"][0] == 0.0 and data["sleeve_position_m"][0] == 7.5
    else:
        from asammdf import MDF

        with MDF(path) as mdf:
            sig = mdf.get("x_m")
            assert len(sig.samples) == 15 and sig.unit == "m"
            assert mdf.get("sleeve_position_m").samples[0] == 7.5


def test_telemetry_to_wire_records():
    data = _rows(4)
    index = {"sleeve_position_m": len(TELEMETRY_BASE)}
    out = to_wire(np.arange(4), data, index)
    assert out.dtype == wire.TELEMETRY_DTYPE
    assert list(out["seq"]) == [0, 1, 2, 3] and np.all(out["gear"] == 2) and np.all(out["sleeve_m"] == 7.5)
    assert np.all(np.isnan(out["slip_rad_s"]))
    assert len(wire.decode_telemetry(wire.encode_telemetry(out))) == 4
