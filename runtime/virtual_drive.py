"""The virtual drive: a simulated two-axis lever drive speaking `runtime/actuator.dbc` on an open bus.

The drive's side of the protocol: it takes the host's command sets, `Control` and `Heartbeat` frames and
renders the latest command set on its plant (`runtime.drive_plant`: the impedance law at every sub-step,
10 kHz by default). Like a real drive it has a command timeout (no complete valid command set for
`command_timeout_s` while enabled: motor force to zero, FAULT `COMMAND_TIMEOUT`) and a heartbeat timeout
(FAULT `HEARTBEAT_TIMEOUT`); a fault latches until a `Control` frame with FaultReset, and Enable brings it
back. It sends the feedback set every 1 ms and `DriveStatus` every 10 ms and on change (cycle times from the
DBC). A scripted driver hand (`runtime.driver_hand`) may hold the knob.

**Pacing.** `VirtualActuator.run` wakes every 1 ms (absolute deadlines, no catch-up bursts), reads the bus,
integrates the real time elapsed since the last wake in 1 ms chunks of sub-steps, and sends one feedback set.
A wake later than `max_step_s` (a scheduling stall of the machine) integrates only `max_step_s` and counts a
stall: the lever freezes for the lost time rather than jumping.
"""

from __future__ import annotations

import logging
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from physics.errors import LinkError, UserError
from profiles import GEAR_NAMES
from runtime.can_codec import COMMAND_SET, DRIVE, FEEDBACK_SET, ActuatorCodec, DriveFault, DriveMode
from runtime.can_link import error_line
from runtime.drive_plant import SELECT_PLANT, SHIFT_PLANT, AxisPlant, EndStops, PlantAxis, force_loop_gain, integrate
from runtime.driver_hand import DriverHand, DriverParams, gate_positions, parse_sequence
from runtime.interfaces import AxisCommand, DriveStatus
from runtime.python_can import can

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class VirtualActuatorConfig:
    """Everything the actuator process needs (picklable, so it crosses a spawn).

    - `port`: TCP port of the hub this process hosts (0: a free one); ignored with `connect_port`.
    - `connect_port`: join the socketcand hub on 127.0.0.1 at this port instead of hosting one.
    - `substep_s`: step of the impedance law and the integration (1e-4 s = 10 kHz; at most 1e-4).
    - `max_step_s`: most real time integrated per wake; longer stalls lose the excess.
    - `command_timeout_s`, `heartbeat_timeout_s`: the drive's watchdogs while enabled.
    - `driver_sequence`: gear sequence of the scripted hand (`N-1-2`); None: no hand on the knob.
    - `driver_start_s`: the hand takes the knob this long after the drive is first enabled (leave the
      runtime its ramp-in); before that nobody touches the knob.
    - `gate`: gear -> (x_m, y_m); None: `driver_hand.gate_positions()` (the default gate parameters).
    - `duration_s`: stop by itself after this long (None: until stopped).
    """

    port: int = 0
    connect_port: int | None = None
    channel: str = "can0"
    axes: tuple[AxisPlant, AxisPlant] = (SHIFT_PLANT, SELECT_PLANT)
    substep_s: float = 1e-4
    max_step_s: float = 0.01
    command_timeout_s: float = 0.05
    heartbeat_timeout_s: float = 0.5
    end_stop_stiffness_N_per_m: float = 1.0e6
    end_stop_damping_Ns_per_m: float = 300.0
    initial_position_m: tuple[float, float] = (0.0, 0.0)
    driver_sequence: str | None = None
    driver_start_s: float = 1.0
    driver: DriverParams = field(default_factory=DriverParams)
    gate: dict[str, tuple[float, float]] | None = None
    seed: int = 0
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if not 0.0 < self.substep_s <= 1e-4:
            raise UserError(f"virtual actuator substep_s: {self.substep_s} must be in (0, 1e-4] s (10 kHz or more)")
        if not self.max_step_s >= 1e-3:
            raise UserError(f"virtual actuator max_step_s: {self.max_step_s} must be >= 0.001 s")
        for name in ("command_timeout_s", "heartbeat_timeout_s"):
            if not getattr(self, name) > 0.0:
                raise UserError(f"virtual actuator {name}: {getattr(self, name)} must be > 0")
        if not self.driver_start_s >= 0.0:
            raise UserError(f"virtual actuator driver_start_s: {self.driver_start_s} must be >= 0")
        if self.driver_sequence is not None:
            parse_sequence(self.driver_sequence, self.gate_map())

    def gate_map(self) -> dict[str, tuple[float, float]]:
        return dict(self.gate) if self.gate is not None else gate_positions()


