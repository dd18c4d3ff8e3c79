"""The rig configuration, the `shiftfeel rig` argument checks and the signal recorder (no processes)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from physics.errors import ConfigError, RigError, UserError
from profiles import resolve_profile, wire
from runtime import rig_cli
from runtime.config import EXAMPLE_CONFIG, load_config
from runtime.rig_report import to_wire
from runtime.shm import TELEMETRY_BASE, TELEMETRY_COLUMNS, TELEMETRY_SLOT_DTYPE, TELEMETRY_WIDTH
from runtime.shm_segment import RigShm
from runtime.signal_recording import RecordingPump, SignalRecorder, split_logs, unit_of
from runtime.supervisor import Rig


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
        ("[shift]\nmax_force_N = 400\n", "rig.toml: shift.max_force_N: value 400 is outside [0, 327.66]"),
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
    names = ("x_m", "vx_m_s", "cmd_shift_stiffness_N_per_m", "slip_speed_rad_s", "gear")
    assert [unit_of(n) for n in names] == ["m", "m/s", "N/m", "rad/s", ""]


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


@pytest.fixture
def small_ring():
    """A real shared-memory segment whose telemetry ring holds 64 records; `write(n)` appends n rows."""
    shm = RigShm.create(telemetry_capacity=64)
    rec = np.zeros(1, TELEMETRY_SLOT_DTYPE)

    def write(rows: np.ndarray) -> None:
        for row in rows:
            rec["data"][0] = row
            shm.telemetry.write(rec)

    yield shm.telemetry, write
    shm.close()
    shm.unlink()


def test_recording_pump_writes_every_record_and_counts_those_the_ring_overwrote(tmp_path, small_ring):
    ring, write = small_ring
    rows = _rows(150)
    rows[:, TELEMETRY_COLUMNS["tick"]] = np.arange(150)
    path = tmp_path / "rec.csv"
    pump = RecordingPump(ring.read, [SignalRecorder(path, TELEMETRY_BASE)])
    write(rows[:50])
    assert pump.drain() == 50 and pump.lost == 0
    write(rows[50:])  # 100 records into 64 slots: the first 36 of them are gone
    assert pump.drain() == 64 and pump.lost == 36
    pump.close()
    ticks = np.genfromtxt(path, delimiter=",", names=True)["tick"]
    assert list(ticks) == list(range(50)) + list(range(86, 150))


def test_a_recording_that_cannot_be_written_stops_and_says_why(tmp_path, small_ring):
    ring, write = small_ring
    full = tmp_path / "full.mf4"
    full.symlink_to("/dev/full")  # every write: no space left on the device
    pump = RecordingPump(ring.read, [SignalRecorder(full, TELEMETRY_BASE)])
    write(_rows(10))
    pump.close()  # the last drain meets the full disk: recorded as the error, never raised
    assert "No space left on device" in pump.error


def test_telemetry_to_wire_records():
    data = _rows(4)
    index = {"sleeve_position_m": len(TELEMETRY_BASE)}
    out = to_wire(np.arange(4), data, index)
    assert out.dtype == wire.TELEMETRY_DTYPE
    assert list(out["seq"]) == [0, 1, 2, 3] and np.all(out["gear"] == 2) and np.all(out["sleeve_m"] == 7.5)
    assert np.all(np.isnan(out["slip_rad_s"]))
    assert len(wire.decode_telemetry(wire.encode_telemetry(out))) == 4


# ---------------------------------------------------------------------------------------------------- hostile files


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[loop]\ncpu = "²"\n', "rig.toml: loop.cpu: '²' is not auto, none or a CPU index"),
        ('[loop]\ncpu = "٣"\n', "is not auto, none or a CPU index"),
        ("[loop]\nx = [" + "[" * 5000 + "]" * 5000 + "]\n", "rig.toml: not valid TOML: arrays or tables nested"),
        ("[loop]\nmax_catchup_ticks = 99999999999999999999\n", "max_catchup_ticks: value 99999999999999999999 is"),
        ("[loop]\nmax_catchup_ticks = 9007199254740993\n", "loop.max_catchup_ticks: value 9007199254740993 is outside"),
        ("[loop]\nrate_hz = 10000\nspin_s = 0.002\n", "loop.spin_s: 0.002 s is more than 0.5 of the period 0.0001 s"),
        ("[loop]\nrate_hz = 1000\nspin_s = 0.002\n", "loop.spin_s: 0.002 s is more than 0.5 of the period"),
        ("[loop]\nrate_hz = 50\n[safety]\nenable_timeout_s = 0.01\n", "enable_timeout_s: 0.01 s is shorter than two"),
        ('["\\u001b[31m"]\nx = 1\n', "rig.toml: \\x1b[31m: unknown section"),
    ],
)
def test_hostile_config_values_are_one_line(tmp_path, text, message):
    path = tmp_path / "rig.toml"
    path.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_config(path)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_config_files_are_regular_files_read_with_a_cap(tmp_path):
    import os

    fifo = tmp_path / "fifo.toml"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.toml"
    zero.symlink_to("/dev/zero")
    sparse = tmp_path / "sparse.toml"
    with open(sparse, "wb") as f:
        f.truncate(2 * 1024**3)  # 2 GiB, no blocks on disk: refused by its size before a byte is read
    for path, message in (
        (fifo, "a FIFO, not a regular file"),
        (zero, "a character device, not a regular file"),
        (sparse, "2147483648 bytes is larger than the limit of 65536"),
        (tmp_path, "a directory, not a regular file"),
    ):
        with pytest.raises(ConfigError) as e:
            load_config(path)
        assert str(e.value) == f"--config {path}: {message}"
    (tmp_path / "latin1.toml").write_bytes(b"drive_mode = '\xe9'\n")
    with pytest.raises(ConfigError, match="not UTF-8 text"):
        load_config(tmp_path / "latin1.toml")


EXAMPLE_LINES = EXAMPLE_CONFIG.read_text().splitlines()
TOML_VALUES = st.one_of(
    st.integers(-(2**70), 2**70).map(str),
    st.floats(allow_nan=True).map(repr),
    st.text(max_size=8).map(lambda t: json.dumps(t, ensure_ascii=False)),
    st.sampled_from(["true", "false", "[]", "{}", "[1, [2]]", "{a = 1}", "1979-05-27", "0x1f", "1e400", '"²"']),
    st.integers(1, 3000).map(lambda n: "[" * n + "]" * n),
)


@st.composite
def toml_texts(draw) -> str:
    """The example rig file with some lines replaced, values swapped or garbage appended."""
    lines = list(EXAMPLE_LINES)
    for _ in range(draw(st.integers(1, 4))):
        i = draw(st.integers(0, len(lines) - 1))
        key = lines[i].split("=")[0].strip() if "=" in lines[i] else draw(st.sampled_from(["rate_hz", "cpu", "x"]))
        lines[i] = draw(
            st.one_of(
                TOML_VALUES.map(lambda v, key=key: f"{key} = {v}"),
                st.text(max_size=30),
                st.sampled_from(["[loop]", "[can.options]", "[[loop]]", "[shift]", "x.y.z = 1", "[loop.deep]"]),
            )
        )
    return "\n".join(lines) + "\n"


@settings(max_examples=150, deadline=None, database=None, suppress_health_check=list(HealthCheck))
@given(text=toml_texts())
def test_rig_file_loader_fuzz_every_error_is_one_config_error_line(tmp_path_factory, text):
    path = tmp_path_factory.mktemp("toml") / "rig.toml"
    path.write_bytes(text.encode("utf-8", errors="replace"))
    try:
        cfg = load_config(path)
    except ConfigError as e:
        assert str(e) and "\n" not in str(e) and len(str(e)) < 600
        return
    assert cfg.loop.spin_s <= 0.5 * cfg.loop.period_s and 50 <= cfg.loop.rate_hz <= 10_000
