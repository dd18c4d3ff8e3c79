"""The actuator protocol (`runtime/actuator.dbc`) with its end-to-end protection, for both ends of the bus.

The runtime (DBC node `Host`) and the virtual actuator (node `Drive`) use the same `ActuatorCodec`, each with
its own node name: a codec encodes only the messages its node sends and accepts only the messages its node
receives. Encoding and decoding are cantools' (messages looked up once); the codec checks every value against
its signal's DBC range itself, once, before `encode(..., strict=False)` (cantools' own strict check costs more
than the encoding), saturates the reference signals that follow the lever (`SATURATED_SIGNALS`), and refuses a
DBC whose ranges do not fit their signals' bits or whose value tables disagree with the enumerations that
name them (`VALUE_TABLES`: `DriveMode`, `DriveStatus`, `DriveFault`). This module adds what a DBC cannot express:

- **CRC**: CRC-8 SAE J1850 (polynomial 0x1D, initial value 0xFF, final XOR 0xFF) over the message's 16-bit
  `E2E_DataID` attribute (low byte, high byte) and bytes 1..7 of the encoded frame, carried in the `CRC` signal.
- **Alive counter**: 4 bits, +1 (mod 16) per frame of a message; the frames of one set (`COMMAND_SET`,
  `FEEDBACK_SET`) are encoded together and share one counter value, so a receiver can pair them.
- **Receive checks**, in this order: frame kind and id (`unknown_id`, or `extra["error_frame"]`,
  `extra["remote_frame"]`), length (`length`), CRC (`crc`), counter (`counter`: anything but +1 is dropped
  and the receiver keeps its place, so a stray or forged frame costs only itself; two frames in sequence
  after a jump resynchronise it, so lost frames cost one more dropped frame), decoding and the
  signal ranges of the DBC (`decode`). A dropped frame is counted in `bad_frames` and never raises.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from enum import IntEnum
from pathlib import Path
from typing import TYPE_CHECKING

from physics.errors import ProtocolError
from runtime.dbc import DEFAULT_DBC_PATH, load_dbc
from runtime.interfaces import BadFrameCounts, DriveStatus
from runtime.python_can import can, cantools

if TYPE_CHECKING:
    from cantools.database.can.message import Message as DbcMessage
    from cantools.database.can.signal import Signal

HOST = "Host"
DRIVE = "Drive"

COMMAND_SET = ("Command_Shift", "Command_Select", "Command_Damping")
FEEDBACK_SET = ("Feedback_Shift", "Feedback_Select")

SATURATED_SIGNALS = frozenset({"RefPosition", "RefVelocity_Shift", "RefVelocity_Select"})
"""Command signals that follow the lever (the impedance law's reference is the measured state): a finite value
outside the DBC range is saturated to it, never refused, because the lever can reach values the command cannot
carry (`Feedback_*.Velocity` reaches a little further than `RefVelocity_*` carries). Force, stiffness and damping
are bounded by the rig's limits (`runtime/config.py`), which the DBC bounds (`runtime.dbc.protocol_limits`):
out of range there is refused."""

CRC_SIGNAL = "CRC"
COUNTER_SIGNAL = "AliveCounter"
COUNTER_MODULO = 16


class DriveMode(IntEnum):
    """How the drive uses the command set (`Control.Mode`)."""

    IMPEDANCE = 0
    FORCE = 1


class DriveFault(IntEnum):
    """Cause of a latched drive fault (`DriveStatus.FaultCode`)."""

    NONE = 0
    COMMAND_TIMEOUT = 1
    HEARTBEAT_TIMEOUT = 2


VALUE_TABLES: dict[str, type[IntEnum]] = {"Mode": DriveMode, "DriveState": DriveStatus, "FaultCode": DriveFault}
"""The enumeration that names each signal's DBC value table (`VAL_`), by signal name; the codec refuses a DBC
whose tables say otherwise."""


def _check_value_table(message: str, signal: Signal) -> None:
    """Raise ValueError unless `signal`'s DBC value table (if any) is its enumeration's values and names."""
    if not signal.choices:
        return
    enum = VALUE_TABLES.get(signal.name)
    table = {int(value): str(name) for value, name in signal.choices.items()}
    if enum is None or table != {member.value: member.name for member in enum}:
        expected = "no value table" if enum is None else f"the values of {enum.__name__}"
        raise ValueError(
            f"signal {message}.{signal.name} in the actuator DBC: value table {table}, expected {expected}"
        )


def _crc8_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1D) & 0xFF if crc & 0x80 else (crc << 1) & 0xFF
        table.append(crc)
    return tuple(table)


_CRC8_TABLE = _crc8_table()


def crc8_sae_j1850(data: bytes | bytearray) -> int:
    """CRC-8 SAE J1850 of `data` (polynomial 0x1D, init 0xFF, final XOR 0xFF; check value of b"123456789" 0x4B)."""
    crc = 0xFF
    table = _CRC8_TABLE
    for byte in data:
        crc = table[crc ^ byte]
    return crc ^ 0xFF


@dataclass(frozen=True, slots=True)
class DecodedFrame:
    """One received frame that passed every check: message name, alive counter, signal values, timestamp (s)."""

    name: str
    counter: int
    values: dict[str, float]
    timestamp: float


def _accepted_range(message: str, signal: Signal) -> tuple[float, float]:
    """The physical values cantools' strict check accepts for `signal` (its DBC range widened by 1e-6 of a
    scale step); raises ValueError unless every such value rounds to a raw value that fits the signal's bits."""
    if signal.minimum is None or signal.maximum is None:
        raise ValueError(f"signal {message}.{signal.name} in the actuator DBC has no range")
    tolerance = abs(signal.conversion.scale) * 1e-6
    low, high = signal.minimum - tolerance, signal.maximum + tolerance
    bits = signal.length
    raw_low, raw_high = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signal.is_signed else (0, (1 << bits) - 1)
    to_raw = signal.conversion.numeric_scaled_to_raw
    if not all(raw_low <= to_raw(value) <= raw_high for value in (low, high)):
        raise ValueError(f"signal {message}.{signal.name}: its range does not fit its {bits} bits")
    return low, high