class VirtualActuator:
    """The drive and its plant on an open bus; `run()` is the paced loop. Used inside the actuator process."""

    def __init__(self, config: VirtualActuatorConfig, bus: can.BusABC):
        self.config = config
        self._bus = bus
        self.codec = ActuatorCodec(DRIVE)
        self._dt = config.substep_s
        period = self.codec.cycle_time_s(FEEDBACK_SET[0])
        self.period_s = period if period is not None else 1e-3
        self._chunk = max(1, round(self.period_s / self._dt))
        self._status_period = self.codec.cycle_time_s("DriveStatus") or 0.01
        self.axes = tuple(
            PlantAxis(plant, self._dt, x0) for plant, x0 in zip(config.axes, config.initial_position_m, strict=True)
        )
        self._stops = EndStops(config.end_stop_stiffness_N_per_m, config.end_stop_damping_Ns_per_m)
        self._gauss = random.Random(config.seed).gauss
        gate = config.gate_map()
        self.driver = (
            DriverHand(gate, config.driver_sequence, config.driver) if config.driver_sequence is not None else None
        )
        self.hand_force = (0.0, 0.0)
        self._driver_from: float | None = None  # sim time the hand takes the knob (set at the first enable)
        self.state = DriveStatus.DISABLED
        self.mode = DriveMode.IMPEDANCE
        self.fault = DriveFault.NONE
        self.sim_time_s = 0.0
        self.cycles = 0
        self.stalls = 0
        self.lost_time_s = 0.0
        self._commands: dict[str, tuple[int, dict[str, float]]] = {}
        self._last_command_at = 0.0
        self._last_heartbeat_at = -math.inf
        self._status_sent: tuple[int, int, int] | None = None
        self._status_due = 0.0
        self._limits = {s.name: (s.minimum, s.maximum) for s in self.codec.message(FEEDBACK_SET[0]).signals}

    # --- receiving ---

    def receive(self, now: float, max_frames: int = 1000) -> None:
        """Drain the bus without blocking and act on every valid frame (`now`: monotonic s)."""
        for _ in range(max_frames):
            try:
                msg = self._bus.recv(0.0)
            except (can.CanError, OSError) as exc:
                raise LinkError(f"virtual actuator: CAN receive failed: {error_line(exc)}") from exc
            if msg is None:
                return
            frame = self.codec.decode(msg)
            if frame is None:
                continue
            name = frame.name
            if name == "Heartbeat":
                self._last_heartbeat_at = now
            elif name == "Control":
                self._control(frame.values, now)
            else:
                self._command_frame(name, frame.counter, frame.values, now)

    def _control(self, values: dict[str, float], now: float) -> None:
        self.mode = DriveMode(int(values["Mode"]))
        for axis, plant, name in zip(
            self.axes, self.config.axes, ("RenderedMass_Shift", "RenderedMass_Select"), strict=True
        ):
            axis.gain = force_loop_gain(plant, float(values[name]))
        if values["FaultReset"] and self.state == DriveStatus.FAULT:
            self.state = DriveStatus.DISABLED
            self.fault = DriveFault.NONE
        if not values["Enable"]:
            if self.state == DriveStatus.ENABLED:
                self.state = DriveStatus.DISABLED
        elif self.state == DriveStatus.DISABLED:
            self.state = DriveStatus.ENABLED
            for axis in self.axes:
                axis.command = AxisCommand()
            self._last_command_at = now
            self._last_heartbeat_at = max(self._last_heartbeat_at, now)
            if self._driver_from is None:
                self._driver_from = self.sim_time_s + self.config.driver_start_s

    def _command_frame(self, name: str, counter: int, values: dict[str, float], now: float) -> None:
        commands = self._commands
        commands[name] = (counter, values)
        if len(commands) < 3 or any(commands[n][0] != counter for n in COMMAND_SET):
            return
        shift, select, damping = (commands[n][1] for n in COMMAND_SET)
        commands.clear()
        if self.state != DriveStatus.ENABLED:
            return
        for axis, values_axis, suffix in ((self.axes[0], shift, "_Shift"), (self.axes[1], select, "_Select")):
            axis.command = AxisCommand(
                force_N=values_axis["Force"],
                stiffness_N_per_m=values_axis["Stiffness"],
                damping_Ns_per_m=damping["Damping" + suffix],
                ref_position_m=values_axis["RefPosition"],
                ref_velocity_m_s=damping["RefVelocity" + suffix],
            )
        self._last_command_at = now

    def check_watchdogs(self, now: float) -> None:
        """Latch a fault when an enabled drive has missed its commands or the host's heartbeat."""
        if self.state != DriveStatus.ENABLED:
            return
        if now - self._last_command_at > self.config.command_timeout_s:
            self._trip(DriveFault.COMMAND_TIMEOUT)
        elif now - self._last_heartbeat_at > self.config.heartbeat_timeout_s:
            self._trip(DriveFault.HEARTBEAT_TIMEOUT)

    def _trip(self, code: DriveFault) -> None:
        self.state = DriveStatus.FAULT
        self.fault = code
        for axis in self.axes:
            axis.command = AxisCommand()
        log.warning("virtual actuator: FAULT %s", code.name)

    # --- physics ---

    def advance(self, duration_s: float) -> None:
        """Integrate `duration_s` of plant time in 1 ms chunks of sub-steps.

        Per chunk the hand force is updated (the hand acts from `driver_start_s` after the first enable on)
        and the load cell is read (hand force + noise); both are held through the chunk's sub-steps."""
        remaining = round(duration_s / self._dt)
        driver = self.driver
        shift, select = self.axes
        enabled = self.state == DriveStatus.ENABLED
        impedance = self.mode == DriveMode.IMPEDANCE
        while remaining > 0:
            n = min(remaining, self._chunk)
            if driver is not None and self._driver_from is not None and self.sim_time_s >= self._driver_from:
                self.hand_force = driver.force(self.sim_time_s, (shift.x, select.x), (shift.v, select.v))
            for axis, hand in zip(self.axes, self.hand_force, strict=True):
                axis.load_cell = hand + self._gauss(0.0, axis.noise)
                integrate(axis, n, self._dt, hand, self._stops, enabled, impedance)
            self.sim_time_s += n * self._dt
            remaining -= n

    # --- sending ---

    def _clamp(self, name: str, value: float) -> float:
        low, high = self._limits[name]
        return min(max(value, low), high)

    def send(self, now: float) -> None:
        """Send the feedback set, and `DriveStatus` when due or changed."""
        status = (int(self.state), int(self.mode), int(self.fault))
        frames: list[can.Message] = []
        if status != self._status_sent or now >= self._status_due:
            rx_errors = min(self.codec.bad_frames.total, 255)
            frames.append(
                self.codec.encode(
                    "DriveStatus",
                    {"DriveState": status[0], "Mode": status[1], "FaultCode": status[2], "RxErrorCount": rx_errors},
                )
            )
            self._status_sent = status
            self._status_due = now + self._status_period
        values = {}
        for name, axis in zip(FEEDBACK_SET, self.axes, strict=True):
            values[name] = {
                "Position": self._clamp("Position", axis.x),
                "Velocity": self._clamp("Velocity", axis.v),
                "LoadCellForce": self._clamp("LoadCellForce", axis.load_cell),
                "DriveState": status[0],
            }
        frames += self.codec.encode_set(values)
        try:
            for msg in frames:
                self._bus.send(msg)
        except (can.CanError, OSError) as exc:
            raise LinkError(f"virtual actuator: CAN send failed: {error_line(exc)}") from exc

    # --- loop ---

    def status_values(self) -> dict[str, float]:
        shift, select = self.axes
        driver = self.driver
        target = driver.target if driver is not None else None
        return {
            "steps_done": driver.steps_done if driver is not None else 0,
            "shifts_completed": driver.shifts_completed if driver is not None else 0,
            "target": GEAR_NAMES.index(target) if target is not None else -1,
            "driver_finished": float(driver.finished) if driver is not None else 0.0,
            "sim_time_s": self.sim_time_s,
            "cycles": self.cycles,
            "stalls": self.stalls,
            "lost_time_s": self.lost_time_s,
            "drive_state": int(self.state),
            "fault_code": int(self.fault),
            "x": shift.x,
            "y": select.x,
            "vx": shift.v,
            "vy": select.v,
            "hand_x": self.hand_force[0],
            "hand_y": self.hand_force[1],
            "motor_x": shift.motor,
            "motor_y": select.motor,
            "bad_frames": self.codec.bad_frames.total,
        }

    def run(self, should_stop: Callable[[], bool], publish: Callable[[dict[str, float]], None] | None = None) -> None:
        """Paced loop until `should_stop()`; `publish` gets the status every 10 ms, on a change of drive state,
        fault or driver step, and at the end."""
        clock = time.monotonic
        start = last = deadline = clock()
        cpu_start = time.process_time()
        max_step = self.config.max_step_s
        publish_every = max(1, round(self._status_period / self.period_s))
        period = self.period_s
        published_events = None
        while not should_stop():
            deadline += period
            delay = deadline - clock()
            if delay > 0.0:
                time.sleep(delay)
            elif delay < -period:
                deadline = clock()  # late by more than a period: restart the schedule, no catch-up burst
            now = clock()
            self.receive(now)
            self.check_watchdogs(now)
            elapsed = now - last
            last = now
            if elapsed > max_step:
                self.stalls += 1
                self.lost_time_s += elapsed - max_step
                elapsed = max_step
            self.advance(elapsed)
            self.send(now)
            self.cycles += 1
            if publish is None:
                continue
            events = (self.state, self.fault, self.driver.steps_done if self.driver is not None else 0)
            if events != published_events or self.cycles % publish_every == 0:
                publish({**self.status_values(), "cpu_s": time.process_time() - cpu_start, "wall_s": now - start})
                published_events = events
        if publish is not None:
            publish({**self.status_values(), "cpu_s": time.process_time() - cpu_start, "wall_s": clock() - start})
