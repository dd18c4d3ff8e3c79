"""The actuator protocol: DBC round trips, end-to-end checks, bad frames, bus opening and raw recording."""

from __future__ import annotations

import math
import time
import uuid

import can
import crccheck
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from physics.errors import BusOpenError, ProtocolError, RecordingError
from runtime.can_codec import (
    COMMAND_SET,
    DRIVE,
    FEEDBACK_SET,
    HOST,
    SATURATED_SIGNALS,
    ActuatorCodec,
    DriveFault,
    DriveMode,
    crc8_sae_j1850,
)
from runtime.can_link import ActuatorLink, CanRecorder, open_bus
from runtime.dbc import DEFAULT_DBC_PATH, protocol_limits
from runtime.interfaces import AxisCommand, DriveStatus

HOST_CODEC = ActuatorCodec(HOST)
DB = HOST_CODEC.db


def _bus_pair() -> tuple[can.BusABC, can.BusABC]:
    channel = f"test-{uuid.uuid4().hex}"
    return (
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
        can.Bus(interface="virtual", channel=channel, ignore_config=True),
    )


def _values_for(message, fraction: float) -> dict[str, float]:
    """Signal values across each signal's range (fraction 0 = minimum, 1 = maximum), CRC and counter aside."""
    values = {}
    for signal in message.signals:
        if signal.name in ("CRC", "AliveCounter"):
            continue
        value = signal.minimum + fraction * (signal.maximum - signal.minimum)
        values[signal.name] = round(value) if signal.conversion.scale == 1 else value
    return values


def _sender_and_receiver(name: str) -> tuple[ActuatorCodec, ActuatorCodec]:
    host, drive = ActuatorCodec(HOST), ActuatorCodec(DRIVE)
    return (host, drive) if HOST in DB.get_message_by_name(name).senders else (drive, host)


def test_crc8_is_sae_j1850() -> None:
    assert crc8_sae_j1850(b"123456789") == 0x4B
    reference = crccheck.crc.Crc8SaeJ1850
    for data in (b"", b"\x00" * 9, bytes(range(9)), b"\xff" * 9):
        assert crc8_sae_j1850(data) == reference.calc(data)


def test_dbc_frames_are_protected_and_bus_load_is_below_60_percent() -> None:
    data_ids = set()
    for message in DB.messages:
        assert message.length == 8 and not message.is_extended_frame
        names = [s.name for s in message.signals]
        assert names[:2] == ["CRC", "AliveCounter"], message.name
        data_ids.add(message.dbc.attributes["E2E_DataID"].value)
    assert len(data_ids) == len(DB.messages)
    # Frames per ms at 1 kHz from the cycle times; event-only messages (Control) are rare.
    per_ms = sum(1.0 / m.cycle_time for m in DB.messages if m.cycle_time)
    nominal_bits = 111  # 8-byte classic frame, 11-bit id, with interframe space, no stuff bits
    assert per_ms * nominal_bits / 1000.0 < 0.60


@pytest.mark.parametrize("name", [m.name for m in DB.messages])
@pytest.mark.parametrize("fraction", [0.0, 0.37, 1.0])
def test_round_trip_of_every_frame(name: str, fraction: float) -> None:
    sender, receiver = _sender_and_receiver(name)
    message = DB.get_message_by_name(name)
    values = _values_for(message, fraction)
    for counter in range(3):
        frame = receiver.decode(sender.encode(name, values))
        assert frame is not None, receiver.bad_frames
        assert frame.name == name and frame.counter == counter
        for signal in message.signals:
            if signal.name in values:
                assert frame.values[signal.name] == pytest.approx(values[signal.name], abs=signal.conversion.scale / 2)
    assert receiver.bad_frames.total == 0


