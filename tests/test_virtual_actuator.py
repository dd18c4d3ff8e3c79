"""The virtual actuator: its plant in-process, the real process over socketcand, and the driver hand."""

from __future__ import annotations

import math
import multiprocessing
import os
import signal
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import replace

import can
import numpy as np
import pytest

from physics.errors import DriverError, LinkError, VirtualActuatorError
from runtime.actuator_status import SharedStatus
from runtime.can_codec import DriveFault, DriveMode
from runtime.can_link import ActuatorLink, open_bus
from runtime.drive_plant import AxisPlant
from runtime.driver_hand import DriverHand, DriverParams, gate_positions, parse_sequence
from runtime.interfaces import AxisCommand, DriveStatus, Feedback
from runtime.virtual_actuator import VirtualActuatorProcess
from runtime.virtual_drive import VirtualActuator, VirtualActuatorConfig

# Planes at y = -0.022, 0, +0.022 m for (1,2), (3,4), (5,R); gears at x = -0.055 (1,3,5) and +0.055 (2,4,R).
TEST_GATE = {
    "1": (-0.055, -0.022), "2": (0.055, -0.022),
    "3": (-0.055, 0.0), "4": (0.055, 0.0),
    "5": (-0.055, 0.022), "R": (0.055, 0.022),
}  # fmt: skip
# Open-loop force control (no load-cell force loop): the lever is a bare mass.
FRICTIONLESS = (
    AxisPlant(mass_kg=0.5, viscous_Ns_per_m=0.0, coulomb_N=0.0, load_cell_noise_N=0.0, force_loop_gain=0.0),
    AxisPlant(
        mass_kg=0.4,
        viscous_Ns_per_m=0.0,
        coulomb_N=0.0,
        load_cell_noise_N=0.0,
        stop_low_m=-0.05,
        stop_high_m=0.05,
        force_loop_gain=0.0,
    ),
)
OPEN_LOOP = (
    AxisPlant(force_loop_gain=0.0),
    AxisPlant(mass_kg=0.4, stop_low_m=-0.05, stop_high_m=0.05, force_loop_gain=0.0),
)
ZERO = (AxisCommand(), AxisCommand())
WAIT_S = 10.0  # bound of every wait on the actuator process


# --- the plant, in-process ---------------------------------------------------------------------------------


@pytest.fixture
def plant():
    """A `VirtualActuator` on an in-process bus, driven by calling `advance()` (no clock involved)."""

    def make(**config) -> VirtualActuator:
        bus = can.Bus(interface="virtual", channel=uuid.uuid4().hex, ignore_config=True)
        buses.append(bus)
        actuator = VirtualActuator(VirtualActuatorConfig(**config), bus)
        actuator.state = DriveStatus.ENABLED
        return actuator

    buses: list[can.BusABC] = []
    yield make
    for bus in buses:
        bus.shutdown()


def test_plant_force_gives_f_over_m_and_the_end_stop_holds(plant) -> None:
    act = plant(axes=FRICTIONLESS)
    shift = act.axes[0]
    shift.command = AxisCommand(force_N=3.0)
    act.advance(0.1)
    assert shift.v == pytest.approx(6.0 * 0.1, rel=2e-3)
    assert shift.x == pytest.approx(0.5 * 6.0 * 0.1**2, rel=2e-3)
    act.advance(0.6)
    assert shift.x == pytest.approx(0.075 + 3.0 / 1e6, abs=2e-5) and abs(shift.v) < 1e-3
    assert act.axes[1].x == 0.0


def test_plant_coulomb_friction_sticks_below_its_force(plant) -> None:
    act = plant(axes=OPEN_LOOP)  # 1 N Coulomb friction, 2 N s/m viscous
    shift = act.axes[0]
    shift.command = AxisCommand(force_N=0.8)
    act.advance(0.2)
    assert shift.x == 0.0 and shift.v == 0.0
    shift.command = AxisCommand(force_N=1.5)
    act.advance(0.05)
    # m dv/dt = 0.5 N - 2 N s/m v: v = 0.25 (1 - exp(-4 t)) m/s.
    assert shift.v == pytest.approx(0.25 * (1.0 - math.exp(-4.0 * 0.05)), rel=0.01)


