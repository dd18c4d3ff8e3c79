"""The runtime's side of the actuator link: open a python-can bus explicitly, exchange the DBC frames.

`open_bus` passes the configuration to python-can with `ignore_config=True`: python-can would otherwise merge
`~/.canrc`, `/etc/can.conf` and `CAN_*` environment variables into it silently. `ActuatorLink` speaks the
protocol of `runtime/actuator.dbc` (see `runtime.can_codec`): `poll()` drains the bus without blocking and
returns the newest complete feedback sample, `send()` writes one command set.

Raw recording (`log_path`, `CanRecorder`) goes through python-can's own `can.Logger` (format by suffix:
.blf, .asc, .csv, .log, .mf4, .trc, ...) in a separate process, so that formatting, compression (a BLF
container of 128 KiB takes milliseconds to compress) and file writes never run in the loop process. Every
received frame (bad ones too) and every sent frame is recorded: the link queues them in `poll()`/`send()`
and, at the end of a `send()` (after the command frames are on the bus) that finds `RECORD_BATCH_FRAMES` or
more queued (about 12 ticks at 1 kHz), packs them into fixed 22-byte records and writes them to a
non-blocking pipe in one system call: one write (and one wake-up of the recorder) per batch instead of per
tick. If the recorder falls behind and the pipe is full, frames are dropped and counted
(`recording_dropped`); the loop never waits for the disk.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import select
import signal
import socket
import struct
import time
from dataclasses import dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from types import TracebackType

import numpy as np

from physics.errors import BusOpenError, LinkError, RecordingError
from runtime.can_codec import (
    COMMAND_SET,
    HOST,
    ActuatorCodec,
    DecodedFrame,
    DriveFault,
    DriveMode,
)
from runtime.dbc import DEFAULT_DBC_PATH
from runtime.interfaces import AxisCommand, BadFrameCounts, DriveStatus, Feedback
from runtime.python_can import can

log = logging.getLogger(__name__)

SOCKETCAND_PROBE_TIMEOUT_S = 2.0
SOCKETCAND_HANDSHAKE_ATTEMPTS = 3
BLF_CONTAINER_BYTES = 64 * 1024
RECORD_BATCH_FRAMES = 64  # queued frames that `ActuatorLink.send()` hands to the recorder at once (1408 bytes)


class _PartialReadFilter(logging.Filter):
    """Drop python-can's socketcand warning for a TCP read that ends inside a frame (normal on a stream)."""

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("Got incomplete message")


_SOCKETCAND_LOG = logging.getLogger("can.interfaces.socketcand.socketcand")
_SOCKETCAND_LOG.addFilter(_PartialReadFilter())


def open_bus(interface: str, channel: str | None, bitrate: int | None, **kwargs: object) -> can.BusABC:
    """Open a python-can bus with exactly these settings (config files and `CAN_*` variables are ignored).

    **Arguments:**

    - `interface`: a python-can interface name (`socketcan`, `pcan`, `kvaser`, `vector`, `socketcand`, ...).
    - `channel`: the interface's channel (`can0`, `PCAN_USBBUS1`, 0, ...); None lets the interface choose.
    - `bitrate`: bit/s, or None to leave the device's setting (socketcand: set on the server).
    - `kwargs`: interface options passed on as given (socketcand: `host`, `port`, `tcp_tune`; `tcp_tune`
      defaults to True here: without TCP_NODELAY a frame can wait for a delayed ACK, tens of ms).

    The resolved settings are logged at INFO. Raises `BusOpenError` with one line naming the cause.
    """
    if interface not in can.VALID_INTERFACES:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"unknown CAN interface {interface!r} (python-can knows: {known})")
    options = dict(kwargs)
    if bitrate is not None:
        options["bitrate"] = bitrate
    attempts = 1
    if interface == "socketcand":
        options.setdefault("tcp_tune", True)
        _probe_socketcand(options.get("host"), options.get("port"))
        attempts = SOCKETCAND_HANDSHAKE_ATTEMPTS
    for attempt in range(1, attempts + 1):
        try:
            bus = can.Bus(channel=channel, interface=interface, ignore_config=True, **options)
            break
        except can.CanError as exc:
            # python-can's socketcand client reads the rawmode "< ok >" with one recv(): on a busy bus the
            # first frames can arrive in the same read and it gives up. A new connection is all it takes.
            if attempt < attempts and str(exc).startswith("Expected '< ok >' got: '< ok ><"):
                log.info("socketcand handshake read frames with its '< ok >' (attempt %d); retrying", attempt)
                continue
            raise BusOpenError(
                f"cannot open CAN interface {interface!r} channel {channel!r}: {error_line(exc)}"
            ) from exc
        except (OSError, ValueError, TypeError, NotImplementedError, ImportError) as exc:
            raise BusOpenError(
                f"cannot open CAN interface {interface!r} channel {channel!r}: {error_line(exc)}"
            ) from exc
    log.info(
        "CAN bus open: interface=%s channel=%s bitrate=%s options=%s (%s); python-can config files and CAN_* "
        "environment variables ignored",
        interface,
        channel,
        bitrate,
        {k: v for k, v in options.items() if k != "bitrate"},
        bus.channel_info,
    )
    return bus