@settings(max_examples=300, deadline=None)
@given(data=st.data())
def test_a_value_is_encoded_exactly_or_refused_never_wrapped(data: st.DataObject) -> None:
    # The codec encodes with strict=False after its own range check: a value outside its signal's DBC range
    # (beyond cantools' tolerance of 1e-6 of a scale step) raises, anything else comes back as sent.
    name = data.draw(st.sampled_from([m.name for m in DB.messages if m.signals[2:]]))
    sender, receiver = _sender_and_receiver(name)
    message = DB.get_message_by_name(name)
    values, fits, expected = {}, True, {}
    for signal in message.signals[2:]:
        step = abs(signal.conversion.scale)
        near = st.floats(signal.minimum - 3 * step, signal.maximum + 3 * step)
        value = values[signal.name] = data.draw(st.one_of(near, st.floats()), label=signal.name)
        expected[signal.name] = value
        if signal.name in SATURATED_SIGNALS and math.isfinite(value):  # references follow the lever: saturated
            expected[signal.name] = min(signal.maximum, max(signal.minimum, value))
            continue
        fits = fits and signal.minimum - step * 1e-6 <= value <= signal.maximum + step * 1e-6
    if not fits:
        with pytest.raises(ProtocolError):
            sender.encode(name, values)
        return
    frame = receiver.decode(sender.encode(name, values))
    assert frame is not None, receiver.bad_frames
    for key, value in expected.items():
        step = abs(message.get_signal_by_name(key).conversion.scale)
        assert frame.values[key] == pytest.approx(value, abs=step * (0.5 + 1e-6))


def test_the_lever_references_are_saturated_never_refused() -> None:
    # Feedback velocity reaches 3.2767 m/s, RefVelocity stops at 3.2766 m/s: the command at that lever speed
    # must still be encodable (else the rig faults with "command not encodable").
    host, drive = ActuatorCodec(HOST), ActuatorCodec(DRIVE)
    fast = {name: _values_for(DB.get_message_by_name(name), 0.5) for name in COMMAND_SET}
    fast["Command_Damping"].update(RefVelocity_Shift=3.2767, RefVelocity_Select=-3.2768 - 1e-3)
    fast["Command_Shift"]["RefPosition"] = 0.2
    frames = [drive.decode(msg) for msg in host.encode_set(fast)]
    assert all(f is not None for f in frames), drive.bad_frames
    damping = frames[2].values
    assert damping["RefVelocity_Shift"] == pytest.approx(3.2766) and damping["RefVelocity_Select"] == -3.2768
    assert frames[0].values["RefPosition"] == pytest.approx(0.131071)
    assert host.saturated == {
        "Command_Damping.RefVelocity_Shift": 1,
        "Command_Damping.RefVelocity_Select": 1,
        "Command_Shift.RefPosition": 1,
    }
    fast["Command_Damping"]["RefVelocity_Shift"] = math.inf
    with pytest.raises(ProtocolError, match="not a finite"):
        host.encode_set(fast)


def test_the_signal_set_must_match_the_dbc() -> None:
    values = _values_for(DB.get_message_by_name("Command_Shift"), 0.5)
    with pytest.raises(ProtocolError, match="Stiffness"):
        HOST_CODEC.encode("Command_Shift", {k: v for k, v in values.items() if k != "Stiffness"})
    with pytest.raises(ProtocolError, match="Extra"):
        HOST_CODEC.encode("Command_Shift", {**values, "Extra": 1.0})


def test_sets_share_one_counter_and_a_bad_value_leaves_counters_alone() -> None:
    host, drive = ActuatorCodec(HOST), ActuatorCodec(DRIVE)
    values = {name: _values_for(DB.get_message_by_name(name), 0.5) for name in COMMAND_SET}
    bad = {**values, "Command_Select": {**values["Command_Select"], "Force": 1000.0}}
    with pytest.raises(ProtocolError, match="Force"):
        host.encode_set(bad)
    with pytest.raises(ProtocolError, match="not a finite"):
        host.encode_set({**values, "Command_Damping": {**values["Command_Damping"], "Damping_Shift": math.nan}})
    for expected in (0, 1):
        frames = [drive.decode(msg) for msg in host.encode_set(values)]
        assert [f.counter for f in frames] == [expected] * 3
    assert drive.bad_frames.total == 0


def _valid_feedback_frame(codec: ActuatorCodec) -> can.Message:
    return codec.encode(FEEDBACK_SET[0], _values_for(DB.get_message_by_name(FEEDBACK_SET[0]), 0.5))