def test_plant_force_loop_hides_the_mechanism_from_the_hand(plant) -> None:
    act = plant()  # default: force loop gain 9, so mass and friction appear divided by 10
    shift = act.axes[0]
    shift.command = AxisCommand(force_N=0.5)  # below the 1 N Coulomb friction, which now appears as 0.1 N
    act.advance(0.02)
    assert shift.v > 0.0
    free = plant(axes=FRICTIONLESS)
    loop = plant(axes=(replace(FRICTIONLESS[0], force_loop_gain=9.0), FRICTIONLESS[1]))
    for act in (free, loop):
        act.axes[0].command = AxisCommand(force_N=1.0)
        act.advance(0.02)
    assert loop.axes[0].v == pytest.approx(10.0 * free.axes[0].v, rel=0.01)


@pytest.mark.parametrize("mass_kg", [0.1, 0.4, 1.0])
def test_plant_renders_the_knob_mass_the_control_frame_asks_for(mass_kg) -> None:
    channel = uuid.uuid4().hex
    axes = (replace(FRICTIONLESS[0], force_loop_gain=9.0), FRICTIONLESS[1])  # 0.5 kg lever: 0.05 .. 1.25 kg
    with (
        can.Bus(interface="virtual", channel=channel, ignore_config=True) as drive_bus,
        can.Bus(interface="virtual", channel=channel, ignore_config=True) as host_bus,
    ):
        act = VirtualActuator(VirtualActuatorConfig(axes=axes), drive_bus)
        ActuatorLink(host_bus).send_control(True, rendered_mass_kg=(mass_kg, 0.0))
        act.receive(time.monotonic())
    assert act.state == DriveStatus.ENABLED
    shift = act.axes[0]
    act.hand_force = (2.0, 0.0)  # the hand pushes 2 N on a knob the drive holds at zero force
    act.advance(0.05)
    assert shift.v == pytest.approx(2.0 / mass_kg * 0.05, rel=0.02)


def test_plant_renders_a_stiff_wall_through_the_local_impedance_only_in_impedance_mode(plant) -> None:
    act = plant(axes=FRICTIONLESS)
    shift = act.axes[0]
    shift.command = AxisCommand(force_N=-50.0, stiffness_N_per_m=1.0e5, damping_Ns_per_m=60.0, ref_position_m=0.01)
    act.advance(0.3)
    assert shift.x == pytest.approx(0.01 - 50.0 / 1e5, abs=2e-6) and abs(shift.v) < 1e-4
    act.mode = DriveMode.FORCE
    act.advance(0.02)
    assert shift.v < -1.0  # only the -50 N remain


def test_plant_motor_force_follows_with_its_bandwidth_and_drops_when_disabled(plant) -> None:
    act = plant(axes=FRICTIONLESS)
    shift = act.axes[0]
    shift.command = AxisCommand(force_N=100.0)
    act.advance(1e-4 * 3)
    tau = 1.0 / (2.0 * math.pi * 1000.0)
    assert shift.motor == pytest.approx(100.0 * (1.0 - math.exp(-3e-4 / tau)), rel=1e-9)
    act.state = DriveStatus.DISABLED
    act.advance(0.005)
    assert abs(shift.motor) < 1e-6


def test_watchdogs_latch_faults(plant) -> None:
    act = plant(command_timeout_s=0.05, heartbeat_timeout_s=0.5)
    act.axes[0].command = AxisCommand(force_N=5.0)
    act._last_command_at, act._last_heartbeat_at = 10.0, 10.0
    act.check_watchdogs(10.04)
    assert act.state == DriveStatus.ENABLED
    act.check_watchdogs(10.06)
    assert (act.state, act.fault) == (DriveStatus.FAULT, DriveFault.COMMAND_TIMEOUT)
    assert act.axes[0].command == AxisCommand()


# --- the real process --------------------------------------------------------------------------------------


