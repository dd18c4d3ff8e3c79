"""A simulated two-axis lever drive in its own process, speaking `runtime/actuator.dbc` over socketcand.

Per axis (shift x, select y; SI at the knob): lever mass, viscous and Coulomb friction, a motor with a force
limit and a first-order force bandwidth, the rig's mechanical end stops, and a load cell that measures the
hand force with Gaussian noise. The drive renders the latest command set with the impedance law

    F = force - stiffness (x - ref_position) - damping (v - ref_velocity)      (mode IMPEDANCE; FORCE: F = force)

at every sub-step (10 kHz by default), integrated semi-implicitly with exact Coulomb stiction. Its load-cell
force loop (`AxisPlant.force_loop_gain`) sets the motor to F + gain (load cell + F), so that the hand feels
-F with the lever's own mass and friction divided by 1 + gain, as on a rig whose drive renders the mass; the gain is
set from the knob mass the host asks for (`Control.RenderedMass_*`: the profile's). Like a real
drive it has a command timeout (no complete valid command set for `command_timeout_s` while enabled: motor
force to zero, FAULT `COMMAND_TIMEOUT`) and a heartbeat timeout (FAULT `HEARTBEAT_TIMEOUT`); a fault latches
until a `Control` frame with FaultReset, and Enable brings it back. It sends the feedback set every 1 ms and
`DriveStatus` every 10 ms and on change (cycle times from the DBC).

**Pacing.** The process wakes every 1 ms (absolute deadlines, no catch-up bursts), reads the bus, integrates
the real time elapsed since the last wake in 1 ms chunks of sub-steps, and sends one feedback set. A wake
later than `max_step_s` (a scheduling stall of the VM) integrates only `max_step_s` and counts a stall: the
lever freezes for the lost time rather than jumping.

**Transport.** By default the process hosts a `SocketcandHub` on 127.0.0.1 (port 0: a free one) and joins it
as a python-can socketcand client, as the runtime does; `connect_port` joins an existing hub instead.

**Progress to the parent.** The driver hand lives in this process. Its progress (`shifts_completed`,
`steps_done`, target gear) and the drive's state go to the parent through `SharedStatus`: a fixed array of
float64 in shared memory (`multiprocessing.RawArray`) written under a sequence lock by this process only, and
read lock-free by the parent (`snapshot()`), plus `ready` and `stop` events. `VirtualActuatorProcess` wraps
the spawn, the ready wait and the clean stop.

`python -m runtime.virtual_actuator --help` runs it stand-alone.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import multiprocessing
import os
import random
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

import can

from physics.errors import BusOpenError, LinkError, UserError, VirtualActuatorError
from profiles import GEAR_NAMES
from runtime.can_codec import COMMAND_SET, DRIVE, FEEDBACK_SET, ActuatorCodec, DriveFault, DriveMode
from runtime.can_link import error_line, open_bus
from runtime.driver_hand import DriverHand, DriverParams, gate_positions, parse_sequence
from runtime.interfaces import AxisCommand, DriveStatus
from runtime.rt_loop import die_with_parent
from runtime.socketcand_hub import SocketcandHub

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class AxisPlant:
    """Mechanics of one axis at the knob.

    - `mass_kg`: lever and drive inertia reflected to the knob.
    - `viscous_Ns_per_m`, `coulomb_N`: friction of the mechanism.
    - `force_limit_N`: most force the motor delivers (keep within the DBC's +-327 N).
    - `bandwidth_Hz`: first-order force bandwidth of the motor (current loop and gearbox).
    - `stop_low_m`, `stop_high_m`: the rig's mechanical end stops, outside the gate's travel.
    - `load_cell_noise_N`: standard deviation of the load-cell noise per sample.
    - `force_loop_gain`: gain of the drive's load-cell force loop, which drives the error between the measured
      hand force and the rendered force to zero: the lever's own mass and friction appear divided by
      1 + gain (0: open-loop force control, the hand also feels the mechanism). Like the seed rig's drive,
      which renders a mass of its own choosing; 5-10 is a stiff loop for a 0.5 kg lever. This is the loop's
      highest gain: the `Control` frame's `RenderedMass_*` (the profile's knob mass) sets the gain to
      `mass_kg / rendered - 1`, within [`MIN_FORCE_LOOP_GAIN`, `force_loop_gain`]; 0 there keeps the highest.
    """

    mass_kg: float = 0.5
    viscous_Ns_per_m: float = 2.0
    coulomb_N: float = 1.0
    force_limit_N: float = 300.0
    bandwidth_Hz: float = 1000.0
    stop_low_m: float = -0.075
    stop_high_m: float = 0.075
    load_cell_noise_N: float = 0.05
    force_loop_gain: float = 9.0

    def __post_init__(self) -> None:
        for name in ("mass_kg", "force_limit_N", "bandwidth_Hz"):
            if not getattr(self, name) > 0.0:
                raise UserError(f"virtual actuator {name}: {getattr(self, name)} must be > 0")
        for name in ("viscous_Ns_per_m", "coulomb_N", "load_cell_noise_N", "force_loop_gain"):
            if not getattr(self, name) >= 0.0:
                raise UserError(f"virtual actuator {name}: {getattr(self, name)} must be >= 0")
        if not self.stop_low_m < 0.0 < self.stop_high_m:
            raise UserError(f"virtual actuator end stops {self.stop_low_m} .. {self.stop_high_m} m must bracket 0")


# A force loop of negative gain renders more mass than the lever has (it lets the measured hand force act
# only partly); at -0.6 the hand feels 2.5 times the lever's mass, the heaviest knob of the stock library.
MIN_FORCE_LOOP_GAIN = -0.6


def force_loop_gain(plant: AxisPlant, rendered_mass_kg: float) -> float:
    """The force-loop gain at which the hand feels `rendered_mass_kg` at the knob (<= 0: the lightest)."""
    if not rendered_mass_kg > 0.0:
        return plant.force_loop_gain
    return min(plant.force_loop_gain, max(MIN_FORCE_LOOP_GAIN, plant.mass_kg / rendered_mass_kg - 1.0))


SHIFT_PLANT = AxisPlant()
SELECT_PLANT = AxisPlant(mass_kg=0.4, stop_low_m=-0.05, stop_high_m=0.05)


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


# --- shared status -----------------------------------------------------------------------------------------

_FIELDS = (
    "seq", "port", "steps_done", "shifts_completed", "target", "driver_finished", "sim_time_s", "cycles",
    "stalls", "lost_time_s", "drive_state", "fault_code", "x", "y", "vx", "vy", "hand_x", "hand_y",
    "motor_x", "motor_y", "cpu_s", "wall_s", "bad_frames",
)  # fmt: skip
_INDEX = {name: i for i, name in enumerate(_FIELDS)}


@dataclass(frozen=True)
class ActuatorSnapshot:
    """One consistent reading of the actuator process's status.

    `target`: gear of the current driver step (None: no driver or finished). `cycles`: wake-ups;
    `stalls`: wake-ups later than `max_step_s`; `lost_time_s`: real time not integrated because of them.
    `position_m`, `velocity_m_s`, `hand_force_N`, `motor_force_N`: (shift, select). `cpu_s`: CPU time of
    the whole process (hub thread included) over `wall_s` of running.
    """

    port: int
    steps_done: int
    shifts_completed: int
    target: str | None
    driver_finished: bool
    sim_time_s: float
    cycles: int
    stalls: int
    lost_time_s: float
    drive_state: DriveStatus
    fault_code: DriveFault
    position_m: tuple[float, float]
    velocity_m_s: tuple[float, float]
    hand_force_N: tuple[float, float]
    motor_force_N: tuple[float, float]
    cpu_s: float
    wall_s: float
    bad_frames: int


class SharedStatus:
    """Status of the actuator process in shared memory, plus its `ready` and `stop` flags.

    Create it in the parent with the context that spawns the process and pass it as a process argument.
    One writer (the actuator process), any number of readers; a sequence lock makes `snapshot()` consistent.
    Nothing here takes a lock: a process killed at any instruction leaves nothing that the other side waits
    for (a `multiprocessing.Event` whose holder died blocks every later `set()` for good).
    """

    SNAPSHOT_TIMEOUT_S = 2.0
    """How long `snapshot()` waits for a write in progress (a writer preempted mid-write on a loaded machine
    holds the record for a scheduler slice or a stall of the machine, 100 ms and more here)."""

    def __init__(self, ctx: multiprocessing.context.BaseContext):
        self._array = ctx.RawArray("d", len(_FIELDS))
        self._flags = ctx.RawArray("b", 2)  # ready, stop: single bytes, written by one side each

    @property
    def ready(self) -> bool:
        """The actuator's bus is open and the first status is written."""
        return bool(self._flags[0])

    def set_ready(self) -> None:
        self._flags[0] = 1

    @property
    def stop_requested(self) -> bool:
        return bool(self._flags[1])

    def request_stop(self) -> None:
        self._flags[1] = 1

    def write(self, values: dict[str, float]) -> None:
        array = self._array
        seq = array[0]
        array[0] = seq + 1.0  # odd: write in progress
        for name, value in values.items():
            array[_INDEX[name]] = value
        array[0] = seq + 2.0

    def snapshot(self, timeout_s: float = SNAPSHOT_TIMEOUT_S) -> ActuatorSnapshot:
        """A consistent copy; raises RuntimeError if a write stayed in progress for `timeout_s` (the writer
        died mid-write). Between tries it yields the CPU, so a preempted writer gets to finish."""
        array = self._array
        deadline = None
        pause = 1e-5
        while True:
            before = array[0]
            values = array[:]
            if before == array[0] and int(before) % 2 == 0:
                break
            now = time.monotonic()
            if deadline is None:
                deadline = now + timeout_s
            elif now > deadline:
                raise RuntimeError(f"actuator status stayed busy for {timeout_s:g} s (writer gone mid-write?)")
            time.sleep(pause)
            pause = min(2 * pause, 1e-3)
        v = dict(zip(_FIELDS, values, strict=True))
        target = int(v["target"])
        return ActuatorSnapshot(
            port=int(v["port"]),
            steps_done=int(v["steps_done"]),
            shifts_completed=int(v["shifts_completed"]),
            target=GEAR_NAMES[target] if target >= 0 else None,
            driver_finished=bool(v["driver_finished"]),
            sim_time_s=v["sim_time_s"],
            cycles=int(v["cycles"]),
            stalls=int(v["stalls"]),
            lost_time_s=v["lost_time_s"],
            drive_state=DriveStatus(int(v["drive_state"])),
            fault_code=DriveFault(int(v["fault_code"])),
            position_m=(v["x"], v["y"]),
            velocity_m_s=(v["vx"], v["vy"]),
            hand_force_N=(v["hand_x"], v["hand_y"]),
            motor_force_N=(v["motor_x"], v["motor_y"]),
            cpu_s=v["cpu_s"],
            wall_s=v["wall_s"],
            bad_frames=int(v["bad_frames"]),
        )