def test_bad_frames_are_counted_and_dropped() -> None:
    drive, host = ActuatorCodec(DRIVE), ActuatorCodec(HOST)
    assert host.decode(_valid_feedback_frame(drive)) is not None  # counter 0, in sync

    corrupt = _valid_feedback_frame(drive)  # counter 1, one bit flipped
    corrupt.data[4] ^= 0x10
    assert host.decode(corrupt) is None and host.bad_frames.crc == 1

    _valid_feedback_frame(drive)  # counter 2: lost on the way
    assert host.decode(_valid_feedback_frame(drive)) is None and host.bad_frames.counter == 1  # 3 after 0
    assert host.decode(_valid_feedback_frame(drive)) is not None  # resynchronised: 4 after 3
    repeated = _valid_feedback_frame(drive)
    assert host.decode(repeated) is not None
    assert host.decode(repeated) is None and host.bad_frames.counter == 2  # same counter again

    unknown = can.Message(arbitration_id=0x7FF, data=bytes(8), is_extended_id=False)
    assert host.decode(unknown) is None
    extended = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=True)
    assert host.decode(extended) is None
    own = ActuatorCodec(HOST).encode("Heartbeat", {})  # a host frame is not for the host
    assert host.decode(own) is None and host.bad_frames.unknown_id == 3

    short = _valid_feedback_frame(drive)
    short.data, short.dlc = short.data[:6], 6
    assert host.decode(short) is None and host.bad_frames.length == 1

    # A frame with a valid CRC and counter but a value outside the DBC range (DriveState 3).
    message = DB.get_message_by_name(FEEDBACK_SET[0])
    # Counter 6: the length-checked frame above (6) was dropped before its counter was looked at.
    values = {"CRC": 0, "AliveCounter": 6, **_values_for(message, 0.5), "DriveState": 3}
    data = bytearray(message.encode(values, strict=False))
    data_id = message.dbc.attributes["E2E_DataID"].value.to_bytes(2, "little")
    values["CRC"] = crc8_sae_j1850(data_id + bytes(data[1:]))
    out_of_range = can.Message(
        arbitration_id=message.frame_id, is_extended_id=False, data=message.encode(values, strict=False)
    )
    assert host.decode(out_of_range) is None and host.bad_frames.decode == 1

    error = can.Message(is_error_frame=True)
    assert host.decode(error) is None and host.bad_frames.extra == {"error_frame": 1}
    assert host.bad_frames.total == 9


def test_a_counter_jump_drops_that_frame_only_and_the_next_genuine_frame_counts() -> None:
    drive, host = ActuatorCodec(DRIVE), ActuatorCodec(HOST)
    assert host.decode(_valid_feedback_frame(drive)) is not None  # counter 0
    forger = ActuatorCodec(DRIVE)
    for _ in range(9):
        forger.encode(FEEDBACK_SET[0], _values_for(DB.get_message_by_name(FEEDBACK_SET[0]), 0.1))
    forged = forger.encode(FEEDBACK_SET[0], _values_for(DB.get_message_by_name(FEEDBACK_SET[0]), 0.1))  # counter 9
    assert host.decode(forged) is None and host.bad_frames.counter == 1  # valid CRC, counter 9 after 0
    for _ in range(20):  # every genuine frame after it counts: 1, 2, ... (and through the wrap-around)
        assert host.decode(_valid_feedback_frame(drive)) is not None
    assert host.bad_frames.counter == 1
    # frames really lost on the way: the first after the gap is dropped, the one after it resynchronises
    for _ in range(3):
        _valid_feedback_frame(drive)
    assert host.decode(_valid_feedback_frame(drive)) is None
    assert host.decode(_valid_feedback_frame(drive)) is not None
    assert host.decode(_valid_feedback_frame(drive)) is not None and host.bad_frames.counter == 2