class Host:
    """The runtime's side for these tests: polls feedback (bounded) and answers each sample."""

    def __init__(self, port: int):
        self.bus = open_bus("socketcand", "can0", None, host="127.0.0.1", port=port)
        self.link = ActuatorLink(self.bus)
        self.heartbeats = True
        self._heartbeat_due = 0.0

    def step(self, commands: tuple[AxisCommand, AxisCommand] | None) -> Feedback:
        fb = self.link.poll(timeout_s=1.0)
        assert fb is not None, "no feedback from the virtual actuator within 1 s"
        now = time.monotonic()
        if self.heartbeats and now >= self._heartbeat_due:
            self.link.send_heartbeat()
            self._heartbeat_due = now + 0.1
        if commands is not None:
            self.link.send(commands)
        return fb

    def until(
        self,
        done: Callable[[Feedback], bool],
        commands: tuple[AxisCommand, AxisCommand] | None,
        timeout_s: float = WAIT_S,
    ) -> Feedback:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            fb = self.step(commands)
            if done(fb):
                return fb
        raise AssertionError(f"condition not met within {timeout_s} s")

    def enable(self) -> Feedback:
        self.link.send_heartbeat()
        self.link.send_control(True)
        return self.until(lambda fb: fb.status == DriveStatus.ENABLED, ZERO)

    def close(self) -> None:
        self.link.close()
        self.bus.shutdown()


@pytest.fixture
def rig():
    """Start a virtual actuator process with a config and connect a `Host` to it; both end at teardown."""
    started: list[tuple[VirtualActuatorProcess, Host]] = []

    def start(**config) -> tuple[VirtualActuatorProcess, Host]:
        process = VirtualActuatorProcess(VirtualActuatorConfig(**config))
        process.start(timeout_s=WAIT_S)
        host = Host(process.port)
        started.append((process, host))
        return process, host

    yield start
    for process, host in started:
        host.close()
        alive = process.is_alive()
        code = process.stop()
        assert code == 0 or not alive


def test_process_constant_force_accelerates_by_f_over_m(rig) -> None:
    process, host = rig(axes=FRICTIONLESS, command_timeout_s=0.5)
    fb0 = host.enable()
    x0 = fb0.position_m[0]
    assert fb0.velocity_m_s[0] == 0.0
    push = (AxisCommand(force_N=3.0), AxisCommand())
    fb = host.until(lambda fb: fb.position_m[0] - x0 > 0.02, push)
    # From rest under a constant force, v^2 = 2 a dx, whatever the timing of the frames.
    acceleration = fb.velocity_m_s[0] ** 2 / (2.0 * (fb.position_m[0] - x0))
    assert acceleration == pytest.approx(3.0 / 0.5, rel=0.03)
    assert fb.position_m[1] == 0.0 and host.link.bad_frames.total == 0
    assert process.snapshot().bad_frames == 0


def test_process_impedance_command_holds_a_position(rig) -> None:
    process, host = rig(command_timeout_s=0.5)  # default plant: friction, load-cell noise
    host.enable()
    hold = (
        AxisCommand(stiffness_N_per_m=3000.0, damping_Ns_per_m=40.0, ref_position_m=0.02),
        AxisCommand(stiffness_N_per_m=3000.0, damping_Ns_per_m=30.0, ref_position_m=-0.01),
    )
    start = process.snapshot().sim_time_s
    host.until(lambda fb: process.snapshot().sim_time_s > start + 0.6, hold)
    fb = host.step(hold)
    # Coulomb friction of 1 N leaves a dead band of 1 N / 3000 N/m = 0.33 mm.
    assert fb.position_m == pytest.approx([0.02, -0.01], abs=5e-4)
    assert np.abs(fb.velocity_m_s).max() < 1e-3
    assert np.abs(fb.load_cell_N).max() < 0.5  # noise only: nobody holds the knob


def test_process_command_timeout_faults_and_needs_reset_and_enable(rig) -> None:
    # Timeouts well above the stalls of this shared machine (up to about 100 ms), so only ours trip them.
    process, host = rig(command_timeout_s=0.3, heartbeat_timeout_s=0.6)
    host.enable()
    push = (AxisCommand(force_N=2.0), AxisCommand())
    for _ in range(30):
        assert host.step(push).status == DriveStatus.ENABLED
    last_command = time.monotonic()
    host.until(lambda fb: fb.status == DriveStatus.FAULT, None)
    assert time.monotonic() - last_command >= 0.3
    host.until(lambda fb: host.link.drive_report.fault_code == DriveFault.COMMAND_TIMEOUT, None)
    assert process.snapshot().fault_code == DriveFault.COMMAND_TIMEOUT
    host.until(lambda fb: abs(process.snapshot().motor_force_N[0]) < 1e-3, None)  # the force is dropped

    host.link.send_control(True)  # enable alone does not clear a latched fault
    for _ in range(30):
        assert host.step(ZERO).status == DriveStatus.FAULT
    host.link.send_control(True, fault_reset=True)
    host.until(lambda fb: fb.status == DriveStatus.ENABLED, ZERO)
    assert host.link.poll(timeout_s=1.0).status == DriveStatus.ENABLED

    host.heartbeats = False  # commands keep coming, the heartbeat stops
    host.until(lambda fb: fb.status == DriveStatus.FAULT, ZERO)
    host.until(lambda fb: host.link.drive_report.fault_code == DriveFault.HEARTBEAT_TIMEOUT, None)