class _Spec:
    """What the codec needs of one DBC message, looked up once."""

    __slots__ = (
        "message",
        "name",
        "data_id",
        "names",
        "ranges",
        "saturate",
        "tx_counter",
        "rx_counter",
        "rx_candidate",
    )

    def __init__(self, message: DbcMessage):
        self.message = message
        self.name = message.name
        attribute = (message.dbc.attributes if message.dbc is not None else {}).get("E2E_DataID")
        if attribute is None:
            raise ValueError(f"message {message.name} in the actuator DBC has no E2E_DataID attribute")
        self.data_id = bytes((attribute.value & 0xFF, (attribute.value >> 8) & 0xFF))
        crc = message.get_signal_by_name(CRC_SIGNAL)
        counter = message.get_signal_by_name(COUNTER_SIGNAL)
        if message.length != 8 or (crc.start, crc.length) != (0, 8) or (counter.start, counter.length) != (8, 4):
            raise ValueError(f"message {message.name}: expected 8 bytes, CRC in byte 0 and AliveCounter in bits 8..11")
        signals = [s for s in message.signals if s.name not in (CRC_SIGNAL, COUNTER_SIGNAL)]
        for signal in signals:
            _check_value_table(message.name, signal)
        self.names = frozenset(s.name for s in signals)
        self.ranges = tuple((s.name, *_accepted_range(message.name, s)) for s in signals)
        self.saturate = {s.name: (float(s.minimum), float(s.maximum)) for s in signals if s.name in SATURATED_SIGNALS}
        self.tx_counter = 0
        self.rx_counter: int | None = None
        self.rx_candidate: int | None = None  # counter of the last frame dropped for a jump