def test_link_reports_a_drive_fault_from_drive_status_alone() -> None:
    host_bus, drive_bus = _bus_pair()
    drive = ActuatorCodec(DRIVE)
    with host_bus, drive_bus, ActuatorLink(host_bus) as link:
        for msg in drive.encode_set(_feedback_values(0.0, 0.0, DriveStatus.ENABLED)):
            drive_bus.send(msg)
        assert link.poll(timeout_s=1.0).status == DriveStatus.ENABLED
        # the feedback frames still say ENABLED; DriveStatus says FAULT (heartbeat timeout)
        drive_bus.send(drive.encode("DriveStatus", {"DriveState": 2, "Mode": 0, "FaultCode": 2, "RxErrorCount": 0}))
        for msg in drive.encode_set(_feedback_values(0.0, 0.0, DriveStatus.ENABLED)):
            drive_bus.send(msg)
        fb = link.poll(timeout_s=1.0)
        assert fb.status == DriveStatus.FAULT and fb.fault_code == DriveFault.HEARTBEAT_TIMEOUT
        # cleared by the drive (a fault reset): DriveStatus DISABLED, the feedback frames' state counts again
        drive_bus.send(drive.encode("DriveStatus", {"DriveState": 0, "Mode": 0, "FaultCode": 0, "RxErrorCount": 0}))
        for msg in drive.encode_set(_feedback_values(0.0, 0.0, DriveStatus.ENABLED)):
            drive_bus.send(msg)
        assert link.poll(timeout_s=1.0).status == DriveStatus.ENABLED


@settings(max_examples=300, deadline=None)
@given(
    ident=st.one_of(st.sampled_from([0x181, 0x182, 0x201]), st.integers(0, 0x1FFFFFFF)),
    extended=st.booleans(),
    data=st.binary(min_size=0, max_size=8),
)
def test_random_frames_never_raise_and_are_counted(ident: int, extended: bool, data: bytes) -> None:
    before = HOST_CODEC.bad_frames.total
    msg = can.Message(arbitration_id=ident, is_extended_id=extended, data=data, dlc=len(data), check=False)
    frame = HOST_CODEC.decode(msg)
    assert (frame is None) == (HOST_CODEC.bad_frames.total == before + 1)


# --- the link ----------------------------------------------------------------------------------------------


def _feedback_values(x: float, y: float, state: DriveStatus = DriveStatus.ENABLED) -> dict[str, dict[str, float]]:
    return {
        FEEDBACK_SET[0]: {"Position": x, "Velocity": 0.25, "LoadCellForce": 12.5, "DriveState": int(state)},
        FEEDBACK_SET[1]: {"Position": y, "Velocity": -0.5, "LoadCellForce": -3.0, "DriveState": int(state)},
    }


def test_link_round_trip_commands_and_feedback() -> None:
    host_bus, drive_bus = _bus_pair()
    drive = ActuatorCodec(DRIVE)
    with host_bus, drive_bus, ActuatorLink(host_bus) as link:
        assert link.poll() is None
        commands = (
            AxisCommand(12.34, 40000.0, 25.5, 0.0123, -0.2),
            AxisCommand(-5.0, 900.0, 3.0, -0.022, 1.5),
        )
        link.send(commands)
        # 5 kg, the heaviest knob a profile may have (linkage.outer_mass, knob.mass), fits the frame
        link.send_control(True, fault_reset=True, mode=DriveMode.FORCE, rendered_mass_kg=(0.4, 5.0))
        link.send_heartbeat()
        frames = [drive.decode(drive_bus.recv(1.0)) for _ in range(5)]
        assert [f.name for f in frames] == [*COMMAND_SET, "Control", "Heartbeat"]
        shift, select, damping = (f.values for f in frames[:3])
        assert shift["Force"] == pytest.approx(12.34, abs=0.01) and shift["Stiffness"] == pytest.approx(40000.0)
        assert shift["RefPosition"] == pytest.approx(0.0123, abs=1e-6)
        assert select["Stiffness"] == pytest.approx(900.0) and select["RefPosition"] == pytest.approx(-0.022, abs=1e-6)
        assert damping["Damping_Shift"] == pytest.approx(25.5, abs=0.05)
        assert damping["RefVelocity_Select"] == pytest.approx(1.5, abs=1e-4)
        control = frames[3].values
        assert control == {
            "CRC": control["CRC"],
            "AliveCounter": 0,
            "Enable": 1,
            "FaultReset": 1,
            "Mode": 1,
            "RenderedMass_Shift": pytest.approx(0.4),
            "RenderedMass_Select": pytest.approx(5.0),
        }

        # Two samples queued: poll returns the newest complete one, once.
        drive_bus.send(drive.encode("DriveStatus", {"DriveState": 2, "Mode": 0, "FaultCode": 1, "RxErrorCount": 3}))
        for x in (0.01, 0.02):
            for msg in drive.encode_set(_feedback_values(x, -0.01, DriveStatus.FAULT)):
                drive_bus.send(msg)
        fb = link.poll(timeout_s=1.0)
        assert fb is not None and fb.position_m == pytest.approx([0.02, -0.01], abs=1e-6)
        assert fb.velocity_m_s == pytest.approx([0.25, -0.5], abs=1e-4)
        assert fb.load_cell_N == pytest.approx([12.5, -3.0], abs=0.01)
        assert fb.status == DriveStatus.FAULT and fb.fault_code == DriveFault.COMMAND_TIMEOUT
        assert fb.position_m.dtype == np.float64
        assert link.drive_report.rx_errors == 3
        assert link.poll() is None
        assert link.bad_frames.total == 0