# --- the drive ---------------------------------------------------------------------------------------------


class _Axis:
    """State and constants of one axis, kept as plain floats for the sub-step loop."""

    __slots__ = (
        "x", "v", "motor", "dt_m", "friction_dv", "viscous", "force_limit", "alpha", "low", "high",
        "noise", "gain", "load_cell", "command",
    )  # fmt: skip

    def __init__(self, plant: AxisPlant, dt: float, position: float):
        self.x = position
        self.v = 0.0
        self.motor = 0.0
        self.dt_m = dt / plant.mass_kg
        self.friction_dv = plant.coulomb_N * dt / plant.mass_kg
        self.viscous = plant.viscous_Ns_per_m
        self.force_limit = plant.force_limit_N
        self.alpha = 1.0 - math.exp(-2.0 * math.pi * plant.bandwidth_Hz * dt)
        self.low = plant.stop_low_m
        self.high = plant.stop_high_m
        self.noise = plant.load_cell_noise_N
        self.gain = plant.force_loop_gain
        self.load_cell = 0.0  # latest load-cell reading (hand force + noise), N
        self.command = AxisCommand()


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
            _Axis(plant, self._dt, x0) for plant, x0 in zip(config.axes, config.initial_position_m, strict=True)
        )
        self._ks = config.end_stop_stiffness_N_per_m
        self._cs = config.end_stop_damping_Ns_per_m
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
        while remaining > 0:
            n = min(remaining, self._chunk)
            if driver is not None and self._driver_from is not None and self.sim_time_s >= self._driver_from:
                self.hand_force = driver.force(self.sim_time_s, (shift.x, select.x), (shift.v, select.v))
            for axis, hand in zip(self.axes, self.hand_force, strict=True):
                axis.load_cell = hand + self._gauss(0.0, axis.noise)
                self._integrate(axis, n, hand)
            self.sim_time_s += n * self._dt
            remaining -= n

    def _integrate(self, axis: _Axis, n: int, hand: float) -> None:
        dt = self._dt
        ks, cs = self._ks, self._cs
        x, v, motor = axis.x, axis.v, axis.motor
        dt_m, friction_dv, viscous = axis.dt_m, axis.friction_dv, axis.viscous
        limit, alpha, low, high = axis.force_limit, axis.alpha, axis.low, axis.high
        gain, load_cell = axis.gain, axis.load_cell
        cmd = axis.command
        enabled = self.state == DriveStatus.ENABLED
        impedance = self.mode == DriveMode.IMPEDANCE
        force, stiffness, damping = cmd.force_N, cmd.stiffness_N_per_m, cmd.damping_Ns_per_m
        x_ref, v_ref = cmd.ref_position_m, cmd.ref_velocity_m_s
        for _ in range(n):
            if enabled:
                law = force - stiffness * (x - x_ref) - damping * (v - v_ref) if impedance else force
                target = law + gain * (load_cell + law)  # the hand should feel -law
                if target > limit:
                    target = limit
                elif target < -limit:
                    target = -limit
            else:
                target = 0.0
            motor += alpha * (target - motor)
            total = motor + hand - viscous * v
            if x > high:
                stop = ks * (x - high) + cs * v
                if stop > 0.0:
                    total -= stop
            elif x < low:
                stop = ks * (low - x) - cs * v
                if stop > 0.0:
                    total += stop
            v += total * dt_m
            if v > friction_dv:
                v -= friction_dv
            elif v < -friction_dv:
                v += friction_dv
            else:
                v = 0.0
            x += v * dt
        axis.x, axis.v, axis.motor = x, v, motor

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


