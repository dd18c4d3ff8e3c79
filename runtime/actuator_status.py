"""The virtual actuator process's status, shared with its parent: a sequence-locked block of float64.

The driver hand's progress (`shifts_completed`, `steps_done`, target gear) and the drive's state go to the
parent through `SharedStatus`: a fixed array of float64 in shared memory (`multiprocessing.RawArray`) written
under a sequence lock by the actuator process only, and read lock-free by the parent (`snapshot()`), plus
`ready` and `stop` flags.
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass

from profiles import GEAR_NAMES
from runtime.can_codec import DriveFault
from runtime.interfaces import DriveStatus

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
    """Status of the actuator process in shared memory, plus its `go`, `ready` and `stop` flags.

    Create it in the parent with the context that spawns the process and pass it as a process argument.
    One writer (the actuator process), any number of readers; a sequence lock makes `snapshot()` consistent.
    Nothing here takes a lock: a process killed at any instruction leaves nothing that the other side waits
    for (a `multiprocessing.Event` whose holder died blocks every later `set()` for good).
    """

    SNAPSHOT_TIMEOUT_S = 2.0
    """How long `snapshot()` waits for a write in progress (a writer preempted mid-write on a loaded machine
    holds the record for a scheduler slice or a stall of the machine, which can last 100 ms and more)."""

    def __init__(self, ctx: multiprocessing.context.BaseContext):
        self._array = ctx.RawArray("d", len(_FIELDS))
        self._flags = ctx.RawArray("b", 3)  # ready, stop, go: single bytes, written by one side each

    @property
    def ready(self) -> bool:
        """The actuator's bus is open and the first status is written."""
        return bool(self._flags[0])

    def set_ready(self) -> None:
        self._flags[0] = 1

    @property
    def go(self) -> bool:
        """The parent lets the spawned process open its bus and run (its imports are done before)."""
        return bool(self._flags[2])

    def let_go(self) -> None:
        self._flags[2] = 1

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