def test_process_driver_hand_walks_n_1_2_and_reaches_the_gears(rig) -> None:
    driver = DriverParams(dwell_s=0.1, speed_m_s=0.5)
    process, host = rig(
        driver_sequence="N-1-2", driver=driver, driver_start_s=0.2, gate=TEST_GATE, command_timeout_s=0.5
    )
    for _ in range(100):  # nobody touches the knob before the drive is enabled
        fb = host.step(None)
        assert np.abs(fb.load_cell_N).max() < 0.5 and process.snapshot().steps_done == 0
    host.enable()
    positions, forces = [], []

    def finished(fb: Feedback) -> bool:
        positions.append(fb.position_m)
        forces.append(fb.load_cell_N)
        return process.snapshot().driver_finished

    host.until(finished, ZERO)
    snap = process.snapshot()
    assert (snap.steps_done, snap.shifts_completed, snap.target) == (3, 2, None)
    path = np.array(positions)
    assert np.linalg.norm(path - TEST_GATE["1"], axis=1).min() < 0.002
    assert np.linalg.norm(path[-1] - TEST_GATE["2"]) < 0.002
    assert np.abs(forces).max() > 5.0  # the load cell measured the hand


def test_killed_actuator_makes_the_link_fail_with_one_line(rig) -> None:
    process, host = rig(command_timeout_s=0.5)
    host.enable()
    process.kill()
    with pytest.raises(LinkError, match="CAN (send|receive) failed") as info:
        for _ in range(100):  # the first writes after the peer is gone may still be buffered locally
            host.link.poll(timeout_s=0.01)
            host.link.send(ZERO)
    assert "\n" not in str(info.value)


def test_process_ignores_sigint_and_stops_cleanly_on_sigterm(rig) -> None:
    process, host = rig(command_timeout_s=0.5)
    os.kill(process.pid, signal.SIGINT)  # Ctrl-C: the parent decides when the drive goes
    for _ in range(50):
        host.step(None)
    assert process.is_alive()
    os.kill(process.pid, signal.SIGTERM)
    assert process.join(WAIT_S) == 0


def test_process_that_cannot_start_says_so() -> None:
    with SocketBlocker() as port:
        process = VirtualActuatorProcess(VirtualActuatorConfig(port=port))
        with pytest.raises(VirtualActuatorError, match="exited with code 2"):
            process.start(timeout_s=WAIT_S)


def test_a_spawned_process_opens_its_bus_only_once_started() -> None:
    # the rig spawns the actuator beside its loop (its imports overlap the loop's start-up) and lets it open its
    # bus once the loop runs: one spawned and stopped never touches the (here blocked) port, one started does
    with SocketBlocker() as port:
        waiting = VirtualActuatorProcess(VirtualActuatorConfig(port=port))
        waiting.spawn()
        assert waiting.is_alive() and not waiting.status.ready
        assert waiting.stop(timeout_s=WAIT_S) == 0
        failing = VirtualActuatorProcess(VirtualActuatorConfig(port=port))
        failing.spawn()
        with pytest.raises(VirtualActuatorError, match="exited with code 2"):
            failing.start(timeout_s=WAIT_S)


class SocketBlocker:
    """A port on 127.0.0.1 held by a listening socket, so a second listener fails."""

    def __enter__(self) -> int:
        import socket

        self._sock = socket.socket()
        self._sock.bind(("127.0.0.1", 0))
        self._sock.listen(1)
        return self._sock.getsockname()[1]

    def __exit__(self, *exc: object) -> None:
        self._sock.close()