def error_line(exc: BaseException) -> str:
    """An exception's message without the traceback some python-can backends put into it."""
    text = str(exc).strip()
    text = text.split("Traceback (most recent call last)", 1)[0].strip()  # socketcand puts it on the same line
    return text.splitlines()[0].strip() if text else type(exc).__name__


def _probe_socketcand(host: object, port: object) -> None:
    """Fail fast when no socketcand server listens (python-can's client retries for 10 s in a busy loop)."""
    if not isinstance(host, str) or not isinstance(port, int):
        raise BusOpenError("CAN interface 'socketcand' needs host (str) and port (int) options")
    try:
        with socket.create_connection((host, port), timeout=SOCKETCAND_PROBE_TIMEOUT_S):
            pass
    except OSError as exc:
        raise BusOpenError(f"no socketcand server at {host}:{port}: {exc.strerror or exc}") from exc


_RECORD = struct.Struct("<dIBB8s")  # timestamp s, arbitration id, flags, dlc, data padded to 8 bytes
_EXTENDED, _RX, _ERROR_FRAME, _REMOTE = 1, 2, 4, 8
_ATOMIC_BYTES = select.PIPE_BUF // _RECORD.size * _RECORD.size  # a pipe write this small is all or nothing


class CanRecorder:
    """Raw CAN recording through `can.Logger(path)` in its own process, fed through a non-blocking pipe.

    **Arguments:**

    - `path`: the recording; its suffix picks the format (.blf, .asc, .csv, .log, .mf4, .trc, ...).
    - `start_timeout_s`: bound of the wait for the recorder process to open the file.

    Raises `RecordingError` (one line) when the file cannot be opened. `dropped` counts frames lost because
    the recorder fell behind. `close()` waits for the recorder to write everything and close the file.
    """

    def __init__(self, path: str, start_timeout_s: float = 30.0):
        ctx = multiprocessing.get_context("spawn")
        reader, writer = ctx.Pipe(duplex=False)
        status_reader, status_writer = ctx.Pipe(duplex=False)
        self._process = ctx.Process(
            target=_record_main, args=(reader, status_writer, path), name="can-recorder", daemon=True
        )
        self._process.start()
        reader.close()
        status_writer.close()
        answer = status_reader.recv() if status_reader.poll(start_timeout_s) else None
        status_reader.close()
        if answer != "ok":
            writer.close()
            self._process.join(start_timeout_s)
            if self._process.is_alive():
                self._process.kill()
                self._process.join(2.0)
            raise RecordingError(f"cannot record CAN to {path!r}: {answer or 'the recorder process did not start'}")
        os.set_blocking(writer.fileno(), False)
        self._writer: Connection | None = writer
        self.path = path
        self.dropped = 0
        self.failed = False  # the recorder process died; what was written up to then stays readable

    def write(self, messages: list[can.Message]) -> None:
        """Queue frames for the recording without blocking (dropped and counted if the pipe is full)."""
        if self._writer is None or not messages:
            return
        pack = _RECORD.pack
        payload = b"".join(
            pack(
                m.timestamp,
                m.arbitration_id,
                (m.is_extended_id and _EXTENDED)
                | (m.is_rx and _RX)
                | (m.is_error_frame and _ERROR_FRAME)
                | (m.is_remote_frame and _REMOTE),
                m.dlc,
                bytes(m.data),
            )
            for m in messages
        )
        fd = self._writer.fileno()
        for start in range(0, len(payload), _ATOMIC_BYTES):
            chunk = payload[start : start + _ATOMIC_BYTES]
            try:
                os.write(fd, chunk)
            except BlockingIOError:
                self.dropped += len(chunk) // _RECORD.size
            except OSError:  # the recorder process is gone (broken pipe): the rig goes on, the frames are counted
                self.dropped += (len(payload) - start) // _RECORD.size
                self.failed = True
                self._writer.close()
                self._writer = None
                return

    def close(self, timeout_s: float = 30.0) -> None:
        """End the recording: the recorder writes what is queued and closes the file (bounded wait)."""
        if self._writer is None:
            return
        self._writer.close()
        self._writer = None
        self._process.join(timeout_s)
        if self._process.is_alive():
            log.warning("CAN recorder did not finish %s within %.0f s; killing it", self.path, timeout_s)
            self._process.kill()
            self._process.join(2.0)
        if self.dropped:
            log.warning("CAN recording %s lost %d frames (the recorder fell behind)", self.path, self.dropped)