# --- process entry points ----------------------------------------------------------------------------------


def run(
    config: VirtualActuatorConfig,
    status: SharedStatus | None = None,
    on_ready: Callable[[int], None] | None = None,
    stop_signals: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM),
    parent_pid: int = 0,
) -> dict[str, float]:
    """Host or join the hub, open the bus, run the drive until stopped; returns the final status values.

    Stops on `status.request_stop()`, when the parent is no longer `parent_pid` (0: not checked), one of `stop_signals` (handlers are installed when called in the main thread)
    or after `config.duration_s`. `on_ready(port)` is called once the bus is open. Raises `BusOpenError`
    when the hub cannot be reached and `LinkError` when the bus fails while running.
    """
    signalled = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for signum in stop_signals:
            signal.signal(signum, lambda *_: signalled.set())
    hub = None
    if config.connect_port is None:
        hub = SocketcandHub(port=config.port)
        try:
            hub.start()
        except OSError as exc:
            raise BusOpenError(f"virtual actuator: cannot listen on 127.0.0.1:{config.port}: {exc.strerror}") from exc
    port = hub.port if hub is not None else config.connect_port
    try:
        with open_bus("socketcand", config.channel, None, host="127.0.0.1", port=port) as bus:
            actuator = VirtualActuator(config, bus)
            publish = (lambda values: status.write(values)) if status is not None else None
            if status is not None:
                status.write({"port": port, **actuator.status_values()})
                status.set_ready()
            if on_ready is not None:
                on_ready(port)
            end = math.inf if config.duration_s is None else time.monotonic() + config.duration_s

            def should_stop() -> bool:
                if parent_pid and os.getppid() != parent_pid:
                    return True
                return signalled.is_set() or time.monotonic() >= end or (status is not None and status.stop_requested)

            final: dict[str, float] = {}

            def keep(values: dict[str, float]) -> None:
                final.update(values)
                if publish is not None:
                    publish(values)

            actuator.run(should_stop, keep)
            if hub is not None:
                final.update(hub_frames_relayed=hub.frames_relayed, hub_frames_dropped=hub.frames_dropped)
            final["port"] = port
            return final
    finally:
        if hub is not None:
            hub.stop()