def test_link_pairs_axes_by_counter_and_drops_bad_frames() -> None:
    host_bus, drive_bus = _bus_pair()
    drive = ActuatorCodec(DRIVE)
    with host_bus, drive_bus, ActuatorLink(host_bus) as link:
        shift, select = drive.encode_set(_feedback_values(0.01, 0.0))
        drive_bus.send(shift)
        assert link.poll(timeout_s=0.05) is None  # the select frame of that sample never came: incomplete
        garbage = [
            can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False),  # CRC
            can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False),  # unknown id
            can.Message(arbitration_id=0x182, data=bytes(3), is_extended_id=False),  # length
        ]
        for msg in garbage:
            drive_bus.send(msg)
        for msg in drive.encode_set(_feedback_values(0.03, 0.02)):
            drive_bus.send(msg)
        fb = link.poll(timeout_s=1.0)
        assert fb is not None and fb.position_m == pytest.approx([0.03, 0.02], abs=1e-6)
        bad = link.bad_frames
        # The select frame of the first sample was never sent: the first select frame seen sets the counter.
        assert (bad.crc, bad.unknown_id, bad.length, bad.counter) == (1, 1, 1, 0)


def test_link_send_rejects_what_the_protocol_cannot_carry() -> None:
    host_bus, drive_bus = _bus_pair()
    with host_bus, drive_bus, ActuatorLink(host_bus) as link:
        with pytest.raises(ProtocolError, match="Stiffness"):
            link.send((AxisCommand(stiffness_N_per_m=1e7), AxisCommand()))
        with pytest.raises(ProtocolError, match="finite"):
            link.send((AxisCommand(force_N=math.inf), AxisCommand()))
        assert drive_bus.recv(0.0) is None  # nothing half-sent


def test_open_bus_is_explicit_and_fails_with_one_line(monkeypatch: pytest.MonkeyPatch) -> None:
    # python-can would merge these into the configuration without ignore_config.
    monkeypatch.setenv("CAN_CONFIG", '{"receive_own_messages": true}')
    monkeypatch.setenv("CAN_INTERFACE", "socketcand")
    channel = f"test-{uuid.uuid4().hex}"
    with open_bus("virtual", channel, None) as bus:
        bus.send(can.Message(arbitration_id=1, data=b"\x01"))
        assert bus.recv(0.05) is None  # own message not echoed: CAN_CONFIG was ignored

    with pytest.raises(BusOpenError, match="unknown CAN interface 'nosuchbus'") as info:
        open_bus("nosuchbus", "can0", 500000)
    assert "\n" not in str(info.value)

    with socket_free_port() as port:
        start = time.monotonic()
        with pytest.raises(BusOpenError, match=f"no socketcand server at 127.0.0.1:{port}"):
            open_bus("socketcand", "can0", None, host="127.0.0.1", port=port)
        assert time.monotonic() - start < 3.0
    with pytest.raises(BusOpenError, match="needs host"):
        open_bus("socketcand", "can0", None)