def _record_main(reader: Connection, status: Connection, path: str) -> None:
    """The recorder process: open the logger, report, then write records until the pipe closes."""
    # a BLF container is compressed and written once full: 64 KiB hold about 0.25 s of the rig's traffic, so a
    # kill -9 of this process loses at most that (python-can's default of 128 KiB: 0.5 s)
    options = {"max_container_size": BLF_CONTAINER_BYTES} if path.lower().endswith(".blf") else {}
    try:
        writer = can.Logger(path, **options)
    except (ValueError, OSError) as exc:
        status.send(str(exc))
        return
    status.send("ok")
    status.close()
    # Ctrl-C reaches the whole process group: keep recording until the link closes the pipe.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    fd = reader.fileno()
    buffer = b""
    try:
        while chunk := os.read(fd, 1 << 16):
            buffer += chunk
            whole = len(buffer) // _RECORD.size * _RECORD.size
            for timestamp, ident, flags, dlc, data in _RECORD.iter_unpack(buffer[:whole]):
                writer.on_message_received(
                    can.Message(
                        timestamp=timestamp,
                        arbitration_id=ident,
                        is_extended_id=bool(flags & _EXTENDED),
                        is_rx=bool(flags & _RX),
                        is_error_frame=bool(flags & _ERROR_FRAME),
                        is_remote_frame=bool(flags & _REMOTE),
                        dlc=dlc,
                        data=data[:dlc],
                        check=False,
                    )
                )
            buffer = buffer[whole:]
            file = getattr(writer, "file", None)  # python-can's file writers: what they wrote goes to the OS
            if file is not None and not file.closed:
                file.flush()
    finally:
        writer.stop()


@dataclass(frozen=True, slots=True)
class DriveReport:
    """The drive's latest `DriveStatus` frame. `rx_errors`: frames the drive dropped (saturates at 255)."""

    state: DriveStatus
    mode: DriveMode
    fault_code: DriveFault
    rx_errors: int
    time_s: float