def process_main(config: VirtualActuatorConfig, status: SharedStatus, parent_pid: int = 0) -> None:
    """Target of the actuator process (`multiprocessing`, spawn): `run()`, exit code 2 on a user error.

    Ctrl-C in a terminal reaches the whole process group; this process ignores SIGINT so that its parent
    can still ramp down and disable the drive before it asks this process to stop. SIGTERM stops it cleanly.
    The process dies with its parent (`parent_pid`, `runtime.rt_loop.die_with_parent`), and stops when it sees
    another parent (a check every cycle).
    """
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if parent_pid:
        die_with_parent(parent_pid, signal.SIGKILL)
    try:
        run(config, status, stop_signals=(signal.SIGTERM,), parent_pid=parent_pid)
    except (UserError, LinkError) as exc:
        print(f"error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None


class VirtualActuatorProcess:
    """The actuator in its own process, seen from the parent.

    `start()` spawns it and waits (bounded) until its bus is open; `port` is then the hub's port,
    `snapshot()` reads its status, `stop()` ends it cleanly (then terminates, then kills, each bounded).
    """

    def __init__(self, config: VirtualActuatorConfig, ctx: multiprocessing.context.BaseContext | None = None):
        self.config = config
        self._ctx = ctx if ctx is not None else multiprocessing.get_context("spawn")
        self.status = SharedStatus(self._ctx)
        self._process = self._ctx.Process(
            target=process_main, args=(config, self.status, os.getpid()), name="virtual-actuator", daemon=True
        )
        self.port = 0

    def start(self, timeout_s: float = 20.0) -> int:
        self._process.start()
        deadline = time.monotonic() + timeout_s
        while not self.status.ready:
            self._process.join(0.02)  # returns at once when the process ends
            if not self._process.is_alive():
                raise VirtualActuatorError(
                    f"virtual actuator process exited with code {self._process.exitcode} before it was ready"
                )
            if time.monotonic() > deadline:
                self.stop()
                raise VirtualActuatorError(f"virtual actuator process not ready within {timeout_s} s")
        self.port = self.status.snapshot().port
        return self.port

    def snapshot(self) -> ActuatorSnapshot:
        return self.status.snapshot()

    @property
    def pid(self) -> int | None:
        return self._process.pid

    def join(self, timeout_s: float) -> int | None:
        """Wait up to `timeout_s` for the process to end by itself; its exit code, None if still running."""
        self._process.join(timeout_s)
        return self._process.exitcode

    @property
    def exitcode(self) -> int | None:
        return self._process.exitcode

    def is_alive(self) -> bool:
        return self._process.is_alive()

    def kill(self) -> None:
        """SIGKILL, as a crashed drive (for fault tests)."""
        self._process.kill()
        self._process.join(5.0)

    def stop(self, timeout_s: float = 5.0) -> int | None:
        """Ask the process to stop and wait; returns its exit code."""
        if self._process.pid is None:
            return None
        self.status.request_stop()
        self._process.join(timeout_s)
        if self._process.is_alive():
            self._process.terminate()
            self._process.join(2.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join(2.0)
        return self._process.exitcode

    def __enter__(self) -> VirtualActuatorProcess:
        if self._process.pid is None:
            self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()


def main(argv: list[str] | None = None) -> int:
    """`python -m runtime.virtual_actuator`: run the drive stand-alone until SIGINT/SIGTERM or --duration."""
    parser = argparse.ArgumentParser(
        prog="python -m runtime.virtual_actuator",
        description="Simulated two-axis lever drive on a socketcand loopback bus (runtime/actuator.dbc).",
    )
    parser.add_argument("--port", type=int, default=0, help="port of the hub to host on 127.0.0.1 (0: a free one)")
    parser.add_argument("--connect", type=int, metavar="PORT", help="join the socketcand hub at 127.0.0.1:PORT")
    parser.add_argument("--channel", default="can0", help="socketcand channel name (default can0)")
    parser.add_argument("--driver", metavar="SEQUENCE", help="gear sequence of the scripted hand, like N-1-2-3")
    parser.add_argument("--driver-force", type=float, default=DriverParams.force_limit_N, metavar="N",
                        help="force limit of the hand, N (default %(default)s)")  # fmt: skip
    parser.add_argument("--driver-speed", type=float, default=DriverParams.speed_m_s, metavar="M_S",
                        help="hand speed along the gate, m/s (default %(default)s)")  # fmt: skip
    parser.add_argument("--dwell", type=float, default=DriverParams.dwell_s, metavar="S",
                        help="time in each gear, s (default %(default)s)")  # fmt: skip
    parser.add_argument("--human", action="store_true", help="vary force, timing and overshoot (seeded)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the hand and the load-cell noise")
    parser.add_argument(
        "--command-timeout-ms", type=float, default=50.0, help="drive command timeout, ms (default %(default)s)"
    )
    parser.add_argument("--duration", type=float, metavar="S", help="stop after S seconds")
    parser.add_argument("--json", action="store_true", help="print a JSON summary at exit")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        driver = DriverParams(
            force_limit_N=args.driver_force, speed_m_s=args.driver_speed, dwell_s=args.dwell, human=args.human,
            seed=args.seed,
        )  # fmt: skip
        config = VirtualActuatorConfig(
            port=args.port, connect_port=args.connect, channel=args.channel, driver_sequence=args.driver,
            driver=driver, seed=args.seed, command_timeout_s=args.command_timeout_ms * 1e-3, duration_s=args.duration,
        )  # fmt: skip
        final = run(
            config,
            on_ready=lambda port: print(
                f"virtual actuator on socketcand 127.0.0.1:{port} channel {args.channel}", flush=True
            ),
        )
    except (UserError, LinkError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return getattr(exc, "exit_code", 2)
    if args.json:
        final["cpu_fraction"] = final["cpu_s"] / final["wall_s"] if final.get("wall_s") else 0.0
        print(json.dumps(final, sort_keys=True))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