# --- the driver hand ---------------------------------------------------------------------------------------


def test_gate_positions_from_the_default_gate_parameters() -> None:
    assert gate_positions() == {"N": (0.0, 0.0), **TEST_GATE}


def test_parse_sequence() -> None:
    assert parse_sequence("N-1-2-3-4-5-4-3") == ("N", "1", "2", "3", "4", "5", "4", "3")
    assert parse_sequence("n-5-r", TEST_GATE) == ("N", "5", "R")
    for text, message in (
        ("N-1-x", "token 3 'x' is not a gear"),
        ("N--1", "token 2 '' is not a gear"),
        ("1-1", "token 2 '1' repeats"),
        ("", "is empty"),
    ):
        with pytest.raises(DriverError, match=message):
            parse_sequence(text)
    with pytest.raises(DriverError, match="token 3 '6': the gate has no gear 6"):
        parse_sequence("N-5-6", TEST_GATE)
    with pytest.raises(DriverError, match="force_limit_N"):
        DriverParams(force_limit_N=-1.0)


def _walk(
    hand: DriverHand,
    seconds: float,
    resist: Callable[[np.ndarray], np.ndarray] | None = None,
    mass: float = 0.5,
    dt: float = 1e-3,
) -> tuple[np.ndarray, np.ndarray]:
    """The hand on a point mass, free or with a `resist(position)` force (semi-implicit 1 kHz Euler)."""
    p, v = np.zeros(2), np.zeros(2)
    path, force = [], []
    for i in range(int(seconds / dt)):
        f = np.array(hand.force(i * dt, (p[0], p[1]), (v[0], v[1])))
        v += (f + (resist(p) if resist is not None else 0.0) - 20.0 * v) / mass * dt
        p += v * dt
        path.append(p.copy())
        force.append(f)
        if hand.finished:
            break
    return np.array(path), np.array(force)


def test_hand_shifts_through_neutral_in_order() -> None:
    sequence = "N-1-2-3-4-5-R-N-3"
    hand = DriverHand(TEST_GATE, sequence, DriverParams(dwell_s=0.05))
    path, force = _walk(hand, 20.0)
    assert hand.finished and hand.steps_done == 9 and hand.shifts_completed == 7
    assert np.linalg.norm(force, axis=1).max() <= 60.0 + 1e-9
    # The knob changes plane only in the neutral lane.
    between_planes = np.min(np.abs(path[:, 1:2] - np.array([-0.022, 0.0, 0.022])), axis=1) > 0.004
    assert np.abs(path[between_planes, 0]).max() < 0.004
    # It visits the gears in the order of the sequence.
    visits = [g for g in sequence.split("-") if g != "N"]
    first_visit = [int(np.argmax(np.linalg.norm(path - TEST_GATE[g], axis=1) < 0.002)) for g in visits[:6]]
    assert first_visit == sorted(first_visit) and min(first_visit) > 0


def test_human_hand_is_seeded_and_varies() -> None:
    params = DriverParams(dwell_s=0.05, human=True, seed=3)
    a, fa = _walk(DriverHand(TEST_GATE, "N-1-2-3", params), 10.0)
    b, _ = _walk(DriverHand(TEST_GATE, "N-1-2-3", params), 10.0)
    c, _ = _walk(DriverHand(TEST_GATE, "N-1-2-3", DriverParams(dwell_s=0.05, human=True, seed=4)), 10.0)
    assert np.array_equal(a, b)
    assert len(a) != len(c) or not np.array_equal(a, c)
    assert np.linalg.norm(a[-1] - TEST_GATE["3"]) < 0.002
    assert np.linalg.norm(fa, axis=1).max() <= 1.5 * 60.0 + 1e-9