class socket_free_port:  # noqa: N801 - used as a context manager like a function
    """A TCP port on 127.0.0.1 that nothing listens on (bound, not listening, while in use)."""

    def __enter__(self) -> int:
        import socket

        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        return self._sock.getsockname()[1]

    def __exit__(self, *exc: object) -> None:
        self._sock.close()


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_raw_recording_has_every_frame(tmp_path, suffix: str) -> None:
    path = tmp_path / f"raw{suffix}"
    host_bus, drive_bus = _bus_pair()
    drive = ActuatorCodec(DRIVE)
    with host_bus, drive_bus:
        with ActuatorLink(host_bus, log_path=str(path)) as link:
            for i in range(20):
                for msg in drive.encode_set(_feedback_values(0.001 * i, 0.0)):
                    drive_bus.send(msg)
                # Bad frames are recorded too.
                drive_bus.send(can.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
                assert link.poll(timeout_s=1.0) is not None
                link.send((AxisCommand(force_N=float(i)), AxisCommand()))
            link.send_heartbeat()
        recorded = list(can.LogReader(str(path)))
    ids = [m.arbitration_id for m in recorded]
    assert len(recorded) == 20 * (3 + 3) + 1
    assert ids.count(0x555) == 20 and ids.count(0x101) == 20 and ids.count(0x701) == 1
    assert sum(m.is_rx for m in recorded) == 60


def test_recording_to_an_unknown_format_is_a_user_error(tmp_path) -> None:
    host_bus, drive_bus = _bus_pair()
    with host_bus, drive_bus, pytest.raises(RecordingError, match="raw.xyz"):
        ActuatorLink(host_bus, log_path=str(tmp_path / "raw.xyz"))


def test_recorder_never_blocks_and_counts_what_it_drops(tmp_path) -> None:
    path = tmp_path / "flood.asc"
    recorder = CanRecorder(str(path))
    flood = [can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False) for _ in range(100_000)]
    start = time.monotonic()
    recorder.write(flood)  # 2.2 MB at once: more than the pipe holds
    assert time.monotonic() - start < 2.0
    assert recorder.dropped > 0
    recorder.close()
    assert len(list(can.LogReader(str(path)))) == len(flood) - recorder.dropped


def test_a_dbc_whose_value_table_disagrees_with_its_enumeration_is_refused(tmp_path) -> None:
    text = DEFAULT_DBC_PATH.read_text()
    changed = text.replace('2 "HEARTBEAT_TIMEOUT"', '2 "HEARTBEAT_LOST"')
    assert changed != text
    path = tmp_path / "actuator.dbc"
    path.write_text(changed)
    with pytest.raises(ValueError, match=r"DriveStatus\.FaultCode .* expected the values of DriveFault"):
        ActuatorCodec(HOST, path)


def test_the_protocol_limits_are_what_a_command_set_carries_at_both_signs() -> None:
    limits = protocol_limits()
    host, drive = ActuatorCodec(HOST), ActuatorCodec(DRIVE)
    for sign in (1.0, -1.0):
        values = {name: _values_for(DB.get_message_by_name(name), 0.5) for name in COMMAND_SET}
        for name in COMMAND_SET[:2]:
            values[name].update(Force=sign * limits.max_force_N, Stiffness=limits.max_stiffness_N_per_m)
        values[COMMAND_SET[2]].update(
            Damping_Shift=limits.max_damping_Ns_per_m, Damping_Select=limits.max_damping_Ns_per_m
        )
        frames = [drive.decode(frame) for frame in host.encode_set(values)]
        assert all(frame is not None for frame in frames), drive.bad_frames
        assert frames[0].values["Force"] == pytest.approx(sign * limits.max_force_N)
    assert limits.max_velocity_m_s == DB.get_message_by_name(FEEDBACK_SET[0]).get_signal_by_name("Velocity").maximum
