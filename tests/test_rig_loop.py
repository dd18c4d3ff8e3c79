"""The loop (`runtime.rig_loop.RigLoop`) in this process, on its real scheduler and a real renderer, with a
drive played by this test over python-can's in-process virtual bus: what the loop does with feedback it should
not believe, and with a drive that reports a fault in `DriveStatus` only."""

from __future__ import annotations

import uuid

import can
import numpy as np
import pytest

from profiles import resolve_profile
from profiles.rig_state import RigState
from runtime.can_codec import DRIVE, FEEDBACK_SET, ActuatorCodec
from runtime.can_link import ActuatorLink
from runtime.config import load_config
from runtime.interfaces import DriveStatus
from runtime.rig_loop import LoopOptions, RigLoop
from runtime.shm_blocks import MailboxMessage
from runtime.shm_segment import RigShm
from runtime.states import FaultCode

KIND = "physical"
TICKS_TO_RUN = 5000  # bound of every wait below, in ticks of the loop (not in time: stalls only slow it)


class Drive:
    """The drive's side: one feedback sample (the lever where the test puts it) before each tick."""

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        self.codec = ActuatorCodec(DRIVE)
        self.position = [0.0, 0.0]
        self.velocity = [0.0, 0.0]
        self.state = DriveStatus.ENABLED

    def send(self) -> None:
        values = {
            name: {"Position": p, "Velocity": v, "LoadCellForce": 0.0, "DriveState": int(self.state)}
            for name, p, v in zip(FEEDBACK_SET, self.position, self.velocity, strict=True)
        }
        for msg in self.codec.encode_set(values):
            self.bus.send(msg)

    def status(self, state: DriveStatus, fault_code: int) -> None:
        values = {"DriveState": int(state), "Mode": 0, "FaultCode": fault_code, "RxErrorCount": 0}
        self.bus.send(self.codec.encode("DriveStatus", values))


@pytest.fixture
def rig(physical_renderer):
    renderer = physical_renderer  # compiled once for the session (tests/conftest.py)
    cfg = load_config(
        None,
        {
            "loop.realtime_priority": 0,
            "loop.lock_memory": False,
            "loop.cpu": "none",
            "loop.wakeup_latency_us": -1,
            "safety.ramp_in_s": 0.02,
            "safety.feedback_timeout_s": 0.5,
            "safety.enable_timeout_s": 5.0,
        },
    )
    channel = f"loop-{uuid.uuid4().hex}"
    host_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    drive_bus = can.Bus(interface="virtual", channel=channel, ignore_config=True)
    shm = RigShm.create(telemetry_capacity=1024)
    profile = resolve_profile("fwd-midsize")
    msg = MailboxMessage(1, KIND, renderer.pack(profile), 200.0, 6e4, 0.0, profile.content_hash, profile.id)
    link = ActuatorLink(host_bus)
    loop = RigLoop(cfg, shm, host_bus, link, {KIND: renderer}, (0, msg), LoopOptions(kinds=(KIND,)))
    drive = Drive(drive_bus)
    loop.sched.start()
    yield loop, drive
    link.close()
    host_bus.shutdown()
    drive_bus.shutdown()
    shm.close()


def run_until(loop: RigLoop, drive: Drive, done, what: str, on_tick=None) -> None:
    for _ in range(TICKS_TO_RUN):
        if on_tick is not None:
            on_tick()
        drive.send()
        loop.tick(loop.sched.wait())
        if done():
            return
    raise AssertionError(f"not {what} within {TICKS_TO_RUN} ticks (state {loop.sm.state.name})")


def test_the_attack_of_full_scale_alternating_feedback_faults_and_is_never_rendered(rig):
    loop, drive = rig
    run_until(loop, drive, lambda: loop.sm.state is RigState.RUNNING, "RUNNING")
    forces: list[float] = []
    sign = [1.0]

    def attack() -> None:  # +-131 mm and +-3.28 m/s, alternating every ms, with valid CRC and counters
        sign[0] = -sign[0]
        drive.position = [0.131 * sign[0], -0.131 * sign[0]]
        drive.velocity = [3.2767 * sign[0], -3.2767 * sign[0]]
        forces.append(float(np.abs(loop.output.safety.command[:, 0]).max()))

    run_until(loop, drive, lambda: loop.sm.state is RigState.FAULT, "FAULT", on_tick=attack)
    assert loop.sm.fault_code is FaultCode.IMPLAUSIBLE_FEEDBACK
    assert loop.sm.fault_reason.startswith("implausible feedback: 5 samples within 100 ms")
    assert len(forces) <= 6 and loop.plausibility.implausible == 5
    assert np.all(np.abs(loop.lever[:2]) < 1e-3), "an implausible sample reached the renderer"
    assert max(forces) < 20.0, forces  # at rest in the centre: no +-200 N
    # and the reset waits for the cause to go: refused while the attack goes on, granted once it stops
    run_until(loop, drive, lambda: bool(loop.reset_refusal(loop.sched.tick_start_s)), "refusing", on_tick=attack)
    assert "the cause remains" in loop.reset_refusal(loop.sched.tick_start_s)
    drive.position, drive.velocity = [0.0, 0.0], [0.0, 0.0]
    run_until(loop, drive, lambda: loop.reset_refusal(loop.sched.tick_start_s) == "", "granting a reset")


def test_a_drive_fault_in_drive_status_alone_faults_the_rig(rig):
    loop, drive = rig
    run_until(loop, drive, lambda: loop.sm.state is RigState.RUNNING, "RUNNING")
    drive.status(DriveStatus.FAULT, 2)  # heartbeat timeout; the feedback frames still say ENABLED
    run_until(loop, drive, lambda: loop.sm.state is RigState.FAULT, "FAULT")
    assert loop.sm.fault_code is FaultCode.DRIVE_FAULT and "HEARTBEAT_TIMEOUT" in loop.sm.fault_reason