def test_hand_pushes_harder_when_held_up_but_never_beyond_its_limit() -> None:
    def lane_spring(strength_N: float) -> Callable[[np.ndarray], np.ndarray]:
        # pushes the knob back towards the home plane once it leaves it, like a preloaded lane spring
        return lambda p: np.array([0.0, strength_N if p[1] < -0.002 else 0.0])

    params = DriverParams(force_limit_N=100.0, dwell_s=0.05)
    hand = DriverHand(TEST_GATE, "N-1", params)
    path, force = _walk(hand, 10.0, lane_spring(60.0))  # 60 N: 20 mm of hand spring, past the 2 mm tolerance
    assert hand.finished and np.linalg.norm(path[-1] - TEST_GATE["1"]) < 0.002
    assert np.abs(force[:, 1]).max() > 60.0

    blocked = DriverHand(TEST_GATE, "N-1", params)
    _, force = _walk(blocked, 3.0, lane_spring(150.0))
    assert not blocked.finished and blocked.target == "1"
    assert np.linalg.norm(force, axis=1).max() <= 100.0 + 1e-9
    assert np.linalg.norm(force[-1]) == pytest.approx(100.0)


def test_hand_takes_a_gear_at_the_end_stop_of_a_shorter_gate_but_not_a_blocking_ring() -> None:
    # The knob's gate: end stops at 45 mm where the hand expects 55 mm (another profile's shift travel).
    def end_stops(p: np.ndarray) -> np.ndarray:
        return np.array([-2e5 * (p[0] - np.clip(p[0], -0.045, 0.045)), 0.0])

    hand = DriverHand(TEST_GATE, "N-1-N-2", DriverParams(force_limit_N=100.0, dwell_s=0.05))
    path, _ = _walk(hand, 10.0, end_stops)
    assert hand.finished and hand.shifts_completed == 2
    assert path[:, 0].min() == pytest.approx(-0.045, abs=1e-3) and path[:, 0].max() == pytest.approx(0.045, abs=1e-3)

    # A ring blocking at 20 mm (36 % of the way) with more than the hand's force holds the hand there.
    def ring(p: np.ndarray) -> np.ndarray:
        return np.array([-2e5 * min(p[0] + 0.020, 0.0), 0.0])

    blocked = DriverHand(TEST_GATE, "N-1", DriverParams(force_limit_N=100.0, dwell_s=0.05))
    path, _ = _walk(blocked, 3.0, ring)
    assert not blocked.finished and blocked.target == "1" and path[-1, 0] == pytest.approx(-0.0205, abs=1e-3)


# --- the shared status under load ----------------------------------------------------------------------------


def test_snapshot_waits_for_a_preempted_writer_instead_of_failing() -> None:
    # a writer descheduled in the middle of a write (seq odd) for 50 ms, as on a loaded machine; snapshot() used
    # to give up after 100 tight retries (microseconds): "actuator status stayed busy"
    status = SharedStatus(multiprocessing.get_context("spawn"))
    status.write({"steps_done": 1.0})
    status._array[0] += 1.0  # write in progress

    def complete() -> None:
        status._array[2] = 3.0  # steps_done
        status._array[0] += 1.0  # even again: the write is done

    finish = threading.Timer(0.05, complete)
    finish.start()
    try:
        assert status.snapshot().steps_done == 3
    finally:
        finish.cancel()


def test_snapshot_of_a_writer_that_died_mid_write_fails_in_bounded_time() -> None:
    status = SharedStatus(multiprocessing.get_context("spawn"))
    status._array[0] = 1.0  # odd for good: the writer was killed in the middle of a write
    t0 = time.monotonic()
    with pytest.raises(RuntimeError, match="stayed busy for 0.2 s"):
        status.snapshot(timeout_s=0.2)
    assert time.monotonic() - t0 < 5.0


def test_ready_and_stop_flags_cross_the_process_boundary(rig) -> None:
    process, _ = rig(command_timeout_s=0.5)
    assert process.status.ready and not process.status.stop_requested
    process.kill()  # dead at any instruction: asking it to stop must not block (an Event could)
    process.status.request_stop()
    assert process.stop() is not None


def test_the_rig_processes_import_python_can_without_asammdf_and_asammdf_still_loads() -> None:
    # python-can's MF4 module pulls in asammdf, pandas and canmatrix (2 s and more of each rig process's start);
    # the rig never uses it, while its signal recorder imports asammdf itself
    import subprocess
    import sys

    code = (
        "import sys, runtime.virtual_actuator, runtime.loop_process, runtime.supervisor; "
        "print(sorted(m for m in ('asammdf', 'pandas') if m in sys.modules)); "
        "import asammdf; print(asammdf.MDF.__name__)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split() == ["[]", "MDF"], out.stdout + out.stderr