class ActuatorCodec:
    """Encode the frames a node sends and check and decode the frames it receives.

    **Arguments:**

    - `node`: `HOST` (the runtime) or `DRIVE` (the virtual actuator).
    - `dbc_path`: the protocol; defaults to `runtime/actuator.dbc`.

    `bad_frames` counts dropped frames by cause. Not thread-safe: one codec per bus user.
    """

    def __init__(self, node: str, dbc_path: str | Path = DEFAULT_DBC_PATH):
        db = load_dbc(dbc_path)
        if node not in {n.name for n in db.nodes}:
            raise ValueError(f"node {node!r} is not in {dbc_path}")
        self.node = node
        self.db = db
        self.bad_frames = BadFrameCounts()
        self.saturated: dict[str, int] = {}
        """Values saturated to their signal's range on encoding, by `Message.Signal`."""
        self._tx: dict[str, _Spec] = {}
        self._rx: dict[int, _Spec] = {}
        for message in db.messages:
            spec = _Spec(message)
            if node in message.senders:
                self._tx[message.name] = spec
            elif node in message.receivers:
                self._rx[message.frame_id] = spec

    def message(self, name: str) -> DbcMessage:
        """The cantools message `name` of the DBC."""
        return self.db.get_message_by_name(name)

    def cycle_time_s(self, name: str) -> float | None:
        """Nominal period of message `name` from its `GenMsgCycleTime`, s (None for event messages)."""
        cycle = self.db.get_message_by_name(name).cycle_time
        return cycle * 1e-3 if cycle else None

    # --- sending -------------------------------------------------------------------------------------------

    def encode(self, name: str, values: dict[str, float]) -> can.Message:
        """One frame of message `name` (sent by this node) with its next alive counter and its CRC."""
        spec = self._tx[name]
        message = self._encode(spec, values, spec.tx_counter)
        spec.tx_counter = (spec.tx_counter + 1) % COUNTER_MODULO
        return message

    def encode_set(self, values: dict[str, dict[str, float]]) -> list[can.Message]:
        """The frames of one set (`COMMAND_SET` or `FEEDBACK_SET`, in that order) with one shared counter.

        All frames are encoded before any counter advances: a value out of range raises `ProtocolError`
        and leaves the counters as they were.
        """
        specs = [self._tx[name] for name in values]
        counter = specs[0].tx_counter
        frames = [self._encode(spec, values[spec.name], counter) for spec in specs]
        for spec in specs:
            spec.tx_counter = (counter + 1) % COUNTER_MODULO
        return frames

    def _encode(self, spec: _Spec, values: dict[str, float], counter: int) -> can.Message:
        if values.keys() != spec.names:
            raise ProtocolError(f"{spec.name}: signals {sorted(values)} given, {sorted(spec.names)} expected")
        for name, low, high in spec.ranges:
            value = values[name]
            if not low <= value <= high:
                if not math.isfinite(value):
                    raise ProtocolError(f"{spec.name}.{name}: {value} is not a finite number")
                if name in spec.saturate:
                    lo, hi = spec.saturate[name]
                    values = {**values, name: min(hi, max(lo, value))}
                    key = f"{spec.name}.{name}"
                    self.saturated[key] = self.saturated.get(key, 0) + 1
                    continue
                signal = spec.message.get_signal_by_name(name)
                raise ProtocolError(f"{spec.name}.{name}: {value} is outside [{signal.minimum}, {signal.maximum}]")
        # Every value is in its range (checked above), which fits its bits (`_accepted_range`): strict=False
        # cannot wrap a value into a wrong frame.
        signals = {CRC_SIGNAL: 0, COUNTER_SIGNAL: counter, **values}
        data = spec.message.encode(signals, strict=False)
        signals[CRC_SIGNAL] = crc8_sae_j1850(spec.data_id + data[1:])
        data = spec.message.encode(signals, strict=False)
        return can.Message(
            arbitration_id=spec.message.frame_id,
            is_extended_id=False,
            data=data,
            timestamp=time.time(),
            is_rx=False,
        )

    # --- receiving -----------------------------------------------------------------------------------------

    def decode(self, msg: can.Message) -> DecodedFrame | None:
        """Check and decode one received frame; None (and one more in `bad_frames`) when it is dropped."""
        bad = self.bad_frames
        if msg.is_error_frame or msg.is_remote_frame:
            key = "error_frame" if msg.is_error_frame else "remote_frame"
            bad.extra[key] = bad.extra.get(key, 0) + 1
            return None
        spec = None if msg.is_extended_id else self._rx.get(msg.arbitration_id)
        if spec is None:
            bad.unknown_id += 1
            return None
        data = bytes(msg.data)
        if len(data) != 8 or msg.dlc != 8:
            bad.length += 1
            return None
        if crc8_sae_j1850(spec.data_id + data[1:]) != data[0]:
            bad.crc += 1
            return None
        counter = data[1] & 0x0F
        last = spec.rx_counter
        in_sequence = last is None or counter == (last + 1) % COUNTER_MODULO
        if not in_sequence and not (
            spec.rx_candidate is not None and counter == (spec.rx_candidate + 1) % COUNTER_MODULO
        ):
            # dropped, and the receiver keeps its place: the sender's next frame (last + 1) still counts. Only
            # a frame that follows on a dropped one (the sender really skipped ahead: frames were lost) moves
            # the receiver there.
            bad.counter += 1
            spec.rx_candidate = counter
            return None
        spec.rx_counter = counter
        spec.rx_candidate = None
        try:
            values = spec.message.decode(data, decode_choices=False)
        except (cantools.database.DecodeError, ValueError):
            bad.decode += 1
            return None
        for name, low, high in spec.ranges:
            if not low <= values[name] <= high:
                bad.decode += 1
                return None
        return DecodedFrame(spec.name, counter, values, msg.timestamp)