class ActuatorLink:
    """The runtime's end of the actuator protocol on an open bus.

    **Arguments:**

    - `bus`: an open python-can bus (see `open_bus`); the link does not shut it down.
    - `dbc_path`: the protocol; defaults to `runtime/actuator.dbc`.
    - `log_path`: optional raw CAN recording (`CanRecorder`: `can.Logger` in its own process, format by suffix).
    - `max_frames_per_poll`: bound of the frames one `poll()` reads; the rest wait for the next poll.

    Not thread-safe: the real-time loop owns it.
    """

    def __init__(
        self,
        bus: can.BusABC,
        dbc_path: str | Path = DEFAULT_DBC_PATH,
        log_path: str | None = None,
        max_frames_per_poll: int = 1000,
    ):
        self._bus = bus
        self.codec = ActuatorCodec(HOST, dbc_path)
        self.drive_report: DriveReport | None = None
        self._max_frames = max_frames_per_poll
        self._feedback: list[DecodedFrame | None] = [None, None]
        self._pending: list[can.Message] = []
        self._recorder = CanRecorder(log_path) if log_path is not None else None
        if self._recorder is not None:
            log.info("recording raw CAN to %s", log_path)

    @property
    def bad_frames(self) -> BadFrameCounts:
        """Frames received and dropped, by cause."""
        return self.codec.bad_frames

    def poll(self, timeout_s: float = 0.0) -> Feedback | None:
        """Drain the received frames and return the newest complete valid feedback sample, or None.

        A sample is complete when `Feedback_Shift` and `Feedback_Select` with one alive counter value have
        arrived; it is returned once. `status` is the drive state those frames carry (FAULT if either says
        so, or the latest `DriveStatus` frame does: the drive's own report of a fault); `fault_code` comes from
        the latest `DriveStatus` frame (0 before the first one); `time_s` is the bus timestamp of the later
        frame (the interface's clock).

        With `timeout_s` > 0 it waits up to that long for a new sample; with 0 (the loop's case) it
        never blocks. Raises `LinkError` when the bus fails.
        """
        bus = self._bus
        decode = self.codec.decode
        record = self._recorder is not None
        deadline = time.monotonic() + timeout_s
        newest: Feedback | None = None
        try:
            for _ in range(self._max_frames):
                msg = bus.recv(0.0)
                if msg is None:
                    remaining = deadline - time.monotonic()
                    if newest is not None or remaining <= 0.0:
                        break
                    msg = bus.recv(remaining)
                    if msg is None:
                        break
                if record:
                    self._pending.append(msg)
                frame = decode(msg)
                if frame is not None:
                    sample = self._accept(frame)
                    if sample is not None:
                        newest = sample
        except (can.CanError, OSError) as exc:
            raise LinkError(f"CAN receive failed: {error_line(exc)}") from exc
        return newest

    def _accept(self, frame: DecodedFrame) -> Feedback | None:
        name = frame.name
        if name == "DriveStatus":
            v = frame.values
            self.drive_report = DriveReport(
                DriveStatus(v["DriveState"]),
                DriveMode(v["Mode"]),
                DriveFault(v["FaultCode"]),
                v["RxErrorCount"],
                frame.timestamp,
            )
            return None
        if name == "Feedback_Shift":
            self._feedback[0] = frame
        else:  # Feedback_Select: the codec accepts no other message for the host
            self._feedback[1] = frame
        shift, select = self._feedback
        if shift is None or select is None or shift.counter != select.counter:
            return None
        self._feedback = [None, None]
        a, b = shift.values, select.values
        report = self.drive_report
        states = (a["DriveState"], b["DriveState"])
        if report is not None and report.state is DriveStatus.FAULT:
            states += (DriveStatus.FAULT,)  # a drive that reports a fault in DriveStatus has faulted
        if DriveStatus.FAULT in states:
            status = DriveStatus.FAULT
        elif DriveStatus.DISABLED in states:
            status = DriveStatus.DISABLED
        else:
            status = DriveStatus.ENABLED
        return Feedback(
            time_s=max(shift.timestamp, select.timestamp),
            position_m=np.array((a["Position"], b["Position"]), dtype=np.float64),
            velocity_m_s=np.array((a["Velocity"], b["Velocity"]), dtype=np.float64),
            load_cell_N=np.array((a["LoadCellForce"], b["LoadCellForce"]), dtype=np.float64),
            status=status,
            fault_code=int(report.fault_code) if report is not None else 0,
        )

    def send(self, commands: tuple[AxisCommand, AxisCommand]) -> None:
        """Send one command set (shift, select).

        Raises `runtime.can_codec.ProtocolError` (a ValueError) for a value the protocol cannot carry
        (non-finite, or outside the DBC range: clamp to the rig's limits first) and `LinkError` when the
        bus fails.
        """
        shift, select = commands
        frames = self.codec.encode_set(
            {
                COMMAND_SET[0]: {
                    "Force": shift.force_N,
                    "Stiffness": shift.stiffness_N_per_m,
                    "RefPosition": shift.ref_position_m,
                },
                COMMAND_SET[1]: {
                    "Force": select.force_N,
                    "Stiffness": select.stiffness_N_per_m,
                    "RefPosition": select.ref_position_m,
                },
                COMMAND_SET[2]: {
                    "Damping_Shift": shift.damping_Ns_per_m,
                    "RefVelocity_Shift": shift.ref_velocity_m_s,
                    "Damping_Select": select.damping_Ns_per_m,
                    "RefVelocity_Select": select.ref_velocity_m_s,
                },
            }
        )
        self._send(frames)
        if len(self._pending) >= RECORD_BATCH_FRAMES:
            self.flush_log()

    def send_control(
        self,
        enable: bool,
        fault_reset: bool = False,
        mode: DriveMode = DriveMode.IMPEDANCE,
        rendered_mass_kg: tuple[float, float] = (0.0, 0.0),
    ) -> None:
        """Send a `Control` frame: enable or disable the drive, optionally clear a latched fault; the knob mass
        (kg, shift and select) the drive renders (0: its lightest)."""
        values = {
            "Enable": int(enable),
            "FaultReset": int(fault_reset),
            "Mode": int(mode),
            "RenderedMass_Shift": rendered_mass_kg[0],
            "RenderedMass_Select": rendered_mass_kg[1],
        }
        self._send([self.codec.encode("Control", values)])

    def send_heartbeat(self) -> None:
        """Send a `Heartbeat` frame (the DBC asks for one every 100 ms)."""
        self._send([self.codec.encode("Heartbeat", {})])

    def _send(self, frames: list[can.Message]) -> None:
        try:
            for msg in frames:
                self._bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"CAN send failed: {error_line(exc)}") from exc
        if self._recorder is not None:
            self._pending.extend(frames)

    @property
    def recording_dropped(self) -> int:
        """Frames the recording lost because its process fell behind (0 without recording)."""
        return self._recorder.dropped if self._recorder is not None else 0

    def flush_log(self) -> None:
        """Hand the queued frames to the recorder (`send()` does it, after its frames are on the bus, once
        `RECORD_BATCH_FRAMES` are queued; `close()` hands over the rest)."""
        if self._recorder is not None and self._pending:
            self._recorder.write(self._pending)
            self._pending.clear()

    def close(self) -> None:
        """Finish and close the recording. The bus stays open: its owner shuts it down."""
        if self._recorder is not None:
            self.flush_log()
            self._recorder.close()
            self._recorder = None

    def __enter__(self) -> ActuatorLink:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
